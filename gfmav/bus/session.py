"""Opening a Zenoh session with explicit endpoints and no multicast scouting.

gfmav names its peers: every agent listens on its own endpoint and connects to one or
more known endpoints (or to a ``zenohd`` router). Multicast scouting is always off, so
nothing depends on the network passing multicast. Zenoh's gossip then lets peers that
listen find one another, so a star of connections becomes a full mesh. A peer that does
*not* listen cannot be reached by the others except through a router: in peer mode give
every agent a listen endpoint, or use ``mode="client"`` against a router.
"""

import json
import re
from collections.abc import Iterable
from pathlib import Path

import zenoh

from gfmav.errors import LinkError

__all__ = ["MODES", "check_endpoint", "make_config", "open_session"]

MODES = ("peer", "client", "router")
"""Zenoh modes :func:`open_session` accepts."""

_HOST = r"(?:\d{1,3}(?:\.\d{1,3}){3}|\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.\-]*[A-Za-z0-9])?)"
_ENDPOINT = re.compile(rf"(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>{_HOST}):(?P<port>\d{{1,5}})")
_UNIX = re.compile(r"unixsock-stream/\S+")
_ZENOH_LOCATION = re.compile(r" at /\S+\.rs:\d+\.?")
_ROUTER_WAIT_BEFORE_DROP_US = 10_000


def check_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """Return `endpoint` if it has the form ``<proto>/<host>:<port>``, else raise.

    Parameters
    ----------
    endpoint : str
        A Zenoh locator such as ``tcp/127.0.0.1:7447``; ``proto`` is one of ``tcp``,
        ``udp``, ``tls``, ``quic``, ``ws``, and ``unixsock-stream/<path>`` is also
        accepted. Zenoh's ``?metadata`` and ``#config`` suffixes are not.
    listen : bool
        True for a listen endpoint, where port 0 (any free port) is allowed.

    Returns
    -------
    str
        `endpoint`, unchanged.

    Raises
    ------
    LinkError
        Naming the endpoint and the expected form.
    """
    if not isinstance(endpoint, str):
        raise LinkError(f"Zenoh endpoint {endpoint!r} is not a string")
    if _UNIX.fullmatch(endpoint):
        return endpoint
    match = _ENDPOINT.fullmatch(endpoint)
    lowest = 0 if listen else 1
    if match is None or not lowest <= int(match["port"]) <= 65535:
        raise LinkError(
            f"Zenoh endpoint {endpoint!r} is not of the form <proto>/<host>:<port> "
            f"(e.g. tcp/127.0.0.1:7447, port {lowest}..65535)"
        )
    if "." in match["host"] and match["host"][0].isdigit():
        if any(int(octet) > 255 for octet in match["host"].split(".")):
            raise LinkError(f"Zenoh endpoint {endpoint!r} has an invalid IPv4 address")
    return endpoint


def make_config(
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | Path | None = None,
    mode: str = "peer",
    tls=None,
    access_control: dict | None = None,
) -> zenoh.Config:
    """Build the Zenoh configuration :func:`open_session` uses.

    Parameters
    ----------
    connect, listen, config_file, mode, tls, access_control
        As for :func:`open_session`.

    Returns
    -------
    zenoh.Config
        With ``mode``, ``scouting/multicast/enabled = false``,
        ``open/return_conditions/connect_scouted = false`` and, where given,
        ``connect/endpoints`` and ``listen/endpoints`` set over the file's values; with
        `tls`, ``transport/link/tls`` (:func:`gfmav.bus.security.tls_settings`: mutual TLS
        against the mission CA) and, with `access_control`, Zenoh's ``access_control``.

    Raises
    ------
    LinkError
        On a bad endpoint or mode, a configuration file Zenoh cannot read, or a non-``tls/``
        endpoint with `tls`.
    """
    connect = [check_endpoint(e) for e in _as_list(connect, "connect")]
    listen = [check_endpoint(e, listen=True) for e in _as_list(listen, "listen")]
    if mode not in MODES:
        raise LinkError(f"Zenoh mode {mode!r} is not one of {', '.join(MODES)}")
    if config_file is None:
        config = zenoh.Config()
    else:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise LinkError(f"Zenoh config {config_file}: {_one_line(exc)}") from None
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    # Peers learnt by gossip are connected in the background; waiting for them in
    # zenoh.open (up to scouting/delay, 500 ms) buys nothing, since gfmav waits for its
    # peers where it matters (start barrier, matching status, presence).
    config.insert_json5("open/return_conditions/connect_scouted", "false")
    if mode == "router":
        # A router forwards every agent's state to every other agent. On a loaded machine its
        # link queue can stay busy for longer than Zenoh's default 1 ms, after which samples
        # of CongestionControl.DROP publishers are dropped: measured on the default mission
        # over `gfmav run --zenoh-tls` (2 cores), 120-290 neighbour states lost per 4 s
        # with the default, 0-1 with 10 ms. Still well under a 50 Hz tick.
        config.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                            str(_ROUTER_WAIT_BEFORE_DROP_US))
    if tls is not None:
        from gfmav.bus.security import tls_settings

        plain = [e for e in connect + listen if not e.startswith("tls/")]
        if plain:
            raise LinkError(f"Zenoh endpoint {plain[0]!r}: with a TLS identity every endpoint "
                            "must be tls/<host>:<port>")
        # only TLS links: a plain tcp/ listener would bypass the mutual authentication
        config.insert_json5("transport/link/protocols", json.dumps(["tls"]))
        for path, value in tls_settings(tls, listen=bool(listen)).items():
            config.insert_json5(path, json.dumps(value))
    if access_control is not None:
        config.insert_json5("access_control", json.dumps(access_control))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    return config


def open_session(
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | Path | None = None,
    mode: str = "peer",
    tls=None,
    access_control: dict | None = None,
) -> zenoh.Session:
    """Open a Zenoh session on explicit endpoints, multicast scouting off.

    Use the result as a context manager (``with open_session(...) as session:``) or
    call its ``close()``: closing undeclares everything declared on it.

    Parameters
    ----------
    connect : iterable of str
        Endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]``. Zenoh keeps retrying
        connections to peers that are not up yet, so opening does not wait for them.
    listen : iterable of str
        Endpoints to listen on; in peer mode every agent should listen (see the module
        docstring).
    config_file : str or Path, optional
        A Zenoh JSON5 configuration to start from; the arguments above override it.
    mode : {"peer", "client", "router"}
        Zenoh mode, peer by default.
    tls : gfmav.bus.security.Identity, optional
        Open TLS links only, presenting this identity's certificate and accepting only peers
        whose certificate the mission CA signed (mutual TLS; a listening session requires a
        client certificate). Every endpoint must then be ``tls/...``.
    access_control : dict, optional
        Zenoh's ``access_control`` (:func:`gfmav.bus.security.access_control`), for the router.

    Returns
    -------
    zenoh.Session
        The open session.

    Raises
    ------
    LinkError
        Naming the endpoint when it is malformed or cannot be listened on (port in use),
        and with Zenoh's reason otherwise.
    """
    listen = _as_list(listen, "listen")
    config = make_config(connect, listen, config_file, mode, tls, access_control)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        reason = _one_line(exc)
        named = [e for e in listen if e in reason]
        if "in use" in reason.lower() and named:
            raise LinkError(f"cannot listen on {named[0]}: address already in use") from None
        if named:
            raise LinkError(f"cannot listen on {named[0]}: {reason}") from None
        raise LinkError(f"cannot open a Zenoh session: {reason}") from None


def _as_list(endpoints: Iterable[str], what: str) -> list[str]:
    if isinstance(endpoints, str):
        # A bare string would otherwise be read as a list of one-character endpoints.
        return [endpoints]
    try:
        return list(endpoints)
    except TypeError:
        raise LinkError(f"{what} endpoints must be a list of strings") from None


def _one_line(exc: BaseException) -> str:
    text = _ZENOH_LOCATION.sub("", str(exc))
    return " ".join(text.split())
