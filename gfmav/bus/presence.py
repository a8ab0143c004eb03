"""Agent presence over Zenoh liveliness tokens.

An agent declares a token on ``gfmav/<mission>/<agent>/presence`` for as long as it
runs; Zenoh withdraws it when the token is undeclared, the session closes, or the
link to the agent is lost. :class:`PresenceWatcher` follows the tokens of a whole
mission, including those declared before it started.
"""

import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from gfmav.bus.keys import all_presence_key, check_name, parse_key, presence_key
from gfmav.errors import ConfigError

__all__ = ["declare_presence", "PresenceWatcher"]


def declare_presence(session: zenoh.Session, mission: str, agent: str) -> zenoh.LivelinessToken:
    """Declare `agent`'s liveliness token on its presence key.

    Parameters
    ----------
    session : zenoh.Session
        An open session; closing it withdraws the token.
    mission, agent : str
        Mission and agent names (key chunks).

    Returns
    -------
    zenoh.LivelinessToken
        Keep a reference for as long as the agent runs: dropping the token undeclares
        it. Undeclare it, or use it as a context manager, to announce the agent has left.

    Raises
    ------
    ConfigError
        If a name cannot be a key chunk.
    """
    return session.liveliness().declare_token(presence_key(mission, agent))


class PresenceWatcher:
    """The set of agents of a mission whose presence token is alive.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    mission : str
        Mission name.

    Notes
    -----
    The liveliness subscriber is declared with ``history=True``, so agents already
    present are reported. Its callback only queues ``(agent, alive)`` events;
    :meth:`alive` applies them. Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, session: zenoh.Session, mission: str) -> None:
        self.mission = check_name(mission, "mission")
        self._changed = threading.Condition()
        self._events: deque[tuple[str, bool]] = deque()
        self._alive: set[str] = set()
        self._subscriber = session.liveliness().declare_subscriber(
            all_presence_key(mission), self._hand_over, history=True
        )

    def _hand_over(self, sample: zenoh.Sample) -> None:
        # Runs on Zenoh's thread: queue the event and wake waiters.
        with self._changed:
            self._events.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
            self._changed.notify_all()

    def _apply(self) -> set[str]:
        # Caller holds self._changed.
        while self._events:
            key, alive = self._events.popleft()
            try:
                agent = parse_key(key)[1]
            except ConfigError:
                continue
            if alive:
                self._alive.add(agent)
            else:
                self._alive.discard(agent)
        return set(self._alive)

    def alive(self) -> set[str]:
        """Names of the agents whose token is currently alive."""
        with self._changed:
            return self._apply()

    def wait_for(
        self,
        predicate: Callable[[set[str]], bool],
        timeout_s: float,
    ) -> bool:
        """Block until ``predicate(alive set)`` holds, or until `timeout_s` has passed.

        Parameters
        ----------
        predicate : callable
            Takes the set of alive agents, returns whether to stop waiting.
        timeout_s : float
            Longest wait, in s (real time).

        Returns
        -------
        bool
            Whether the predicate held before the deadline.
        """
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self._apply()):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
            return True

    def close(self) -> None:
        """Undeclare the liveliness subscriber."""
        self._subscriber.undeclare()

    def __enter__(self) -> "PresenceWatcher":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
