"""Mission files (``mission/*.toml``): groups, leaders, followers, topology, formation,
safety, design parameters, horizon. Parsed once into frozen dataclasses, validated at load.

The format is documented in the README ("Mission files"); ``mission/atmospheric_monitoring.toml``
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
from gfmav.core.formation import ExpressionError, ExpressionFormation, Formation, RotatingPolygon
from gfmav.core.graph import Topology
from gfmav.core.potential import PAIR_MODES, SafetyParams
from gfmav.errors import ConfigError
from gfmav.tomlkit import Table, read_toml
from gfmav.vehicle import VehicleProfile, load_vehicle

__all__ = ["Agent", "Group", "Origin", "Safety", "Mission", "load_mission", "default_mission_path"]

DEFAULT_MISSION = "atmospheric_monitoring"
_ID = re.compile(r"^[A-Za-z0-9_\-]+$")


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
                                    lqr_Q=a.vehicle.lqr_Q, lqr_R=a.vehicle.lqr_R)
                       for a in self.followers],
        )


def default_mission_path() -> Path:
    """The embedded default mission (works from any directory and after a wheel install)."""
    shipped = Path(str(resources.files("gfmav").joinpath("data", "mission", f"{DEFAULT_MISSION}.toml")))
    if shipped.is_file():
        return shipped
    return Path(__file__).resolve().parent.parent / "mission" / f"{DEFAULT_MISSION}.toml"


def _check_id(t: Table, key: str, value: str) -> str:
    if not _ID.match(value):
        raise t.error(key, f"{value!r}: ids use letters, digits, '_' and '-' only")
    return value


def load_mission(path: str | Path | None = None) -> Mission:
    """Read and validate a mission file (the embedded default when ``path`` is None).

    Raises
    ------
    ConfigError
        One line naming the file and key (or agent) and what was expected.
    """
    path = default_mission_path() if path is None else Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder, not a mission file")
    t = Table(read_toml(path), str(path))
    base = path.resolve().parent
    name = _check_id(t, "name", t.str("name", path.stem))
    description = t.str("description", "")
    horizon = t.float("horizon_s", gt=0)
    rate = t.float("rate_hz", 50.0, gt=0)

    lm = t.table("leader_model")
    A0 = lm.matrix("A0")
    if A0.shape[0] != A0.shape[1]:
        raise lm.error("A0", f"must be square, got {A0.shape[0]}x{A0.shape[1]}")
    n0 = A0.shape[0]
    C0 = lm.matrix("C0")
    if C0.shape != (2, n0):
        raise lm.error("C0", f"must be 2x{n0} (horizontal position), got {C0.shape[0]}x{C0.shape[1]}")
    lm.done()

    Q = mu = None
    dt = t.table("design", None)
    if dt is not None:
        Q = dt.matrix("Q", None, shape=(n0, n0))
        mu = dt.float("mu", None, gt=0)
        dt.done()

    ot = t.table("origin", None)
    origin = Origin(47.397742, 8.545594, 488.0)  # PX4 SITL's default home
    if ot is not None:
        origin = Origin(ot.float("lat_deg"), ot.float("lon_deg"), ot.float("alt_m", 0.0))
        if not -90 <= origin.lat_deg <= 90:
            raise ot.error("lat_deg", f"must be in [-90, 90], got {origin.lat_deg:g}")
        if not -180 <= origin.lon_deg <= 180:
            raise ot.error("lon_deg", f"must be in [-180, 180], got {origin.lon_deg:g}")
        ot.done()

    # ---- initial-state recipe for followers without x0
    it = t.table("initial", None)
    rng = spread = None
    if it is not None:
        seed = it.int("seed", ge=0)
        st = it.table("spread_m", None)
        spread = {}
        if st is not None:
            for k in list(st.data):
                spread[k] = st.float(k, gt=0)
            st.done()
        rng = np.random.default_rng(seed)
        it.done()

    # ---- groups
    group_tables = t.tables("groups")
    if not group_tables:
        raise t.error("groups", "at least one group is needed")
    groups_raw = {}
    for gt in group_tables:
        gid = _check_id(gt, "id", gt.str("id"))
        if gid in groups_raw:
            raise gt.error("id", f"group {gid!r} is defined twice")
        ft = gt.table("formation", None)
        groups_raw[gid] = dict(table=gt, altitude=gt.float("altitude_m"), formation=ft)

    # ---- agents
    leaders_t = t.tables("leaders")
    followers_t = t.tables("followers")
    ids: set[str] = set()
    leader_of: dict[str, str] = {}
    agents: list[dict] = []
    for lt in leaders_t:
        aid = _check_id(lt, "id", lt.str("id"))
        if aid in ids:
            raise lt.error("id", f"agent {aid!r} is defined twice")
        ids.add(aid)
        gid = lt.str("group")
        if gid not in groups_raw:
            raise lt.error("group", f"unknown group {gid!r}")
        if gid in leader_of:
            raise lt.error("group", f"group {gid!r} already has leader {leader_of[gid]!r}")
        leader_of[gid] = aid
        x0 = lt.vector("x0", length=n0)
        alt = lt.float("altitude_m")
        vehicle = load_vehicle(lt.str("vehicle", "multirotor_velocity"), base)
        lt.done()
        agents.append(dict(id=aid, role="leader", group=gid, vehicle=vehicle, x0=x0, altitude_m=alt))
    missing = [g for g in groups_raw if g not in leader_of]
    if missing:
        raise t.error("leaders", f"group {missing[0]!r} has no leader")

    members: dict[str, list[str]] = {g: [] for g in groups_raw}
    for ft in followers_t:
        aid = _check_id(ft, "id", ft.str("id"))
        if aid in ids:
            raise ft.error("id", f"agent {aid!r} is defined twice")
        ids.add(aid)
        gid = ft.str("group")
        if gid not in groups_raw:
            raise ft.error("group", f"unknown group {gid!r}")
        members[gid].append(aid)
        vehicle = load_vehicle(ft.str("vehicle"), base)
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
        alt = ft.float("altitude_m", groups_raw[gid]["altitude"])
        K1 = ft.matrix("K1", None, shape=(vehicle.model.m, n))
        L0 = ft.matrix("L0", None, shape=(n, 2))
        h = ft.raw("h", None)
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
            r = ft.float("radius_m", gt=0)
            w = ft.float("rate_rad_s", 1.0)
            step = ft.float("phase_step_rad", 2 * math.pi / len(fol))
            ph0 = ft.float("phase0_rad", 0.0)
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
                if not isinstance(h, list) or len(h) != n0 or not all(isinstance(s, str | int | float)
                                                                       for s in h):
                    raise a["table"].error("h", f"expected {n0} expressions of t (strings)")
                try:
                    a["formation"] = ExpressionFormation.parse([str(s) for s in h])
                except ExpressionError as e:
                    raise a["table"].error("h", str(e)) from None
                bad = a["formation"].h(np.linspace(0, horizon, 101))
                if not np.all(np.isfinite(bad)):
                    raise a["table"].error("h", "is not finite everywhere on [0, horizon_s]")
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
    for k, e in enumerate(tt.raw("edges")):
        where = f"edges[{k}]"
        if not (isinstance(e, list) and len(e) in (2, 3) and all(isinstance(v, str) for v in e[:2])):
            raise tt.error(where, "an edge is [from, to] or [from, to, weight]")
        a, b = e[0], e[1]
        for v in (a, b):
            if v not in index:
                raise tt.error(where, f"{v!r} is not a follower")
        if a == b:
            raise tt.error(where, f"self-loop on {a!r}")
        w = e[2] if len(e) == 3 else 1.0
        if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w):
            raise tt.error(where, "weight must be a finite number")
        # an edge [from, to] means `to` receives from `from`: a_{to,from} = w
        adjacency[index[b], index[a]] += w
        if not directed:
            adjacency[index[a], index[b]] += w
    pt = tt.table("pinning")
    for key in list(pt.data):
        if key not in index:
            raise pt.error(key, "is not a follower")
        pinning[index[key]] = pt.float(key, ge=0)
    pt.done()
    tt.done()

    # ---- safety
    sft = t.table("safety")
    pairs = sft.str("pairs", "group", PAIR_MODES)
    params = SafetyParams(**{k: sft.float(k, gt=0) for k in (
        "D_CA_min", "D_CA_max", "D_CA_max_exp", "k_CA", "v_CA",
        "D_CM_max", "D_CM_min", "D_CM_min_exp", "k_CM", "v_CM")})
    problems = params.problems()
    if problems:
        raise sft.error("D_*", f"inconsistent safety distances: {problems[0]}")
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
        safety=Safety(params=params, pairs=pairs),
    )
