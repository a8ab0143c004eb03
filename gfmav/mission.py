"""Mission files (``mission/*.toml``): groups, leaders, followers, topology, formation,
safety, design parameters, horizon. Parsed once into frozen dataclasses, validated at load.

The format is documented in docs/files.md ("Mission files"); ``mission/atmospheric_monitoring.toml``
is the paper's example (SPEC §2) and the embedded default.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from gfmav.core.design import FollowerSpec, Problem
from gfmav.core.formation import (
    ExpressionError,
    ExpressionFormation,
    Formation,
    RotatingPolygon,
    check_bounded,
)
from gfmav.core.graph import Topology
from gfmav.core.potential import PAIR_MODES, SafetyParams
from gfmav.errors import ConfigError
from gfmav.strict_toml import Table, check_number, read_toml, show_value
from gfmav.vehicle import MAX_STATES, VehicleProfile, load_vehicle, resolve_vehicle

__all__ = ["Agent", "Group", "Origin", "Safety", "Mission", "load_mission", "default_mission_path"]

DEFAULT_MISSION = "atmospheric_monitoring"

# Ids are Zenoh key chunks: the rule of gfmav.bus.keys.check_name (not imported here, as the
# bus package imports zenoh; tests/test_bad_input.py checks that the two agree).
MAX_ID_LEN = 64
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")

# Ranges of the mission's numbers: wide enough for any formation flown, narrow enough that
# no value can overflow, stall the integrator or a plot.
MAX_AGENTS = 20_000
"""Most leaders plus followers (the adjacency is dense, M x M: 3.2 GB at the limit)."""
MAX_HORIZON_S = 3600.0
"""Longest horizon, s (an hour: longer than a multirotor's battery)."""
MAX_RATE_HZ = 1000.0
"""Fastest tick rate, Hz."""
MAX_DISTANCE_M = 1e4
"""Largest formation radius, spread or safety distance, m."""
ALTITUDE_RANGE_M = (-1000.0, 1e4)
"""Altitudes above the origin and of the origin above sea level, m."""
MAX_TURN_RATE_RAD_S = 10.0
"""Fastest turn of a rotating polygon, rad/s (either sense)."""
MAX_WEIGHT = 1e3
"""Largest magnitude of an edge or pinning weight."""
MAX_MU = 1e3
"""Largest coupling gain μ (the paper's is 2.68)."""
MAX_FIELD_GAIN = 1e3
"""Largest k_CA, k_CM."""
MAX_FIELD_EXPONENT = 20.0
"""Largest v_CA, v_CM."""
MAX_FIELD_FORCE = 1e6
"""Largest peak field magnitude f̄_CA, |f̄_CM| (SPEC §3.3)."""
MIN_FIELD_GAP_M = 1e-3
"""Smallest gap between consecutive safety distances, m (the fields' ω = π / gap)."""
MAX_FORMATION = 1e5
"""Largest magnitude of an expression formation's h and h' over the horizon (m, m/s)."""


@dataclass(frozen=True)
class Origin:
    """Geodetic origin of the mission frame (north, east, up)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    """Altitude of the origin above mean sea level, m."""


@dataclass(frozen=True, eq=False)
class Agent:
    """A leader or a follower of the mission."""

    id: str
    role: str
    """``leader`` or ``follower``."""
    group: str
    vehicle: VehicleProfile
    x0: np.ndarray
    """Initial state; for a leader in the leader model's state space, for a follower in its
    profile's; the output ``C x0`` is the mission-frame north/east position."""
    altitude_m: float
    """Altitude held above the mission origin, m."""
    instance: int
    """0-based index in :attr:`Mission.agents` (the stub's instance, PX4 SITL's ``-i``)."""
    K1: np.ndarray | None = None
    L0: np.ndarray | None = None
    formation: Formation | None = None

    @property
    def is_leader(self) -> bool:
        return self.role == "leader"


BARRIER_KINDS = ("braking", "none")
VERTICAL_KINDS = ("slots", "none")
VERTICAL_ALLOWANCE_M = 0.5
"""The default slot step's allowance over ``D_CA,min``: what the altitude loops may be off."""


@dataclass(frozen=True, eq=False)
class Group:
    id: str
    leader: str
    followers: tuple[str, ...]
    altitude_m: float


@dataclass(frozen=True, eq=False)
class Safety:
    params: SafetyParams
    pairs: str
    """Which follower pairs carry fields: ``group`` (default), ``all`` or ``edges``."""
    barrier: str = "braking"
    """``braking``: law (21) filtered by the delay-aware braking barrier
    (:mod:`gfmav.core.barrier`, ``docs/barrier.md``); ``none``: law (21) alone."""
    barrier_margin_m: float = 0.5
    """``D_s − D_CA,min``: what the barrier keeps beyond ``D_CA,min`` at the predicted state, m."""
    barrier_accel_m_s2: float | None = None
    """Braking acceleration each follower counts on, m/s²; None: 0.5 of the least any
    follower's profile can fly (:func:`gfmav.sampled_sim.available_accel`)."""
    barrier_gamma_per_s: float = 1.0
    """``γ`` of the barrier condition ``ḣ ≥ −γ h``, 1/s."""
    vertical: str = "none"
    """``slots``: a follower whose pair the barrier can no longer keep apart in the plane
    takes an altitude slot of its own (:mod:`gfmav.core.vertical`); ``none``: the plane only."""
    vertical_step_m: float = 0.0
    """``Δ`` between two slots, m (with ``vertical = "slots"``: > ``D_CA,min``; default
    ``D_CA,min`` + :data:`VERTICAL_ALLOWANCE_M`)."""


@dataclass(frozen=True, eq=False)
class Mission:
    name: str
    path: str
    description: str
    horizon_s: float
    rate_hz: float
    A0: np.ndarray
    C0: np.ndarray
    Q: np.ndarray | None
    mu: float | None
    origin: Origin
    groups: tuple[Group, ...]
    agents: tuple[Agent, ...]
    topology: Topology
    safety: Safety

    @property
    def leaders(self) -> list[Agent]:
        return [a for a in self.agents if a.is_leader]

    @property
    def followers(self) -> list[Agent]:
        return [a for a in self.agents if not a.is_leader]

    def agent(self, agent_id: str) -> Agent:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ConfigError(f"{self.path}: no agent {agent_id!r} (agents: "
                          f"{', '.join(a.id for a in self.agents)})")

    def leader_of(self, group_id: str) -> Agent:
        g = next(g for g in self.groups if g.id == group_id)
        return self.agent(g.leader)

    def problem(self) -> Problem:
        """The mission as Algorithm 1 sees it."""
        return Problem(
            A0=self.A0, C0=self.C0, Q=self.Q, mu=self.mu, horizon_s=self.horizon_s,
            topology=self.topology,
            followers=[FollowerSpec(id=a.id, model=a.vehicle.model, formation=a.formation,
                                    K1=a.K1 if a.K1 is not None else a.vehicle.K1,
                                    L0=a.L0 if a.L0 is not None else a.vehicle.L0,
                                    lqr_Q=a.vehicle.lqr_Q, lqr_R=a.vehicle.lqr_R,
                                    disturbance=a.vehicle.estimates_disturbance)
                       for a in self.followers],
            leaders=[FollowerSpec(id=a.id, model=a.vehicle.model,
                                  formation=ExpressionFormation.parse(["0"] * self.A0.shape[0]),
                                  K1=a.vehicle.K1, L0=a.vehicle.L0, lqr_Q=a.vehicle.lqr_Q,
                                  lqr_R=a.vehicle.lqr_R,
                                  disturbance=a.vehicle.estimates_disturbance)
                     for a in self.leaders],
        )


def default_mission_path() -> Path:
    """The embedded default mission (works from any directory and after a wheel install)."""
    shipped = Path(str(resources.files("gfmav").joinpath("data", "mission", f"{DEFAULT_MISSION}.toml")))
    if shipped.is_file():
        return shipped
    return Path(__file__).resolve().parent.parent / "mission" / f"{DEFAULT_MISSION}.toml"


def _id(t: Table, key: str, default=None) -> str:
    """An id: 1 to 64 ASCII letters, digits, '_', '-', '.', starting with a letter or digit."""
    value = t.str(key) if default is None else t.str(key, default)
    if len(value) > MAX_ID_LEN or not _ID.fullmatch(value) or not value.isascii():
        raise t.error(key, f"{show_value(value)}: an id is 1 to {MAX_ID_LEN} ASCII letters, digits, "
                           "'_', '-', '.', starting with a letter or digit (a Zenoh key chunk)")
    return value


def _altitude(t: Table, key: str, default=None) -> float:
    lo, hi = ALTITUDE_RANGE_M
    return t.float(key, ge=lo, le=hi) if default is None else t.float(key, default, ge=lo, le=hi)


def _profile(t: Table, base: Path, cache: dict, default=None) -> VehicleProfile:
    """The profile a leader or follower names; a name that resolves to no profile is reported
    at the mission's key, a bad profile in its own file."""
    ref = t.str("vehicle", max_len=4096) if default is None else t.str("vehicle", default, max_len=4096)
    try:
        path = resolve_vehicle(ref, base)
    except ConfigError as e:
        raise t.error("vehicle", str(e)) from None
    if path not in cache:
        cache[path] = load_vehicle(path)
    return cache[path]


def _slots(ft: Table, fol: list[dict], phase0: float, step: float, radius: float) -> None:
    """Refuse a polygon that puts two followers of a group on the same slot (less than 1 mm
    apart on the circle; ``phase_step_rad = 0`` puts them all on one)."""
    turn = 2 * math.pi
    slots = sorted(((phase0 + k * step) % turn, k) for k in range(len(fol)))
    for (p1, k1), (p2, k2) in zip(slots, slots[1:] + slots[:1], strict=True):
        chord = 2 * radius * abs(math.sin((p2 - p1) / 2))
        if k1 != k2 and chord < 1e-3:
            first, second = sorted((k1, k2))
            raise ft.error("phase_step_rad", f"{step:g} puts followers {fol[first]['id']} and "
                                             f"{fol[second]['id']} on the same slot of the polygon")


def _fields(sft: Table, p: SafetyParams) -> None:
    """Refuse fields too stiff to integrate: two safety distances closer than MIN_FIELD_GAP_M
    (the fields' ω = π / gap) or a peak f̄ above MAX_FIELD_FORCE."""
    names = ("D_CA_min", "D_CA_max", "D_CA_max_exp", "D_CM_min_exp", "D_CM_min", "D_CM_max")
    for lo, hi in zip(names, names[1:], strict=False):
        if getattr(p, hi) - getattr(p, lo) < MIN_FIELD_GAP_M:
            raise sft.error(hi, f"must exceed {lo} by at least {MIN_FIELD_GAP_M:g} m, got "
                                f"{getattr(p, hi):.9g} and {getattr(p, lo):.9g}")
    for key, peak in (("k_CA", p.f_bar_CA), ("k_CM", -p.f_bar_CM)):
        if not peak <= MAX_FIELD_FORCE:
            raise sft.error(key, f"gives a field peak f̄ = k D / (2 |ΔD|^v) = {peak:.3g} above "
                                 f"{MAX_FIELD_FORCE:g} (SPEC §3.3): too stiff to integrate")


def load_mission(path: str | Path | None = None) -> Mission:
    """Read and validate a mission file (the embedded default when ``path`` is None).

    Every number is checked against a stated range (the module's ``MAX_*`` constants), every
    id against the Zenoh key-chunk rule, every expression formation for finite values over
    the horizon, polygons for distinct slots.

    Raises
    ------
    ConfigError
        One line naming the file and key (or agent) and what was expected.
    """
    path = default_mission_path() if path is None else Path(path)
    t = Table(read_toml(path), str(path))
    base = path.resolve().parent
    profiles: dict[Path, VehicleProfile] = {}
    name = _id(t, "name", path.stem)
    description = t.str("description", "", max_len=4096)
    horizon = t.float("horizon_s", gt=0, le=MAX_HORIZON_S)
    rate = t.float("rate_hz", 50.0, gt=0, le=MAX_RATE_HZ)

    lm = t.table("leader_model")
    A0 = lm.matrix("A0")
    if A0.shape[0] != A0.shape[1]:
        raise lm.error("A0", f"must be square, got {A0.shape[0]}x{A0.shape[1]}")
    n0 = A0.shape[0]
    if n0 > MAX_STATES:
        raise lm.error("A0", f"at most {MAX_STATES} states, got {n0}")
    C0 = lm.matrix("C0")
    if C0.shape != (2, n0):
        raise lm.error("C0", f"must be 2x{n0} (horizontal position), got {C0.shape[0]}x{C0.shape[1]}")
    lm.done()

    Q = mu = None
    dt = t.table("design", None)
    if dt is not None:
        Q = dt.matrix("Q", None, shape=(n0, n0), definite="positive")
        mu = dt.float("mu", None, gt=0, le=MAX_MU)
        dt.done()

    ot = t.table("origin", None)
    origin = Origin(47.397742, 8.545594, 488.0)  # PX4 SITL's default home
    if ot is not None:
        origin = Origin(ot.float("lat_deg", ge=-90, le=90), ot.float("lon_deg", ge=-180, le=180),
                        _altitude(ot, "alt_m", 0.0))
        ot.done()

    # ---- groups
    group_tables = t.tables("groups", max_len=MAX_AGENTS)
    if not group_tables:
        raise t.error("groups", "at least one group is needed")
    groups_raw = {}
    for gt in group_tables:
        gid = _id(gt, "id")
        if gid in groups_raw:
            raise gt.error("id", f"group {gid!r} is defined twice")
        ft = gt.table("formation", None)
        groups_raw[gid] = dict(table=gt, altitude=_altitude(gt, "altitude_m"), formation=ft)

    # ---- initial-state recipe for followers without x0
    it = t.table("initial", None)
    rng = spread = None
    if it is not None:
        seed = it.int("seed", ge=0, le=2**63 - 1)
        st = it.table("spread_m", None)
        spread = {}
        if st is not None:
            for k in list(st.data):
                if k not in groups_raw:
                    raise st.error(k, f"unknown group (groups: {', '.join(list(groups_raw)[:8])})")
                spread[k] = st.float(k, gt=0, le=MAX_DISTANCE_M)
            st.done()
        rng = np.random.default_rng(seed)
        it.done()

    # ---- agents
    leaders_t = t.tables("leaders", max_len=MAX_AGENTS)
    followers_t = t.tables("followers", max_len=MAX_AGENTS)
    if len(leaders_t) + len(followers_t) > MAX_AGENTS:
        raise t.error("followers", f"at most {MAX_AGENTS} agents (leaders and followers), got "
                                   f"{len(leaders_t) + len(followers_t)}")
    ids: set[str] = set()
    leader_of: dict[str, str] = {}
    agents: list[dict] = []
    for lt in leaders_t:
        aid = _id(lt, "id")
        if aid in ids:
            raise lt.error("id", f"agent {aid!r} is defined twice")
        ids.add(aid)
        gid = lt.str("group")
        if gid not in groups_raw:
            raise lt.error("group", f"unknown group {show_value(gid)}")
        if gid in leader_of:
            raise lt.error("group", f"group {gid!r} already has leader {leader_of[gid]!r}")
        leader_of[gid] = aid
        x0 = lt.vector("x0", length=n0)
        alt = _altitude(lt, "altitude_m")
        vehicle = _profile(lt, base, profiles, "multirotor_velocity")
        lt.done()
        agents.append(dict(id=aid, role="leader", group=gid, vehicle=vehicle, x0=x0, altitude_m=alt))
    missing = [g for g in groups_raw if g not in leader_of]
    if missing:
        raise t.error("leaders", f"group {missing[0]!r} has no leader")

    members: dict[str, list[str]] = {g: [] for g in groups_raw}
    for ft in followers_t:
        aid = _id(ft, "id")
        if aid in ids:
            raise ft.error("id", f"agent {aid!r} is defined twice")
        ids.add(aid)
        gid = ft.str("group")
        if gid not in groups_raw:
            raise ft.error("group", f"unknown group {show_value(gid)}")
        members[gid].append(aid)
        vehicle = _profile(ft, base, profiles)
        n = vehicle.model.n
        if ft.has("x0"):
            x0 = ft.vector("x0", length=n)
        elif rng is not None:
            s = spread.get(gid, 1.0)
            w = rng.uniform(-0.5, 0.5, size=n)
            # the paper's recipe [sϖ, ϖ, sϖ, ϖ]: positions scaled by s, velocities as drawn
            pos = np.abs(vehicle.model.C).sum(axis=0) > 0
            x0 = np.where(pos, s * w, w)
        else:
            raise ft.error("x0", f"missing (and no [initial] seed to draw it from) for follower {aid}")
        alt = _altitude(ft, "altitude_m", groups_raw[gid]["altitude"])
        K1 = ft.matrix("K1", None, shape=(vehicle.model.m, n))
        L0 = ft.matrix("L0", None, shape=None if vehicle.estimates_disturbance else (n, 2))
        h = ft.list("h", None, max_len=MAX_STATES)
        ft.done()
        agents.append(dict(id=aid, role="follower", group=gid, vehicle=vehicle, x0=x0,
                           altitude_m=alt, K1=K1, L0=L0, h=h, table=ft))
    for g, ms in members.items():
        if not ms:
            raise t.error("followers", f"group {g!r} has no follower")

    # ---- formations
    for gid, g in groups_raw.items():
        ft = g["formation"]
        fol = [a for a in agents if a["role"] == "follower" and a["group"] == gid]
        kind = "none" if ft is None else ft.str("kind", choices=("rotating_polygon", "expressions", "none"))
        if kind == "rotating_polygon":
            if n0 != 4:
                raise ft.error("kind", f"rotating_polygon needs the leader state [p_n, v_n, p_e, v_e] "
                                       f"(n0 = 4), got n0 = {n0}; use kind = \"expressions\"")
            r = ft.float("radius_m", gt=0, le=MAX_DISTANCE_M)
            w = ft.float("rate_rad_s", 1.0, ge=-MAX_TURN_RATE_RAD_S, le=MAX_TURN_RATE_RAD_S)
            step = ft.float("phase_step_rad", 2 * math.pi / len(fol), ge=-2 * math.pi, le=2 * math.pi)
            ph0 = ft.float("phase0_rad", 0.0, ge=-2 * math.pi, le=2 * math.pi)
            _slots(ft, fol, ph0, step, r)
            for k, a in enumerate(fol):
                a["formation"] = RotatingPolygon(radius_m=r, phase_rad=ph0 + k * step, rate_rad_s=w)
        elif kind == "expressions":
            pass
        else:
            for a in fol:
                a["formation"] = ExpressionFormation.parse(["0"] * n0)
        if ft is not None:
            ft.done()
        for a in fol:
            if a["h"] is not None:
                if kind != "expressions":
                    raise a["table"].error("h", f"per-follower h needs formation.kind = \"expressions\" "
                                                f"in group {gid!r}")
                h = a["h"]
                if len(h) != n0 or not all(isinstance(s, str | int | float) and not isinstance(s, bool)
                                           for s in h):
                    raise a["table"].error("h", f"expected {n0} expressions of t (strings)")
                try:
                    a["formation"] = ExpressionFormation.parse([s if isinstance(s, str) else
                                                                str(check_number(s, a["table"].at("h")))
                                                                for s in h])
                    check_bounded(a["formation"], horizon, MAX_FORMATION)
                except ExpressionError as e:
                    raise a["table"].error("h", str(e)) from None
            elif kind == "expressions":
                raise a["table"].error("h", f"missing (group {gid!r} uses expressions)")
        g["table"].done()

    # ---- topology
    fids = [a["id"] for a in agents if a["role"] == "follower"]
    index = {f: k for k, f in enumerate(fids)}
    M = len(fids)
    adjacency = np.zeros((M, M))
    pinning = np.zeros(M)
    tt = t.table("topology")
    directed = tt.bool("directed", False)
    for k, e in enumerate(tt.list("edges")):
        where = f"edges[{k}]"
        if not (isinstance(e, list) and len(e) in (2, 3) and all(isinstance(v, str) for v in e[:2])):
            raise tt.error(where, "an edge is [from, to] or [from, to, weight]")
        a, b = e[0], e[1]
        for v in (a, b):
            if v not in index:
                raise tt.error(where, f"{show_value(v)} is not a follower")
        if a == b:
            raise tt.error(where, f"self-loop on {a!r}")
        w = check_number(e[2], f"{tt.at(where)}: weight", ge=-MAX_WEIGHT, le=MAX_WEIGHT) if len(e) == 3 else 1.0
        # an edge [from, to] means `to` receives from `from`: a_{to,from} = w
        adjacency[index[b], index[a]] += w
        if not directed:
            adjacency[index[a], index[b]] += w
    pt = tt.table("pinning")
    for key in list(pt.data):
        if key not in index:
            raise pt.error(key, "is not a follower")
        pinning[index[key]] = pt.float(key, ge=0, le=MAX_WEIGHT)
    pt.done()
    tt.done()

    # ---- safety
    sft = t.table("safety")
    pairs = sft.str("pairs", "group", PAIR_MODES)
    bounds = dict(D_CA_min=MAX_DISTANCE_M, D_CA_max=MAX_DISTANCE_M, D_CA_max_exp=MAX_DISTANCE_M,
                  k_CA=MAX_FIELD_GAIN, v_CA=MAX_FIELD_EXPONENT, D_CM_max=MAX_DISTANCE_M,
                  D_CM_min=MAX_DISTANCE_M, D_CM_min_exp=MAX_DISTANCE_M, k_CM=MAX_FIELD_GAIN,
                  v_CM=MAX_FIELD_EXPONENT)
    params = SafetyParams(**{k: sft.float(k, gt=0, le=hi) for k, hi in bounds.items()})
    problems = params.problems()
    if problems:
        raise sft.error("D_*", f"inconsistent safety distances: {problems[0]}")
    _fields(sft, params)
    barrier = sft.str("barrier", "braking", BARRIER_KINDS)
    margin = sft.float("barrier_margin_m", 0.5, ge=0, le=MAX_DISTANCE_M)
    b_accel = sft.float("barrier_accel_m_s2", None, gt=0, le=1e4)
    b_gamma = sft.float("barrier_gamma_per_s", 1.0, gt=0, le=1e3)
    if b_gamma > rate:
        raise sft.error("barrier_gamma_per_s", f"{b_gamma:g} 1/s exceeds the tick rate {rate:g} Hz "
                        "(the discrete barrier needs gamma * period <= 1)")
    vertical = sft.str("vertical", "none", VERTICAL_KINDS)
    step = sft.float("vertical_step_m", params.D_CA_min + VERTICAL_ALLOWANCE_M, gt=0,
                     le=MAX_DISTANCE_M)
    if vertical != "slots" and sft.has("vertical_step_m"):
        raise sft.error("vertical_step_m", 'is read only with vertical = "slots" (here '
                        f'vertical = "{vertical}")')
    if vertical == "slots":
        if not step > params.D_CA_min:
            raise sft.error("vertical_step_m", f"{step:g} m must exceed D_CA,min = "
                            f"{params.D_CA_min:g} m (two slots, or a slot and the group "
                            "altitude, farther apart than a collision)")
        for a in agents:
            if a["role"] == "follower" and a["vehicle"].input != "velocity":
                raise sft.error("vertical", f"follower {a['id']}: altitude slots need velocity "
                                f"setpoints (their climb rate is the altitude loop), its profile "
                                f"{a['vehicle'].name} flies {a['vehicle'].input}")
    sft.done()
    t.done()

    order = [a for a in agents if a["role"] == "leader"] + [a for a in agents if a["role"] == "follower"]
    built = tuple(
        Agent(id=a["id"], role=a["role"], group=a["group"], vehicle=a["vehicle"], x0=a["x0"],
              altitude_m=a["altitude_m"], instance=k, K1=a.get("K1"), L0=a.get("L0"),
              formation=a.get("formation"))
        for k, a in enumerate(order)
    )
    groups = tuple(Group(id=g, leader=leader_of[g], followers=tuple(members[g]),
                         altitude_m=groups_raw[g]["altitude"]) for g in groups_raw)
    group_index = {g: k for k, g in enumerate(groups_raw)}
    topology = Topology(adjacency=adjacency, pinning=pinning,
                        group=np.array([group_index[a.group] for a in built if not a.is_leader]))
    return Mission(
        name=name, path=str(path), description=description, horizon_s=horizon, rate_hz=rate,
        A0=A0, C0=C0, Q=Q, mu=mu, origin=origin, groups=groups, agents=built, topology=topology,
        safety=Safety(params=params, pairs=pairs, barrier=barrier, barrier_margin_m=margin,
                      barrier_accel_m_s2=b_accel, barrier_gamma_per_s=b_gamma,
                      vertical=vertical, vertical_step_m=step if vertical == "slots" else 0.0),
    )
