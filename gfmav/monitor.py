"""``gfmav monitor``: a live dashboard of a running mission, fed by its Zenoh traffic.

The monitor subscribes to ``gfmav/<mission>/*/telemetry``, ``gfmav/<mission>/*/state`` and
the agents' liveliness tokens (``gfmav/<mission>/*/presence``), over a Zenoh session that
connects to ``tcp/127.0.0.1:7447`` by default, where ``gfmav run`` listens (multicast
scouting off). It can be started before, during or after a mission: before, it shows
"waiting for agents"; an agent whose telemetry stops for more than :data:`SILENT_AFTER_S`,
or whose presence token is withdrawn, stays on screen as SILENT with its age. Malformed
payloads are counted and shown.

Command line
------------
``gfmav monitor [--mission NAME_OR_FILE] [--zenoh-connect EP ...] [--zenoh-mode peer|client]
[--zenoh-config FILE] [--once] [--json] [--timeout S] [--record FILE] [--refresh-hz HZ]``

``--mission`` is a mission name (default ``atmospheric_monitoring``) or a mission file
(``*.toml``, or any path that names a file). From a file come the roster (shown even before
an agent is heard), group membership, the safe band ``[D_CA_min, D_CM_max]`` and the
communication topology. With a name only, roles and groups come from telemetry, the band
from the default mission if the names match (else none), and every in-range follower pair
of a group counts as a link.

``--once`` waits up to ``--timeout`` s (default 3) for data, then prints one snapshot and
exits 0; it stops early once every agent it knows of has sent telemetry and no new agent
has appeared for :data:`SETTLE_S`. With ``--json`` the snapshot is one JSON object; without
``--once``, ``--json`` prints one object per refresh (JSON lines) instead of the dashboard.

Snapshot (``--json``)
---------------------
::

    {"mission": str,
     "limits": {"D_CA_min": float|null, "D_CM_max": float|null},
     "agents": {id: {"role", "group", "status" ("live"|"waiting"|"silent"), "silent",
                     "age_s", "mode", "armed", "degraded", "heartbeat_age_s",
                     "neighbour_age_max_s", "loop_rate_hz", "tracking_error_m",
                     "leader_observer_error", "state_observer_error",
                     "nearest_distance_m", "safety_events", "alt_m", "warning", "y"}},
     "groups": {g: {"followers": int, "live_followers": int, "min_distance": float|null,
                    "max_distance": float|null, "lambda2": float|null}},
     "malformed": int}

``age_s`` is the time since the agent's latest telemetry arrived (null if never), the
telemetry fields are those of its latest valid :class:`~gfmav.bus.payload.TelemetryMsg`
(null before the first), ``y`` is its latest position from state or telemetry, whichever
arrived last. ``waiting`` is an agent that is present (token, or state) but has sent no
telemetry yet, e.g. while it arms and waits at the start barrier; a roster agent never heard
from is ``silent`` with ``age_s`` null. Per group, over its followers: min and max pairwise
distance among the live ones, and the algebraic connectivity λ2 (second-smallest
eigenvalue of the Laplacian) of the in-range communication graph, whose nodes are all the
group's followers and whose edges are the group's topology edges (weights symmetrised,
``(a_ij + a_ji) / 2``; weight 1 between every pair without a mission file) with both ends
live and at most ``D_CM_max`` apart. A silent follower is an isolated node, so λ2 = 0 says
the group's graph is disconnected. λ2 is null with fewer than two followers or none live.

Recording (``--record FILE``)
-----------------------------
An MCAP file of what arrived from the network, readable by any MCAP tool (Foxglove,
PlotJuggler); it is not a ``gfmav.run`` recording, so ``gfmav report`` refuses it. Every
channel has ``message_encoding = "json"`` and a ``jsonschema`` schema; the header's library
starts with ``gfmav-monitor/``. ``log_time`` is the arrival time (unix ns, monitor's clock);
``publish_time`` is the sender's ``wall_s`` where a message carries one, else the arrival.
Chunks are closed every :data:`FLUSH_PERIOD_S` s, so a killed monitor leaves a file whose
complete chunks can be read.

===============================  =====================  ========================================
channel                          schema                 message
===============================  =====================  ========================================
``/gfmav/net/meta``              ``gfmav.NetMeta``      first, once: ``format`` ``"gfmav.net"``,
                                                        ``version`` 1, ``mission``,
                                                        ``mission_file``, ``connect``,
                                                        ``started_wall_s``, ``roster``
                                                        (id → role, group), ``D_CA_min_m``,
                                                        ``D_CM_max_m``
``/gfmav/net/telemetry/<id>``    ``gfmav.NetTelemetry`` each valid telemetry message: the fields
                                                        of ``TelemetryMsg``
``/gfmav/net/state/<id>``        ``gfmav.NetState``     each valid state message: the fields of
                                                        ``StateMsg`` (``vel``, ``eta`` null when
                                                        not sent)
``/gfmav/net/presence``          ``gfmav.NetPresence``  each token change: ``agent``, ``alive``
``/gfmav/net/malformed``         ``gfmav.NetMalformed`` each refused payload: ``key``,
                                                        ``reason``, ``size``, ``head_hex``
                                                        (first 32 bytes)
===============================  =====================  ========================================
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gfmav import __version__
from gfmav.errors import ConfigError, GfmavError, RecordingError

if TYPE_CHECKING:
    from gfmav.bus.payload import StateMsg, TelemetryMsg

__all__ = [
    "DEFAULT_CONNECT",
    "SILENT_AFTER_S",
    "SETTLE_S",
    "FLUSH_PERIOD_S",
    "AgentEntry",
    "MissionInfo",
    "mission_info",
    "algebraic_connectivity",
    "snapshot",
    "render",
    "NET_SCHEMAS",
    "NetRecorder",
    "add_subcommands",
]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where ``gfmav run`` listens (``gfmav.runtime.supervisor.DEFAULT_ZENOH_LISTEN``)."""

DEFAULT_MISSION = "atmospheric_monitoring"
"""Mission name used without ``--mission`` (the embedded default mission's)."""

SILENT_AFTER_S = 2.0
"""An agent whose latest telemetry is older than this is SILENT, in s."""

SETTLE_S = 0.5
"""``--once`` stops early only after this long without a new agent, in s."""

FLUSH_PERIOD_S = 0.5
"""Wall time between two chunk flushes of a :class:`NetRecorder`: what a kill can lose, in s."""

_HEARTBEAT_WARN_S = 2.0  # the runtime reports a vehicle lost past this (HEARTBEAT_TIMEOUT_S)
_NEIGHBOUR_WARN_S = 0.5  # a neighbour's state is stale past this (bus DEFAULT_MAX_AGE_S)
_CONNECTED_EPS = 1e-9
_INBOX_MAX = 200_000  # samples between two drains; minutes of a large mission's traffic


@dataclass(frozen=True)
class AgentEntry:
    """What the monitor has received from one agent (the input of :func:`snapshot`)."""

    telemetry: TelemetryMsg | None = None
    """Latest valid telemetry, None before the first."""
    telemetry_s: float | None = None
    """Arrival time of `telemetry` on the monitor's clock, in s."""
    state: StateMsg | None = None
    """Latest valid state, None before the first."""
    state_s: float | None = None
    """Arrival time of `state` on the monitor's clock, in s."""
    present: bool | None = None
    """Liveliness token: True while declared, False once withdrawn, None if never seen."""


@dataclass(frozen=True)
class MissionInfo:
    """What the monitor knows of the mission besides the traffic."""

    name: str
    """Mission name (the key chunk the agents publish under)."""
    path: str | None = None
    """Mission file, when given one."""
    roles: Mapping[str, str] = field(default_factory=dict)
    """Roster from the mission file: agent → ``leader`` / ``follower`` (empty without one)."""
    groups: Mapping[str, str] = field(default_factory=dict)
    """Roster from the mission file: agent → group id (empty without one)."""
    D_CA_min: float | None = None
    """Smallest safe distance between two followers, m; None when unknown."""
    D_CM_max: float | None = None
    """Communication range (largest distance between linked followers), m; None when unknown."""
    links: Mapping[frozenset[str], float] | None = None
    """Symmetrised weight of each follower pair of the topology, ``(a_ij + a_ji) / 2``;
    None when there is no mission file (then every pair of a group is a link, weight 1)."""


def _looks_like_file(spec: str) -> bool:
    return spec.endswith(".toml") or "/" in spec or "\\" in spec or Path(spec).is_file()


def mission_info(spec: str | None = None) -> MissionInfo:
    """The :class:`MissionInfo` of ``--mission``: a mission name or a mission file.

    Parameters
    ----------
    spec : str, optional
        A mission file path (``*.toml``, a path with a separator, or an existing file), or
        a mission name; the default mission's name when None.

    Returns
    -------
    MissionInfo
        From a file: roster, groups, safe band and links. From a name: the name, and the
        default mission's safe band when the name is the default mission's.

    Raises
    ------
    ConfigError
        If the file does not exist or is not a valid mission, or the name cannot be a key
        chunk.
    """
    from gfmav.bus.keys import check_name
    from gfmav.mission import load_mission

    if spec is None:
        spec = DEFAULT_MISSION
    if not _looks_like_file(spec):
        name = check_name(spec, "mission")
        if name != DEFAULT_MISSION:
            return MissionInfo(name=name)
        p = load_mission().safety.params
        return MissionInfo(name=name, D_CA_min=float(p.D_CA_min), D_CM_max=float(p.D_CM_max))
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"{spec}: no such mission file")
    m = load_mission(path)
    fids = [a.id for a in m.followers]
    A = np.asarray(m.topology.adjacency, dtype=float)
    links: dict[frozenset[str], float] = {}
    for i in range(len(fids)):
        for j in range(i + 1, len(fids)):
            w = 0.5 * (A[i, j] + A[j, i])
            if w > 0:
                links[frozenset((fids[i], fids[j]))] = float(w)
    p = m.safety.params
    return MissionInfo(
        name=check_name(m.name, "mission"), path=str(m.path),
        roles={a.id: a.role for a in m.agents}, groups={a.id: a.group for a in m.agents},
        D_CA_min=float(p.D_CA_min), D_CM_max=float(p.D_CM_max), links=links,
    )


def algebraic_connectivity(nodes: list[str], links: Mapping[frozenset[str], float]) -> float:
    """λ2, the second-smallest eigenvalue of the Laplacian of an undirected weighted graph.

    Parameters
    ----------
    nodes : list of str
        The graph's nodes, at least two.
    links : mapping of frozenset of two str to float
        Edge weights (> 0); pairs with an end outside `nodes` are ignored.

    Returns
    -------
    float
        λ2 ≥ 0; zero exactly when the graph is disconnected (Fiedler).

    Raises
    ------
    ValueError
        With fewer than two nodes.
    """
    if len(nodes) < 2:
        raise ValueError(f"λ2 needs at least two nodes, got {len(nodes)}")
    index = {n: k for k, n in enumerate(nodes)}
    W = np.zeros((len(nodes), len(nodes)))
    for pair, w in links.items():
        a, b = tuple(pair)
        if a in index and b in index:
            W[index[a], index[b]] = W[index[b], index[a]] = w
    # Disconnected graphs get an exact 0 (a search, not the eigenvalue's round-off).
    seen, todo = {0}, [0]
    while todo:
        for j in np.flatnonzero(W[todo.pop()] > 0):
            if int(j) not in seen:
                seen.add(int(j))
                todo.append(int(j))
    if len(seen) < len(nodes):
        return 0.0
    L = np.diag(W.sum(axis=1)) - W
    return float(np.linalg.eigvalsh(L)[1])


def _natural(s: str) -> tuple:
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", s) if t)


def _status(e: AgentEntry, now: float) -> tuple[str, float | None]:
    age = None if e.telemetry_s is None else now - e.telemetry_s
    if e.present is False:
        return "silent", age
    if age is not None:
        return ("live" if age <= SILENT_AFTER_S else "silent"), age
    state_fresh = e.state_s is not None and now - e.state_s <= SILENT_AFTER_S
    return ("waiting" if e.present or state_fresh else "silent"), None


def _position(e: AgentEntry) -> tuple[float, ...] | None:
    candidates = [(s, m.y) for s, m in ((e.telemetry_s, e.telemetry), (e.state_s, e.state))
                  if m is not None]
    return max(candidates, key=lambda c: c[0])[1] if candidates else None


_TELEMETRY_FIELDS = ("mode", "armed", "degraded", "heartbeat_age_s", "loop_rate_hz",
                     "tracking_error_m", "leader_observer_error", "state_observer_error",
                     "nearest_distance_m", "safety_events", "alt_m", "warning")


def snapshot(entries: Mapping[str, AgentEntry], info: MissionInfo, now: float,
             malformed: int = 0) -> dict:
    """The state of the mission at `now`, as the JSON object of ``gfmav monitor --json``.

    Parameters
    ----------
    entries : mapping of str to AgentEntry
        What was received from each agent.
    info : MissionInfo
        Roster, safe band and links; roster agents absent from `entries` are listed too.
    now : float
        Current time on the clock of the entries' arrival times, in s.
    malformed : int
        Count of refused payloads, reported as is.

    Returns
    -------
    dict
        See the module docstring; only JSON types, agents ordered by group, leaders first.
    """
    ids = set(entries) | set(info.roles)
    agents: dict[str, dict] = {}
    positions: dict[str, tuple[float, ...]] = {}
    empty = AgentEntry()
    for aid in ids:
        e = entries.get(aid, empty)
        t = e.telemetry
        status, age = _status(e, now)
        role = info.roles.get(aid) or (t.role if t else None) or (
            None if e.state is None else ("leader" if e.state.leader else "follower"))
        group = info.groups.get(aid) or (t.group if t else None)
        y = _position(e)
        row: dict[str, Any] = {"role": role, "group": group, "status": status,
                               "silent": status == "silent", "age_s": age}
        for name in _TELEMETRY_FIELDS:
            row[name] = None if t is None else getattr(t, name)
        if t is None and e.state is not None:
            row["degraded"] = e.state.degraded
        row["neighbour_age_max_s"] = (max(t.neighbour_ages_s.values())
                                      if t is not None and t.neighbour_ages_s else None)
        row["y"] = None if y is None else list(y)
        agents[aid] = row
        if status == "live" and y is not None:
            positions[aid] = y
    order = sorted(agents, key=lambda a: (_natural(agents[a]["group"] or "~"),
                                          agents[a]["role"] != "leader", _natural(a)))
    agents = {a: agents[a] for a in order}

    groups: dict[str, dict] = {}
    names = {r["group"] for r in agents.values() if r["group"] is not None}
    for g in sorted(names, key=_natural):
        followers = [a for a, r in agents.items() if r["group"] == g and r["role"] == "follower"]
        live = [a for a in followers if a in positions]
        groups[g] = _group(followers, live, positions, info)
    return {"mission": info.name, "limits": {"D_CA_min": info.D_CA_min, "D_CM_max": info.D_CM_max},
            "agents": agents, "groups": groups, "malformed": int(malformed)}


def _group(followers: list[str], live: list[str], positions: dict, info: MissionInfo) -> dict:
    dists: dict[frozenset[str], float] = {}
    for k, a in enumerate(live):
        for b in live[k + 1:]:
            pa, pb = positions[a], positions[b]
            if len(pa) == len(pb):
                dists[frozenset((a, b))] = float(np.linalg.norm(np.subtract(pa, pb)))
    lam = None
    if len(followers) >= 2 and live:
        if info.links is None:
            candidates = {pair: 1.0 for pair in dists}
        else:
            candidates = {pair: w for pair, w in info.links.items() if pair in dists}
        in_range = {pair: w for pair, w in candidates.items()
                    if info.D_CM_max is None or dists[pair] <= info.D_CM_max}
        lam = algebraic_connectivity(followers, in_range)
    return {"followers": len(followers), "live_followers": len(live),
            "min_distance": min(dists.values()) if dists else None,
            "max_distance": max(dists.values()) if dists else None, "lambda2": lam}


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "—" if v is None else f"{v:{fmt}}"


def render(snap: Mapping, note: str | None = None):
    """The dashboard of a :func:`snapshot`, as a rich renderable.

    Parameters
    ----------
    snap : mapping
        A snapshot as :func:`snapshot` returns it (or as read back from its JSON).
    note : str, optional
        Extra text for the title line (e.g. where the monitor records).

    Returns
    -------
    rich.console.Group
        A title line, the agents table and the groups table (or "waiting for agents").
    """
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    lim = snap.get("limits") or {}
    ca, cm = lim.get("D_CA_min"), lim.get("D_CM_max")
    agents, groups = snap["agents"], snap["groups"]
    counts = {s: sum(r["status"] == s for r in agents.values())
              for s in ("live", "waiting", "silent")}
    title = Text.assemble(
        ("gfmav monitor", "bold"), f"  mission {snap['mission']}  ",
        f"{len(agents)} agents: ", (f"{counts['live']} live", "green"), ", ",
        (f"{counts['waiting']} waiting", "yellow"), ", ", (f"{counts['silent']} silent", "red"),
        "  malformed ", (str(snap["malformed"]), "red" if snap["malformed"] else ""),
        f"  safe band [{_num(ca, 'g')}, {_num(cm, 'g')}] m" if ca is not None or cm is not None
        else "  safe band unknown",
        f"  {note}" if note else "",
    )
    if not agents:
        return Group(title, Text("waiting for agents…", style="yellow"))

    # Identity and status columns keep their width on a narrow terminal; figures shrink.
    t = Table(title="agents", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
              show_edge=False, collapse_padding=True)
    for name, just, least in (("agent", "left", 5), ("role", "left", 8), ("group", "left", 5),
                              ("status", "left", 12), ("mode", "left", 4),
                              ("arm", "center", 3), ("deg", "center", 3),
                              ("hb s", "right", 4), ("nbr s", "right", 4),
                              ("loop Hz", "right", 4), ("track m", "right", 4),
                              ("ldr obs", "right", 4), ("st obs", "right", 4),
                              ("near m", "right", 4), ("safety", "right", 3),
                              ("alt m", "right", 4)):
        t.add_column(name, justify=just, no_wrap=True, min_width=least)
    for aid, r in agents.items():
        status = r["status"]
        age = r["age_s"]
        if status == "live":
            st = Text("LIVE", "green")
        elif status == "waiting":
            st = Text("WAITING", "yellow")
        else:
            st = Text("SILENT " + ("never" if age is None else f"{age:.1f}s"), "bold red")
        hb, nb, near = r["heartbeat_age_s"], r["neighbour_age_max_s"], r["nearest_distance_m"]

        def flag(v, bad: bool, fmt: str = ".2f") -> Text:
            return Text(_num(v, fmt), "red" if v is not None and bad else "")

        t.add_row(
            # Text, not str: role, group and mode are free text from the network, which a
            # str cell would parse as rich markup.
            Text(aid), Text(r["role"] or "?"), Text(r["group"] or "?"), st,
            Text(r["mode"] or "—") if not r.get("warning") else
            Text(f"{r['mode'] or '—'}: {r['warning']}", "bold red"),
            "—" if r["armed"] is None else ("yes" if r["armed"] else "no"),
            Text("—") if r["degraded"] is None else
            (Text("YES", "yellow") if r["degraded"] else Text("no")),
            flag(hb, hb is not None and hb > _HEARTBEAT_WARN_S),
            flag(nb, nb is not None and nb > _NEIGHBOUR_WARN_S),
            _num(r["loop_rate_hz"], ".1f"), _num(r["tracking_error_m"]),
            _num(r["leader_observer_error"], ".3f"), _num(r["state_observer_error"], ".3f"),
            flag(near, near is not None and ca is not None and near < ca),
            flag(r["safety_events"], bool(r["safety_events"]), "d"),
            _num(r["alt_m"], ".1f"),
            style="dim" if status == "silent" else None,
        )

    g = Table(title="groups", title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
              show_edge=False, collapse_padding=True)
    for name in ("group", "followers live", "min dist m", "max dist m", "band m", "λ2"):
        g.add_column(name, justify="left" if name == "group" else "right", no_wrap=True)
    for gid, r in groups.items():
        lo, hi, lam = r["min_distance"], r["max_distance"], r["lambda2"]
        g.add_row(
            Text(gid), f"{r['live_followers']}/{r['followers']}",
            Text(_num(lo), "bold red" if lo is not None and ca is not None and lo < ca else "green"
                 if lo is not None and ca is not None else ""),
            Text(_num(hi), "bold red" if hi is not None and cm is not None and hi > cm else "green"
                 if hi is not None and cm is not None else ""),
            f"[{_num(ca, 'g')}, {_num(cm, 'g')}]",
            Text(_num(lam, ".3f"), "" if lam is None else
                 ("bold red" if lam <= _CONNECTED_EPS else "green")),
        )
    return Group(title, t, g)


# --------------------------------------------------------------------------- recording

_NUM = {"type": "number"}
_OPT = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": _NUM}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _schema(title: str, description: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": description, "type": "object", "properties": props,
            "required": list(props)}


NET_SCHEMAS: dict[str, dict] = {
    "gfmav.NetMeta": _schema("gfmav.NetMeta", "What the monitor listened to.", {
        "format": {"const": "gfmav.net"}, "version": {"type": "integer"}, "mission": _STR,
        "mission_file": {"type": ["string", "null"]},
        "connect": {"type": "array", "items": _STR}, "started_wall_s": _NUM,
        "roster": {"type": "object", "description": "agent id -> {role, group}"},
        "D_CA_min_m": _OPT, "D_CM_max_m": _OPT}),
    "gfmav.NetTelemetry": _schema("gfmav.NetTelemetry", "One TelemetryMsg as received.", {
        "agent": _STR, "seq": {"type": "integer"}, "stamp_s": _NUM, "wall_s": _NUM,
        "role": _STR, "group": _STR, "mode": _STR, "armed": _BOOL, "degraded": _BOOL,
        "heartbeat_age_s": _OPT,
        "neighbour_ages_s": {"type": "object", "additionalProperties": _NUM},
        "loop_rate_hz": _NUM, "tracking_error_m": _OPT, "leader_observer_error": _OPT,
        "state_observer_error": _OPT, "nearest_distance_m": _OPT,
        "safety_events": {"type": "integer"}, "alt_m": _NUM, "y": _VEC,
        "warning": {"type": ["string", "null"]}}),
    "gfmav.NetState": _schema("gfmav.NetState", "One StateMsg as received.", {
        "agent": _STR, "seq": {"type": "integer"}, "stamp_s": _NUM, "wall_s": _NUM,
        "y": _VEC, "yhat": _VEC, "degraded": _BOOL, "leader": _BOOL,
        "vel": {"type": ["array", "null"], "items": _NUM},
        "eta": {"type": ["array", "null"], "items": _NUM}}),
    "gfmav.NetPresence": _schema("gfmav.NetPresence", "A liveliness token change.", {
        "agent": _STR, "alive": _BOOL}),
    "gfmav.NetMalformed": _schema("gfmav.NetMalformed", "A refused payload.", {
        "key": _STR, "reason": _STR, "size": {"type": "integer"}, "head_hex": _STR}),
}

TOPIC_NET_META = "/gfmav/net/meta"
TOPIC_NET_TELEMETRY = "/gfmav/net/telemetry/"
TOPIC_NET_STATE = "/gfmav/net/state/"
TOPIC_NET_PRESENCE = "/gfmav/net/presence"
TOPIC_NET_MALFORMED = "/gfmav/net/malformed"


def _ns(t_s: float) -> int:
    return max(0, int(round(t_s * 1e9)))


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _msg_dict(msg: Any) -> dict:
    out = {}
    for f in fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, Mapping):
            v = dict(v)
        out[f.name] = v
    return out


class NetRecorder:
    """MCAP recording of the traffic the monitor receives (channels: module docstring).

    Parameters
    ----------
    path : str or Path
        The file to write (overwritten).
    info : MissionInfo
        Written into the meta message.
    connect : list of str
        The Zenoh endpoints the monitor connected to (meta).
    flush_period_s : float
        Wall time between two chunk flushes (:meth:`tick` flushes when it has passed).

    Raises
    ------
    RecordingError
        If the file cannot be created.

    Notes
    -----
    Use as a context manager, or call :meth:`close`, which writes the MCAP index.
    """

    def __init__(self, path: str | Path, info: MissionInfo, connect: list[str],
                 flush_period_s: float = FLUSH_PERIOD_S) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.messages = 0
        self._period = float(flush_period_s)
        self._closed = False
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{path}: cannot write the recording ({exc.strerror})") from None
        try:
            self._writer = Writer(self._file)
            self._writer.start(profile="", library=f"gfmav-monitor/{__version__}; mcap-python")
            self._schema = {name: self._writer.register_schema(name, "jsonschema", _dumps(s))
                            for name, s in NET_SCHEMAS.items()}
            self._channels: dict[str, int] = {}
            now = time.time()
            self._put(TOPIC_NET_META, "gfmav.NetMeta", {
                "format": "gfmav.net", "version": 1, "mission": info.name,
                "mission_file": info.path, "connect": list(connect), "started_wall_s": now,
                "roster": {a: {"role": r, "group": info.groups.get(a)}
                           for a, r in info.roles.items()},
                "D_CA_min_m": info.D_CA_min, "D_CM_max_m": info.D_CM_max}, now, now)
            self.flush()
        except BaseException:
            self._file.close()
            raise
        self._last_flush = time.monotonic()

    def _put(self, topic: str, schema: str, obj: dict, log_s: float, publish_s: float) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._writer.register_channel(
                topic, "json", self._schema[schema])
        self._writer.add_message(ch, _ns(log_s), _dumps(obj), _ns(publish_s))
        self.messages += 1

    def telemetry(self, msg: TelemetryMsg, arrival_wall_s: float) -> None:
        """Record one telemetry message that arrived at `arrival_wall_s` (unix s)."""
        self._put(TOPIC_NET_TELEMETRY + msg.agent, "gfmav.NetTelemetry", _msg_dict(msg),
                  arrival_wall_s, msg.wall_s)

    def state(self, msg: StateMsg, arrival_wall_s: float) -> None:
        """Record one state message that arrived at `arrival_wall_s` (unix s)."""
        self._put(TOPIC_NET_STATE + msg.agent, "gfmav.NetState", _msg_dict(msg),
                  arrival_wall_s, msg.wall_s)

    def presence(self, agent: str, alive: bool, arrival_wall_s: float) -> None:
        """Record a liveliness token change."""
        self._put(TOPIC_NET_PRESENCE, "gfmav.NetPresence", {"agent": agent, "alive": alive},
                  arrival_wall_s, arrival_wall_s)

    def malformed(self, key: str, reason: str, data: bytes, arrival_wall_s: float) -> None:
        """Record a refused payload (its size and first 32 bytes)."""
        self._put(TOPIC_NET_MALFORMED, "gfmav.NetMalformed",
                  {"key": key, "reason": reason, "size": len(data), "head_hex": data[:32].hex()},
                  arrival_wall_s, arrival_wall_s)

    def tick(self) -> None:
        """Flush if the flush period has passed since the last flush."""
        if time.monotonic() - self._last_flush >= self._period:
            self.flush()

    def flush(self) -> None:
        """Close the current chunk and push it to the operating system."""
        if not self._closed:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the MCAP index and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> NetRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# --------------------------------------------------------------------------- the live side


class _Inbox:
    """Zenoh subscribers of one mission; the callbacks only queue what arrives."""

    def __init__(self, session, mission: str, clock: Callable[[], float]) -> None:
        import zenoh

        from gfmav.bus.keys import all_presence_key, all_state_key, all_telemetry_key

        self._put_kind = zenoh.SampleKind.PUT
        self._clock = clock
        # Bounded, so a stalled terminal cannot exhaust memory: the oldest samples go first.
        self._queue: deque[tuple[str, str, bytes, float]] = deque(maxlen=_INBOX_MAX)
        self._lock = threading.Lock()
        self._subscribers = [
            session.declare_subscriber(all_telemetry_key(mission),
                                       lambda s: self._hand_over("telemetry", s)),
            session.declare_subscriber(all_state_key(mission),
                                       lambda s: self._hand_over("state", s)),
            session.liveliness().declare_subscriber(
                all_presence_key(mission), lambda s: self._hand_over("presence", s),
                history=True),
        ]

    def _hand_over(self, topic: str, sample) -> None:
        # Runs on Zenoh's thread. A DELETE on a liveliness key is a withdrawn token.
        put = sample.kind == self._put_kind
        data = sample.payload.to_bytes() if topic != "presence" else (b"1" if put else b"")
        if topic != "presence" and not put:
            return
        with self._lock:
            self._queue.append((topic, str(sample.key_expr), data, self._clock()))

    def drain(self) -> list[tuple[str, str, bytes, float]]:
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self._subscribers = []


class _Monitor:
    """Decodes what the inbox received into :class:`AgentEntry` values (and records it)."""

    def __init__(self, info: MissionInfo, inbox: _Inbox, recorder: NetRecorder | None,
                 clock: Callable[[], float], wall_offset_s: float) -> None:
        self.info = info
        self.entries: dict[str, AgentEntry] = {}
        self.malformed = 0
        self.last_new_s = clock()
        self._inbox = inbox
        self._recorder = recorder
        self._clock = clock
        self._wall = wall_offset_s

    def pump(self) -> None:
        from gfmav.bus.keys import parse_key
        from gfmav.bus.payload import PayloadError, StateMsg, TelemetryMsg, decode

        expected = {"telemetry": TelemetryMsg, "state": StateMsg}
        rec = self._recorder
        for topic, key, data, t in self._inbox.drain():
            try:
                mission, agent, _ = parse_key(key)
            except ConfigError:
                continue  # the wildcards match only gfmav keys; a name may still be bad
            if mission != self.info.name:
                continue
            if topic == "presence":
                self._update(agent, t, present=bool(data))
                if rec:
                    rec.presence(agent, bool(data), t + self._wall)
                continue
            try:
                msg = decode(data)
                if not isinstance(msg, expected[topic]):
                    raise PayloadError(f"a {type(msg).__name__} on a {topic} key")
                if msg.agent != agent:
                    raise PayloadError(f"{topic} of {msg.agent!r} on the key of {agent!r}")
            except PayloadError as exc:
                self.malformed += 1
                if rec:
                    rec.malformed(key, str(exc), data, t + self._wall)
                continue
            if topic == "telemetry":
                self._update(agent, t, telemetry=msg, telemetry_s=t)
                if rec:
                    rec.telemetry(msg, t + self._wall)
            else:
                self._update(agent, t, state=msg, state_s=t)
                if rec:
                    rec.state(msg, t + self._wall)
        if rec:
            rec.tick()

    def _update(self, agent: str, t: float, **changes: Any) -> None:
        old = self.entries.get(agent)
        if old is None:
            self.last_new_s = t
            old = AgentEntry()
        self.entries[agent] = replace(old, **changes)

    def snapshot(self) -> dict:
        return snapshot(self.entries, self.info, self._clock(), self.malformed)

    def settled(self) -> bool:
        """Every agent known (roster, token, traffic) has sent telemetry, none new of late."""
        known = set(self.entries) | set(self.info.roles)
        if not known or self._clock() - self.last_new_s < SETTLE_S:
            return False
        return all(a in self.entries and self.entries[a].telemetry is not None for a in known)


def _positive(value: float, flag: str, allow_zero: bool = False) -> float:
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise GfmavError(f"{flag} must be {'>= 0' if allow_zero else '> 0'}, got {value:g}")
    return value


def cmd_monitor(args) -> int:
    """Run ``gfmav monitor`` (see the module docstring)."""
    from gfmav.bus.session import open_session

    info = mission_info(args.mission)
    refresh_hz = _positive(args.refresh_hz, "--refresh-hz")
    timeout_s = _positive(args.timeout, "--timeout", allow_zero=True)
    connect = list(args.zenoh_connect) or [DEFAULT_CONNECT]
    secure = {}
    folder = args.secure
    if folder is None:
        # as gfmav run finds its keys: gfmav keys output beside the mission file
        from gfmav.bus.security import keys_beside

        beside = keys_beside(args.mission if args.mission and args.mission.endswith(".toml")
                             else None, info.name)
        folder = str(beside) if beside.is_dir() else None
    if folder is not None:
        # the read-only monitor identity of the mission's key folder, through its router
        from gfmav.bus.security import MONITOR, load_keys

        secure = {"tls": load_keys(folder, info.name).identity(MONITOR)}
        connect = [e.replace("tcp/", "tls/", 1) if e.startswith("tcp/") else e for e in connect]
    clock = time.monotonic
    # The session first: a bad endpoint must not leave an empty recording behind.
    with open_session(connect, (), args.zenoh_config,
                      mode="client" if secure else args.zenoh_mode, **secure) as session:
        recorder = NetRecorder(args.record, info, connect) if args.record else None
        try:
            inbox = _Inbox(session, info.name, clock)
            try:
                mon = _Monitor(info, inbox, recorder, clock, time.time() - clock())
                note = f"recording {args.record}" if args.record else None
                if args.once:
                    _once(mon, timeout_s, args.json, note)
                else:
                    _watch(mon, refresh_hz, args.json, note)
            finally:
                inbox.close()
        finally:
            if recorder is not None:
                recorder.close()
    return 0


def _once(mon: _Monitor, timeout_s: float, as_json: bool, note: str | None) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        mon.pump()
        if mon.settled() or time.monotonic() >= deadline:
            break
        time.sleep(0.02)
    snap = mon.snapshot()
    if as_json:
        print(json.dumps(snap), flush=True)
    else:
        from rich.console import Console

        Console().print(render(snap, note))


def _watch(mon: _Monitor, refresh_hz: float, as_json: bool, note: str | None) -> None:
    from rich.console import Console
    from rich.live import Live

    period = 1.0 / refresh_hz
    try:
        if as_json:
            while True:
                mon.pump()
                print(json.dumps(mon.snapshot()), flush=True)
                time.sleep(period)
        mon.pump()
        with Live(render(mon.snapshot(), note), console=Console(), auto_refresh=False) as live:
            while True:
                time.sleep(period)
                mon.pump()
                live.update(render(mon.snapshot(), note), refresh=True)
    except KeyboardInterrupt:
        pass  # the normal way to leave the monitor


def add_subcommands(sub) -> None:
    """Register ``gfmav monitor`` on the CLI's subparsers."""
    s = sub.add_parser("monitor", help="live dashboard of a running mission (Zenoh telemetry)")
    s.add_argument("--mission", metavar="NAME_OR_FILE", default=None,
                   help=f"mission name or mission file (default: {DEFAULT_MISSION})")
    s.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_CONNECT})")
    s.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="Zenoh mode (client: through a zenohd router)")
    s.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    s.add_argument("--secure", metavar="DIR",
                   help="key folder of gfmav keys: connect over mutual TLS as the mission's "
                        "read-only monitor identity (tcp/ endpoints become tls/; default: the "
                        "folder beside the mission file, as gfmav run finds it, else plain)")
    s.add_argument("--once", action="store_true", help="print one snapshot and exit")
    s.add_argument("--json", action="store_true", help="JSON snapshots instead of the dashboard")
    s.add_argument("--timeout", type=float, default=3.0, metavar="S",
                   help="with --once: longest wait for data, s (default 3)")
    s.add_argument("--record", metavar="FILE", help="record the received traffic as MCAP")
    s.add_argument("--refresh-hz", type=float, default=4.0, metavar="HZ",
                   help="dashboard refresh rate (default 4)")
    s.set_defaults(func=cmd_monitor)
