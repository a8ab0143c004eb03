"""What ``gfmav monitor`` knows and shows, without the network: what was received from each
agent (:class:`AgentEntry`), what is known of the mission besides (:class:`MissionInfo`,
:func:`mission_info`), and the state of the mission from them (:func:`snapshot`, the JSON
object of ``gfmav monitor --json``; "the module docstring" below is :mod:`gfmav.monitor`'s,
which describes it), with each group's algebraic connectivity
(:func:`algebraic_connectivity`).

Imports numpy, :mod:`gfmav.errors`, and (deferred) :mod:`gfmav.mission` and
:mod:`gfmav.bus.keys`; the bus's message classes only for annotations.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gfmav.errors import ConfigError

if TYPE_CHECKING:
    from gfmav.bus.payload import StateMsg, TelemetryMsg

DEFAULT_MISSION = "atmospheric_monitoring"
"""Mission name used without ``--mission`` (the embedded default mission's)."""

SILENT_AFTER_S = 2.0
"""An agent whose latest telemetry is older than this is SILENT, in s."""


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
    vertical: bool = False
    """The followers fly altitude slots (``[safety] vertical = "slots"``): a group's distances
    are then taken in three dimensions, with each agent's telemetry ``alt_m``."""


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
        vertical=m.safety.vertical == "slots",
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
            positions[aid] = (tuple(y) + (float(t.alt_m),)
                              if info.vertical and t is not None and t.alt_m is not None else y)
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
