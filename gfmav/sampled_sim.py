"""The offline twin of a live run: every agent's sampled-data controller
(:mod:`gfmav.core.sampled`) at the mission's tick rate, against exact zero-order-hold
vehicles, with neighbour data one tick old (what a live loop sees at best).

``gfmav simulate --sampled`` runs it; tests compare it with the continuous simulator.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import scipy.linalg as sla

from gfmav.core.barrier import BarrierParams
from gfmav.core.design import Design
from gfmav.core.plant import InnerLoop
from gfmav.core.potential import pair_indices
from gfmav.core.sampled import Bound, Peer, SampledFollower, TickInput, tick_many
from gfmav.core.tracker import OutputTracker
from gfmav.core.vertical import (
    ENTER_H_M_S,
    ESCAPE_CLIMB_M_S,
    MIN_SLOT_ALTITUDE_M,
    VerticalGuard,
    VerticalSlots,
    climb_rate,
    slot_offset,
)
from gfmav.mission import Mission
from gfmav.run import VERTICAL, RunData
from gfmav.vehicle import VehicleProfile

__all__ = ["available_accel", "barrier_for", "barrier_problems", "bound_for", "follower_controllers",
           "simulate_sampled", "vertical_for", "vertical_problems", "follower_vertical",
           "VerticalAltitude"]

BARRIER_ACCEL_FRACTION = 0.5
"""Of the least acceleration any follower can fly, what the barrier brakes with by default:
the rest is left to the nominal law and to what the linear model misses."""


def bound_for(profile: VehicleProfile) -> Bound:
    """The bound of a profile's input kind: speed, acceleration (norms) or tilt (per axis)."""
    lim = profile.limits
    return {"velocity": Bound("norm", lim.speed_m_s), "acceleration": Bound("norm", lim.accel_m_s2),
            "attitude": Bound("box", lim.tilt_rad)}[profile.input]


def available_accel(profile: VehicleProfile) -> float:
    """:meth:`gfmav.vehicle.VehicleProfile.available_accel`."""
    return profile.available_accel()


def barrier_for(mission: Mission) -> BarrierParams | None:
    """The mission's braking barrier (one for every follower: both ends of a pair must see the
    same ``h``), or None when the mission flies law (21) alone."""
    if mission.safety.barrier == "none":
        return None
    return _barrier_params(mission)


def _barrier_params(mission: Mission) -> BarrierParams | None:
    """The braking barrier's parameters, whether or not the barrier filters the law: the
    vertical separation decides on its ``h`` (:mod:`gfmav.core.vertical`)."""
    s = mission.safety
    if not mission.followers:
        return None
    a = s.barrier_accel_m_s2
    if a is None:
        a = BARRIER_ACCEL_FRACTION * min(available_accel(f.vehicle) for f in mission.followers)
    return BarrierParams(D_safe_m=s.params.D_CA_min + s.barrier_margin_m, accel_m_s2=a,
                         gamma_per_s=s.barrier_gamma_per_s, accel_limit_m_s2=None)


def closest_formation_slots(a, c, d: Design, ts: np.ndarray) -> tuple[float, float]:
    """How close the formation slots of followers ``a`` and ``c`` come over the times ``ts``,
    and when: ``(distance m, t s)``."""
    gaps = [float(np.linalg.norm(d.C0 @ (a.formation.h(t) - c.formation.h(t)))) for t in ts]
    k = int(np.argmin(gaps))
    return gaps[k], float(ts[k])


def barrier_problems(mission: Mission, d: Design, samples: int = 400) -> list[str]:
    """Where the mission breaks a condition of the braking barrier (``docs/barrier.md``), one
    line each naming the follower or the pair: a braking acceleration a follower cannot fly,
    a pair that starts inside ``D_s``, formation slots of a pair closer than ``D_s`` (the
    barrier and the formation would fight for ever). ``γ · period ≤ 1`` is checked when the
    mission is read."""
    b = barrier_for(mission)
    if b is None:
        return []
    out = list(b.problems())
    for f in mission.followers:
        have = available_accel(f.vehicle)
        if b.accel_m_s2 > have:
            out.append(f"follower {f.id}: braking acceleration {b.accel_m_s2:g} m/s^2 exceeds the "
                       f"{have:.3g} m/s^2 its profile {f.vehicle.name} can fly")
    I, J = pair_indices(d.topology.group, mission.safety.pairs, d.topology.adjacency)
    fol = mission.followers
    ts = np.linspace(0.0, mission.horizon_s, samples)
    for i, j in zip(I.tolist(), J.tolist(), strict=True):
        a, c = fol[i], fol[j]
        D0 = float(np.linalg.norm(a.vehicle.model.C @ a.x0 - c.vehicle.model.C @ c.x0))
        if D0 < b.D_safe_m:
            out.append(f"pair {a.id}-{c.id} starts {D0:.3g} m apart, inside the barrier's "
                       f"D_s = {b.D_safe_m:g} m (D_CA,min + barrier_margin_m)")
        gap, t_gap = closest_formation_slots(a, c, d, ts)
        if gap < b.D_safe_m:
            out.append(f"pair {a.id}-{c.id}: formation slots {gap:.3g} m apart at t = {t_gap:.3g} s, "
                       f"inside the barrier's D_s = {b.D_safe_m:g} m")
    return out


def follower_barrier(mission: Mission, profile: VehicleProfile) -> BarrierParams | None:
    """:func:`barrier_for` with this follower's own acceleration bound."""
    b = barrier_for(mission)
    if b is None:
        return None
    return replace(b, accel_limit_m_s2=profile.limits.shaping_accel_m_s2)


def vertical_for(mission: Mission) -> VerticalSlots | None:
    """The mission's altitude slots (``[safety] vertical = "slots"``), or None."""
    s = mission.safety
    if s.vertical != "slots":
        return None
    offsets, seen = [], {}
    for f in mission.followers:
        k = seen.get(f.group, 0)
        seen[f.group] = k + 1
        offsets.append(slot_offset(k, s.vertical_step_m))
    return VerticalSlots(step_m=s.vertical_step_m, offsets_m=tuple(offsets))


def vertical_problems(mission: Mission, d: Design | None = None, samples: int = 400) -> list[str]:
    """Where altitude slots are unsafe, one line each naming the follower: a slot below
    :data:`gfmav.core.vertical.MIN_SLOT_ALTITUDE_M`; a slot within ``D_CA,min`` of a
    leader's altitude or of another follower's altitude or slot (followers of one group at
    one altitude are ``Δ`` apart by construction); and, given the design ``d``, formation
    slots of a pair so close that at rest its barrier value stays below the release
    (:data:`gfmav.core.vertical.RELEASE_H_M_S`: the slot would never be left)."""
    v = vertical_for(mission)
    if v is None:
        return []
    D = mission.safety.params.D_CA_min
    fol = mission.followers
    slot = [f.altitude_m + off for f, off in zip(fol, v.offsets_m, strict=True)]
    out = []
    for i, f in enumerate(fol):
        if slot[i] < MIN_SLOT_ALTITUDE_M:
            out.append(f"follower {f.id}: its altitude slot {slot[i]:g} m ({f.altitude_m:g} "
                       f"{v.offsets_m[i]:+g} m) is below {MIN_SLOT_ALTITUDE_M:g} m")
            continue
        levels = [(a.altitude_m, f"{a.id} of group {a.group} at {a.altitude_m:g} m")
                  for a in mission.leaders]
        for j, g in enumerate(fol):
            if j == i or (g.group == f.group and g.altitude_m == f.altitude_m):
                continue
            levels += [(g.altitude_m, f"{g.id} of group {g.group} at {g.altitude_m:g} m"),
                       (slot[j], f"the slot of {g.id} of group {g.group} at {slot[j]:g} m")]
        near = [what for alt, what in levels if abs(alt - slot[i]) <= D]
        if near:
            out.append(f"follower {f.id}: its altitude slot {slot[i]:g} m is within D_CA,min "
                       f"= {D:g} m of {near[0]}")
    b = _barrier_params(mission)
    if d is not None and b is not None:
        from gfmav.core.vertical import RELEASE_H_M_S

        gap_min = b.D_safe_m + RELEASE_H_M_S ** 2 / (4 * b.accel_m_s2)
        I, J = pair_indices(d.topology.group, mission.safety.pairs, d.topology.adjacency)
        ts = np.linspace(0.0, mission.horizon_s, samples)
        for i, j in zip(I.tolist(), J.tolist(), strict=True):
            a, c = fol[i], fol[j]
            gap, t_gap = closest_formation_slots(a, c, d, ts)
            if gap < gap_min:
                out.append(f"pair {a.id}-{c.id}: formation slots {gap:.3g} m apart at t = "
                           f"{t_gap:.3g} s, too close to leave an altitude slot (at rest the "
                           f"barrier value stays below {RELEASE_H_M_S:g} m/s: under "
                           f"{gap_min:.3g} m)")
    return out


def follower_vertical(mission: Mission, index: int) -> VerticalGuard | None:
    """Follower ``index``'s (mission order) vertical separation, or None: it enters at
    ``h < 0`` when the braking barrier filters the law, else at
    :data:`gfmav.core.vertical.ENTER_H_M_S`."""
    v = vertical_for(mission)
    if v is None:
        return None
    return VerticalGuard(v.offsets_m[index],
                         enter_h=0.0 if mission.safety.barrier == "braking" else ENTER_H_M_S)


class VerticalAltitude:
    """The followers' altitudes in the twin: each agent's altitude loop
    (:func:`gfmav.core.vertical.climb_rate`, at :data:`ESCAPE_CLIMB_M_S` with slots) sent as
    a climb rate to a vehicle that flies it as the stub does (``sim_stub.physics``): the
    climb moves an altitude target, the vehicle follows it with the profile's ``alt_tau_s``,
    no faster than its ``limits.climb_m_s``."""

    def __init__(self, mission: Mission, dt: float) -> None:
        fol = mission.followers
        self.nominal = np.array([a.altitude_m for a in fol], float)
        self.alt = self.nominal.copy()
        self.target = self.nominal.copy()
        self.decay = np.array([np.exp(-dt / a.vehicle.stub.alt_tau_s) for a in fol])
        self.rate = np.array([a.vehicle.limits.climb_m_s for a in fol]) * dt
        self.dt = dt

    def step(self, offsets: np.ndarray) -> None:
        """One tick: every agent commands its climb toward ``nominal + offsets``."""
        climb = np.array([climb_rate(z_t, z, ESCAPE_CLIMB_M_S) for z_t, z in
                          zip(self.nominal + offsets, self.alt, strict=True)])
        self.target = np.maximum(0.0, self.target + climb * self.dt)
        new = self.target + (self.alt - self.target) * self.decay
        self.alt = np.clip(new, self.alt - self.rate, self.alt + self.rate)


def follower_controllers(mission: Mission, d: Design, period_s: float, safety: bool,
                         lead_s: float = 0.0) -> list[SampledFollower]:
    params = mission.safety.params if safety else None
    return [SampledFollower(g, d, a.formation, float(d.topology.pinning[k]), period_s,
                            bound_for(a.vehicle), params, lead_s=lead_s,
                            barrier=follower_barrier(mission, a.vehicle),
                            plant_delay_s=a.vehicle.delay_s,
                            plant_accel_m_s2=a.vehicle.limits.shaping_accel_m_s2,
                            plant_jerk_m_s3=a.vehicle.limits.shaping_jerk_m_s3,
                            vertical=follower_vertical(mission, k),
                            vertical_barrier=follower_vertical_barrier(mission, a.vehicle))
            for k, (a, g) in enumerate(zip(mission.followers, d.followers, strict=True))]


def follower_vertical_barrier(mission: Mission, profile: VehicleProfile) -> BarrierParams | None:
    """The barrier parameters the vertical separation decides on (with slots), the barrier
    filtering the law or not."""
    if mission.safety.vertical != "slots":
        return None
    b = _barrier_params(mission)
    return None if b is None else replace(b, accel_limit_m_s2=profile.limits.shaping_accel_m_s2)


def field_partners(mission: Mission, d: Design) -> list[list[int]]:
    """For every follower, the followers it shares a potential field with."""
    I, J = pair_indices(d.topology.group, mission.safety.pairs, d.topology.adjacency)
    out: list[list[int]] = [[] for _ in mission.followers]
    for i, j in zip(I, J, strict=True):
        out[int(i)].append(int(j))
        out[int(j)].append(int(i))
    return out


def simulate_sampled(mission: Mission, d: Design, safety: bool = True, t_end: float | None = None,
                     rate_hz: float | None = None, progress=None,
                     initial_states: list[np.ndarray] | None = None,
                     actuation_delay_s: float = 0.0, lead_s: float | None = None,
                     stall_rate_hz: float = 0.0, stall_s: float = 0.08, seed: int = 0,
                     stalls: tuple[tuple[float, float], ...] = (),
                     hold_s: float | None = None, plant_delays: bool = True,
                     agent_stalls: tuple[tuple[int, float, float], ...] = (),
                     loss_timeout_s: float = 1.0, silent_after_s: float = 0.5,
                     silent_fields: str = "drop", plant_gain=1.0,
                     plant_offset=None) -> RunData:
    """Simulate the sampled-data loop; ``initial_states`` (one per follower) replaces the
    mission's ``x0``, e.g. with the states a live run actually started from;
    ``actuation_delay_s`` makes every command reach its vehicle that much after its tick
    (the previous command holds meanwhile), to see what a link's latency costs; the
    controllers compensate ``lead_s`` of it (default: all of it).

    ``stall_rate_hz`` stalls every controller at random (Poisson, ``seed``) for ``stall_s``
    at a time, as a busy computer does: no tick runs, the vehicles fly on the last commands
    and the next tick sees the longer interval — what a free-running live loop pays for its
    host's scheduling. ``stalls`` adds stalls at given times: ``((t_start, length), ...)``.
    ``hold_s`` is the controllers' barrier horizon (:attr:`SampledFollower.hold_s`).
    With ``plant_delays`` each vehicle also applies its profile's inner-loop ``delay_s``
    (what the real autopilot does; the controllers do not know it).

    ``agent_stalls`` stops single agents: ``((follower index, t_start, length), ...)`` (a
    process stopped, ``gfmav demo --stall``). Its vehicle flies on its last command for
    ``loss_timeout_s`` (the autopilot's setpoint-loss timeout), then holds where it is with the
    autopilot's position tracker (:class:`gfmav.core.tracker.OutputTracker`); its neighbours
    see its last published state age. A state older than ``silent_after_s`` leaves the
    observer sums and the potential fields (``silent_fields="drop"``, what the live agents
    do after ``max_neighbour_age_s``), or it stays in the fields as
    :meth:`gfmav.core.sampled.Peer.held` (``"hold"``: a what-if, its vehicle is still there).
    Lockstep needs none of this: the stub's clock waits for a stopped agent.

    ``plant_gain`` (one number, or one per follower) and ``plant_offset`` (an input vector)
    make every vehicle fly ``gain · u + offset`` for a command ``u``: a profile that is wrong
    (:class:`gfmav.core.plant.InnerLoop`), e.g. SIH's drag holding 0.75 of a velocity
    setpoint, or a steady wind of 2 m/s on a velocity input."""
    t_end = mission.horizon_s if t_end is None else float(t_end)
    if silent_fields not in ("hold", "drop"):
        raise ValueError(f"silent_fields must be 'hold' or 'drop', got {silent_fields!r}")
    rate = mission.rate_hz if rate_hz is None else float(rate_hz)
    dt = 1.0 / rate
    K = int(round(t_end * rate))
    fol, lead = mission.followers, mission.leaders
    M, N, n0, p = len(fol), len(lead), d.A0.shape[0], d.C0.shape[0]
    ctl = follower_controllers(mission, d, dt, safety,
                               lead_s=actuation_delay_s if lead_s is None else lead_s)
    partners = field_partners(mission, d)
    for c in ctl:
        c.hold_s = hold_s
    planned = {int(round(t0 / dt)): int(round(length / dt)) for t0, length in stalls}
    own_stalls = [(int(i), int(round(t0 / dt)), int(round((t0 + length) / dt)))
                  for i, t0, length in agent_stalls]
    trackers = [OutputTracker(a.vehicle.model.A, a.vehicle.model.B, a.vehicle.model.C,
                              a.vehicle.stub.tracker_kp, a.vehicle.stub.tracker_kv,
                              where=a.id) if any(i == k for k, _, _ in own_stalls) else None
                for i, a in enumerate(fol)]
    bounds = [bound_for(a.vehicle) for a in fol]
    last_tick = [0.0] * len(fol)
    hold_at: list[np.ndarray | None] = [None] * len(fol)
    adj = d.topology.adjacency
    groups = [g.id for g in mission.groups]
    leader_of = [groups.index(a.group) for a in fol]
    delay = float(actuation_delay_s)
    if not 0.0 <= delay < dt:
        raise ValueError(f"actuation delay must be in [0, {dt:g}) s, got {delay:g}")
    if not (stall_rate_hz >= 0 and stall_s >= 0):
        raise ValueError(f"stalls need a rate and a length >= 0, got {stall_rate_hz:g} Hz, "
                         f"{stall_s:g} s")
    rng = np.random.default_rng(seed)
    stall_left = 0
    us = [np.zeros(a.vehicle.model.m) for a in fol]
    x = [np.asarray(s0 if initial_states is not None else a.x0, float).copy()
         for s0, a in zip(initial_states or [None] * len(fol), fol, strict=True)]
    gains = np.broadcast_to(np.asarray(plant_gain, float), (len(fol),))
    # every command reaches its vehicle after the link's delay and the profile's inner-loop
    # delay, and flies within the autopilot's acceleration bound (gfmav.core.plant)
    plants = [InnerLoop(a.vehicle.model, x[i],
                        delay_s=delay + (a.vehicle.delay_s if plant_delays else 0.0),
                        accel_m_s2=a.vehicle.limits.shaping_accel_m_s2 if plant_delays else None,
                        jerk_m_s3=a.vehicle.limits.shaping_jerk_m_s3,
                        gain=gains[i], offset=plant_offset)
              for i, a in enumerate(fol)]
    x0 = np.array([a.x0 for a in lead], float)
    # the followers' altitudes: flown (and recorded) with altitude slots, else the mission's
    vertical = VerticalAltitude(mission, dt) if vertical_for(mission) is not None else None
    offsets = np.zeros(M)
    alt_rec = np.tile([a.altitude_m for a in fol], (K + 1, 1)).astype(float)
    EA = sla.expm(d.A0 * dt)
    nmax = max(a.vehicle.model.n for a in fol)
    mmax = max(a.vehicle.model.m for a in fol)
    T = K + 1
    rec = {k: np.full(s, np.nan) for k, s in dict(
        y=(T, M, p), h=(T, M, n0), x0=(T, N, n0), eta=(T, M, n0), x=(T, M, nmax),
        xhat=(T, M, nmax), u=(T, M, mmax), F=(T, M, p)).items()}
    # before the start every agent has published its state once (as live agents do while
    # they wait at the start barrier)
    published: list[Peer | None] = [
        Peer(y=a.vehicle.model.C @ x[i], vel=a.vehicle.model.C @ a.vehicle.model.A @ x[i],
             eta=np.zeros(n0), yhat=np.zeros(p), stamp_s=0.0) for i, a in enumerate(fol)]
    wall = time.perf_counter()
    for k in range(T):
        t = k * dt
        leaders_now = [Peer(y=d.C0 @ x0[g], vel=d.C0 @ d.A0 @ x0[g], eta=x0[g].copy(),
                            yhat=d.C0 @ x0[g], stamp_s=t) for g in range(N)]
        ys = [a.vehicle.model.C @ x[i] for i, a in enumerate(fol)]
        vs = [a.vehicle.model.C @ a.vehicle.model.A @ x[i] for i, a in enumerate(fol)]
        if stall_left == 0 and k > 0 and rng.random() < stall_rate_hz * dt:
            stall_left = int(round(stall_s / dt))
        stall_left = max(stall_left, planned.get(k, 0))
        stalled = stall_left > 0
        stall_left -= stalled
        # a stalled computer runs no tick: the commands and the published states stay
        new_pub: list[Peer] = list(published)
        batch = []
        for i in range(len(ctl)):
            if stalled:
                break
            if any(j == i and k0 <= k < k1 for j, k0, k1 in own_stalls):
                # this agent's process is stopped: no tick, its last state stays published;
                # its vehicle flies the last command until the loss timeout, then holds
                if t - last_tick[i] >= loss_timeout_s - 1e-9:
                    m_i = fol[i].vehicle.model
                    if hold_at[i] is None:
                        hold_at[i] = m_i.C @ x[i]
                    u_hold = trackers[i].command(x[i], us[i], pos=hold_at[i], vel=np.zeros(2),
                                                 speed_m_s=fol[i].vehicle.limits.speed_m_s)
                    us[i] = bounds[i].apply(u_hold)[0]
                continue
            hold_at[i] = None
            last_tick[i] = t
            fresh = [j for j in np.flatnonzero(adj[i]) if published[j] is not None
                     and t - published[j].stamp_s <= silent_after_s + 1e-9]
            peers = [(adj[i, j], published[j]) for j in fresh]
            others = []
            for j in partners[i]:
                pj = published[j]
                if pj is None:
                    continue
                if t - pj.stamp_s <= silent_after_s + 1e-9:
                    others.append(pj)
                elif silent_fields == "hold":
                    others.append(pj.held(t, loss_timeout_s))

            batch.append((i, TickInput(t, ys[i], vs[i], peers, leaders_now[leader_of[i]], others)))
        # every follower ticks on the states published at the previous tick: one step of all
        results = tick_many([(ctl[i], x) for i, x in batch])
        for (i, _), res in zip(batch, results, strict=True):
            c = ctl[i]
            us[i] = res.u
            offsets[i] = res.alt_offset_m
            rec["u"][k, i, :len(res.u_law)] = res.u_law
            rec["F"][k, i] = res.F
            rec["eta"][k, i] = c.eta
            rec["xhat"][k, i, :len(c.xhat)] = c.xhat
            new_pub[i] = Peer(y=ys[i], vel=vs[i], eta=c.eta.copy(), yhat=d.C0 @ c.eta, stamp_s=t,
                              plan=res.plan)
        for i, a in enumerate(fol):
            rec["y"][k, i] = ys[i]
            rec["x"][k, i, :len(x[i])] = x[i]
            rec["h"][k, i] = a.formation.h(t)
        rec["x0"][k] = x0
        published = new_pub
        if vertical is not None:
            alt_rec[k] = vertical.alt
            vertical.step(offsets)
        for i in range(M):
            plants[i].command(t, us[i])
            x[i] = plants[i].advance(t + dt)
        x0 = x0 @ EA.T
        if progress is not None:
            progress(t)
    wall = time.perf_counter() - wall
    I, J = pair_indices(d.topology.group, mission.safety.pairs, d.topology.adjacency)
    return RunData(
        mission=mission.name, source="simulate-sampled", safety=safety,
        follower_ids=[a.id for a in fol], leader_ids=[a.id for a in lead],
        follower_group=[a.group for a in fol], leader_group=[a.group for a in lead],
        t=np.arange(T) * dt, y=rec["y"], h_y=rec["h"] @ d.C0.T, x0=rec["x0"],
        y0=rec["x0"] @ d.C0.T, eta=rec["eta"], x=rec["x"], xhat=rec["xhat"], u=rec["u"], F=rec["F"],
        follower_alt_m=alt_rec,
        leader_alt_m=np.tile([a.altitude_m for a in lead], (T, 1)),
        pairs=np.stack([I, J], axis=1), D_CA_min=mission.safety.params.D_CA_min,
        D_CM_max=mission.safety.params.D_CM_max, wall_time_s=wall,
        extra={"rate_hz": rate, "latency_ticks": 1,
               **({VERTICAL: True} if vertical is not None else {})},
    )
