"""Zenoh key expressions of a gfmav mission.

Every key has four chunks, ``gfmav/<mission>/<agent>/<topic>``:

=========================================  ===========================================
key expression                             carries
=========================================  ===========================================
``gfmav/<mission>/<agent>/state``          :class:`~gfmav.bus.payload.StateMsg`, each step
``gfmav/<mission>/<agent>/telemetry``      :class:`~gfmav.bus.payload.TelemetryMsg`
``gfmav/<mission>/<agent>/presence``       a liveliness token while the agent runs
``gfmav/<mission>/<agent>/ready``          :class:`~gfmav.bus.payload.ReadyMsg` (start barrier)
=========================================  ===========================================

Mission and agent names become key chunks, so they are restricted to letters, digits,
``_``, ``-`` and ``.`` (first character a letter or digit, at most 64 characters): this
keeps out the characters Zenoh gives a meaning to (``*``, ``$``, ``#``, ``?``, ``/``).
"""

import re

from gfmav.errors import ConfigError

__all__ = [
    "PREFIX",
    "TOPICS",
    "MAX_NAME_LEN",
    "check_name",
    "state_key",
    "telemetry_key",
    "presence_key",
    "ready_key",
    "all_state_key",
    "all_telemetry_key",
    "all_presence_key",
    "all_ready_key",
    "parse_key",
    "agent_of",
]

PREFIX = "gfmav"
"""First chunk of every gfmav key."""

TOPICS = ("state", "telemetry", "presence", "ready")
"""Last chunk of a gfmav key, one per kind of traffic."""

MAX_NAME_LEN = 64
"""Longest mission or agent name, in characters (also the payload's limit)."""

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


def check_name(name: str, what: str = "agent") -> str:
    """Return `name` if it can be a key chunk, else raise.

    Parameters
    ----------
    name : str
        A mission or agent name.
    what : str
        What the name names, for the error message (``"agent"`` or ``"mission"``).

    Returns
    -------
    str
        `name`, unchanged.

    Raises
    ------
    ConfigError
        If `name` is not a ``str``, is empty, is longer than :data:`MAX_NAME_LEN`, or holds
        a character other than letters, digits, ``_``, ``-``, ``.``.
    """
    if not isinstance(name, str):
        raise ConfigError(f"{what} name {name!r} is not a string")
    if len(name) > MAX_NAME_LEN or not _NAME.fullmatch(name) or not name.isascii():
        raise ConfigError(
            f"{what} name {name!r} cannot be a Zenoh key chunk: use 1 to {MAX_NAME_LEN} "
            "ASCII letters, digits, '_', '-', '.', starting with a letter or digit"
        )
    return name


def _key(mission: str, agent: str, topic: str) -> str:
    return f"{PREFIX}/{check_name(mission, 'mission')}/{check_name(agent)}/{topic}"


def _all(mission: str, topic: str) -> str:
    return f"{PREFIX}/{check_name(mission, 'mission')}/*/{topic}"


def state_key(mission: str, agent: str) -> str:
    """Key of `agent`'s neighbour state: ``gfmav/<mission>/<agent>/state``."""
    return _key(mission, agent, "state")


def telemetry_key(mission: str, agent: str) -> str:
    """Key of `agent`'s telemetry: ``gfmav/<mission>/<agent>/telemetry``."""
    return _key(mission, agent, "telemetry")


def presence_key(mission: str, agent: str) -> str:
    """Key of `agent`'s liveliness token: ``gfmav/<mission>/<agent>/presence``."""
    return _key(mission, agent, "presence")


def ready_key(mission: str, agent: str) -> str:
    """Key of `agent`'s start-barrier messages: ``gfmav/<mission>/<agent>/ready``."""
    return _key(mission, agent, "ready")


def all_state_key(mission: str) -> str:
    """Every agent's state: ``gfmav/<mission>/*/state``."""
    return _all(mission, "state")


def all_telemetry_key(mission: str) -> str:
    """Every agent's telemetry: ``gfmav/<mission>/*/telemetry``."""
    return _all(mission, "telemetry")


def all_presence_key(mission: str) -> str:
    """Every agent's liveliness token: ``gfmav/<mission>/*/presence``."""
    return _all(mission, "presence")


def all_ready_key(mission: str) -> str:
    """Every agent's start-barrier messages: ``gfmav/<mission>/*/ready``."""
    return _all(mission, "ready")


def parse_key(key: str) -> tuple[str, str, str]:
    """Split a gfmav key into ``(mission, agent, topic)``.

    Parameters
    ----------
    key : str
        A concrete key, such as a received sample's ``str(sample.key_expr)``.

    Returns
    -------
    tuple of str
        The mission, the agent and the topic (one of :data:`TOPICS`).

    Raises
    ------
    ConfigError
        If `key` is not ``gfmav/<mission>/<agent>/<topic>`` with valid names and a known
        topic.
    """
    chunks = str(key).split("/")
    if len(chunks) != 4 or chunks[0] != PREFIX or chunks[3] not in TOPICS:
        raise ConfigError(f"key {key!r} is not gfmav/<mission>/<agent>/<{'|'.join(TOPICS)}>")
    _, mission, agent, topic = chunks
    return check_name(mission, "mission"), check_name(agent), topic


def agent_of(key: str) -> str:
    """The agent chunk of a gfmav key (see :func:`parse_key`, whose errors it raises)."""
    return parse_key(key)[1]
