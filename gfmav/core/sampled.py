"""Law (21) as a sampled-data controller: what one agent computes at each tick of a live loop.

The paper's law is continuous in time. A vehicle receives it as a setpoint held between
ticks (zero-order hold), measures with a delay, and hears its neighbours late. Three things
make the sampled law reproduce the continuous one (second order in the tick period, checked
against the continuous simulator in ``tests/core/test_sampled.py``):

1. **Exact observers.** Both observers are advanced over the measured interval with the
   exact discretisation of their linear dynamics: the held input ``u`` as a zero-order hold,
   the measured output ``y`` and the neighbours' data as a first-order hold between the two
   ends of the interval.
2. **Prediction.** Neighbours publish ``η̂_j`` with its time stamp; a receiver propagates it to
   its own tick time with ``e^{A0 τ}``. Positions of other agents are propagated with their
   velocities. The law is evaluated at the middle of the coming hold interval, which removes
   the half-period lag of a zero-order hold.
3. **A barrier that is felt before it is crossed.** The potential field is stiff near
   ``D_CA,min`` (and near ``D_CM,max``): a continuous law turns a pair around within a few
   centimetres, which a 50 Hz hold cannot resolve. For a closing pair the force is evaluated
   at the nearest distance predicted over the coming interval (for an opening pair beyond
   ``D_CM,min,exp``, at the farthest), never past the limits; the command is then bounded to
   the vehicle's limits. Far from the limits this is the paper's force; near them it is its
   value at the predicted state, which is what an implicit integrator of a stiff term does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gfmav.core.barrier import BarrierParams, BarrierPlan, nearest_feasible, pair_constraints
from gfmav.core.design import Design, FollowerGains
from gfmav.core.dynamics import LinearPropagator, state_from_output
from gfmav.core.formation import Formation
from gfmav.core.law import bound_box, bound_norm, control
from gfmav.core.plant import InnerLoop
from gfmav.core.potential import SafetyParams, force_magnitude
from gfmav.core.vertical import VerticalGuard

__all__ = ["Peer", "SampledFollower", "SampledLeader", "predicted_forces", "pair_terms",
           "tick_many", "TickInput", "TickResult", "LOOKAHEAD_MARGIN_M", "Bound"]

LOOKAHEAD_MARGIN_M = 1e-3
"""Distance kept from ``D_CA,min`` and ``D_CM,max`` where the predicted force is evaluated."""


@dataclass(frozen=True)
class Peer:
    """Another agent as a receiver sees it: data valid at ``stamp_s`` (mission time)."""

    y: np.ndarray
    """Output (position) at ``stamp_s``."""
    vel: np.ndarray | None
    """Output rate at ``stamp_s``; None when unknown (then held)."""
    eta: np.ndarray | None
    """``η̂_j`` (a leader: ``x_0``) at ``stamp_s``; None when only ``yhat`` is known."""
    yhat: np.ndarray
    stamp_s: float
    plan: BarrierPlan | None = None
    """Its predicted output when its latest command acts (:mod:`gfmav.core.barrier`)."""
    alt_m: float | None = None
    """Its measured altitude (sent by followers flying altitude slots), m."""

    def position_at(self, t: float) -> np.ndarray:
        return self.y if self.vel is None else self.y + self.vel * (t - self.stamp_s)

    def held(self, t: float, loss_timeout_s: float) -> Peer:
        """This agent as its vehicle flies once its controller has fallen silent: on at its
        last velocity until the autopilot's setpoint-loss timeout (PX4 ``COM_OF_LOSS_T``,
        ArduPilot ``GUID_TIMEOUT``), then holding where that left it (the failsafe's hold).
        The offline twin's ``silent_fields="hold"`` keeps a silent agent in the potential
        fields as this (its vehicle is still in the air); the live agents leave it out."""
        t_hold = self.stamp_s + max(0.0, float(loss_timeout_s))
        if t < t_hold:
            return self
        return Peer(y=self.position_at(t_hold), vel=np.zeros_like(self.y), eta=None,
                    yhat=self.yhat, stamp_s=t_hold)


@dataclass(frozen=True)
class Bound:
    """How the law's output is bounded: ``norm`` (velocity, acceleration) or ``box`` (tilt)."""

    kind: str
    limit: float

    def apply(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        return bound_norm(u, self.limit) if self.kind == "norm" else bound_box(u, self.limit)


@dataclass(frozen=True)
class TickResult:
    u: np.ndarray
    """The bounded command to stream."""
    u_law: np.ndarray
    """Law (21) before the bound."""
    clipped: bool
    F: np.ndarray
    """The force sum ``F_i`` that entered the law."""
    yhat: np.ndarray
    """``ŷ_i = C0 η̂_i`` at the tick."""
    distances: np.ndarray | None = None
    """The distance to each of the tick's ``others`` (in their order) at the tick's time,
    as the fields measured it; None when no field was computed (safety off, no others)."""
    plan: BarrierPlan | None = None
    """The own predicted output when this command starts to act (barrier on)."""
    barrier_acted: bool = False
    """True when the barrier changed the bounded law (21)."""
    barrier_feasible: bool = True
    """False when no command met every pair's barrier inside the limits (the least bad was sent)."""
    alt_offset_m: float = 0.0
    """The altitude to fly relative to the group's: this follower's slot while one of its
    pairs is predicted past what braking can keep (:mod:`gfmav.core.vertical`), else 0."""


def predicted_forces(y: np.ndarray, v: np.ndarray, others_y: np.ndarray, others_v: np.ndarray,
                     params: SafetyParams, t_mid: float, t_end: float) -> np.ndarray:
    """``F_i`` of law (21) for one agent against others, each pair's force evaluated at the
    nearest (closing pair) or farthest (opening pair) distance predicted up to ``t_end``.

    Parameters
    ----------
    y, v : (p,) arrays
        Own position and velocity now.
    others_y, others_v : (K, p) arrays
        The others' positions and velocities, propagated to now.
    t_mid, t_end : float
        Prediction horizons (s): the middle and the end of the coming hold interval.
    """
    if others_y.shape[0] == 0:
        return np.zeros_like(y)
    return pair_terms(y[None, :] - others_y, v[None, :] - others_v, params, t_mid, t_end).sum(axis=0)


def pair_terms(rel: np.ndarray, vrel: np.ndarray, params: SafetyParams, t_mid, t_end) -> np.ndarray:
    """The terms of :func:`predicted_forces`, one row per pair: ``rel``, ``vrel`` are
    ``(K, p)`` (own minus other), ``t_mid``, ``t_end`` scalars or ``(K,)`` (each pair's own
    agent's horizons)."""
    t_mid = np.asarray(t_mid, float)[..., None] if np.ndim(t_mid) else t_mid
    t_end = np.asarray(t_end, float)[..., None] if np.ndim(t_end) else t_end
    D = np.linalg.norm(rel, axis=1)
    D_mid = np.linalg.norm(rel + vrel * t_mid, axis=1)
    D_end = np.linalg.norm(rel + vrel * t_end, axis=1)
    near = D < params.D_CM_min_exp
    D_eval = np.where(near, np.minimum(D_mid, D_end), np.maximum(D_mid, D_end))
    D_eval = np.where(near, np.maximum(D_eval, params.D_CA_min + LOOKAHEAD_MARGIN_M),
                      np.minimum(D_eval, params.D_CM_max - LOOKAHEAD_MARGIN_M))
    # a pair already outside the band keeps the definition (no force): reported, not fixed
    outside = (D <= params.D_CA_min) | (D >= params.D_CM_max)
    f = np.where(outside, 0.0, force_magnitude(D_eval, params))
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.where(D[:, None] > 0, rel / D[:, None], 0.0)
    return f[:, None] * e


@dataclass(frozen=True)
class TickInput:
    """What one follower's tick takes (:meth:`SampledFollower.tick`, :func:`tick_many`)."""

    t: float
    y: np.ndarray
    v: np.ndarray
    peers: list[tuple[float, Peer]]
    leader: Peer | None
    others: list[Peer]


class SampledFollower:
    """One follower's law (21) at discrete ticks (the live runtime's controller).

    Parameters
    ----------
    gains : FollowerGains
    d : Design
    formation : Formation
    pinning : float
        ``ω_i0`` to the own leader.
    period_s : float
        Nominal tick period (the length of the coming hold interval).
    bound : Bound
    safety : SafetyParams or None
        None gives law (5).
    """

    def __init__(self, gains: FollowerGains, d: Design, formation: Formation, pinning: float,
                 period_s: float, bound: Bound, safety: SafetyParams | None,
                 lead_s: float = 0.0, barrier: BarrierParams | None = None,
                 plant_delay_s: float = 0.0, plant_accel_m_s2: float | None = None,
                 plant_jerk_m_s3: float | None = None, vertical: VerticalGuard | None = None,
                 vertical_barrier: BarrierParams | None = None):
        self.barrier = barrier if safety is not None else None
        """The braking barrier over law (21) (:mod:`gfmav.core.barrier`); None: law (21) alone."""
        self.vertical = vertical if safety is not None else None
        """The altitude slot taken when braking cannot keep a pair (:mod:`gfmav.core.vertical`)."""
        self._predict_b = self.barrier or (vertical_barrier if self.vertical is not None else None)
        """The barrier parameters ``h`` is evaluated with (the barrier's, or the vertical
        separation's when law (21) flies alone)."""
        self.plant_delay_s = float(plant_delay_s)
        """The inner loop's input delay the barrier predicts over (the profile's ``delay_s``)."""
        model = gains.model
        self._loop = InnerLoop(model, np.zeros(model.n), delay_s=0.0, accel_m_s2=plant_accel_m_s2,
                               jerk_m_s3=plant_jerk_m_s3)
        """The commands sent, by the time they act, for the barrier's prediction."""
        self._T = state_from_output(model)
        self._CA2, self._CAB = model.C @ model.A @ model.A, model.C @ model.A @ model.B
        kappa = float(self._CAB[0, 0])
        self._accel_disk = (1.0 / kappa if self.barrier is not None and self.barrier.accel_limit_m_s2
                            is not None and kappa != 0 and np.allclose(self._CAB, kappa * np.eye(2))
                            else None)
        """``1/κ`` when ``C A B = κ I``: the commands within the autopilot's acceleration bound are
        then a disk (None: no bound, or not a disk)."""
        self.lead_s = float(lead_s)
        """Expected time from a tick to its command acting on the vehicle (compute, link and
        autopilot latency); the law is evaluated for the interval the command will act in."""
        self.hold_s: float | None = None
        """How long the coming command may be held (default: the period). A host that
        stalls holds it longer; the barrier is then felt over that longer horizon."""
        self.u_old = np.zeros(gains.model.m)
        self.g, self.d, self.formation = gains, d, formation
        self.w0, self.period, self.bound, self.safety = float(pinning), float(period_s), bound, safety
        obs = gains.observer_model
        A, B, C, L0 = obs.A, obs.B, obs.C, gains.L0
        self._Px = LinearPropagator(A + L0 @ C)
        self._B, self._mL0 = B, -L0
        self._K1 = gains.K1_observer
        self._n = gains.model.n
        self._velocity = obs.C.shape[0] > gains.model.C.shape[0]
        """The own-state observer measures the velocity too (:func:`disturbance_model`)."""
        self._P0 = LinearPropagator(d.A0)
        self._Pe: dict[float, LinearPropagator] = {}
        self._muK0 = d.mu * d.K0
        self._K3Ct = gains.K3 @ gains.model.C.T
        self._R = gains.R  # −B̄ X, a product the law needs every tick
        self._class = (A.shape, B.shape, L0.shape, A.tobytes(), B.tobytes(), C.tobytes(),
                       L0.tobytes())
        """Followers of one class share their own-state observer's matrices (stepped in one
        stack by :func:`tick_many`)."""
        self._z = np.zeros(obs.n)
        """The own-state observer's state: ``x̂``, then ``d̂`` when the profile estimates an
        input disturbance (:func:`gfmav.core.design.disturbance_model`)."""
        self.eta = np.zeros(d.A0.shape[0])
        self.u = np.zeros(gains.model.m)
        self.t: float | None = None
        self.y: np.ndarray | None = None
        self.t_eta: float | None = None
        """Time of ``eta`` (it runs on without own measurements: :meth:`observe`)."""

    @property
    def xhat(self) -> np.ndarray:
        """The estimate of the vehicle's state."""
        return self._z[:self._n]

    @xhat.setter
    def xhat(self, value) -> None:
        self._z = np.concatenate([np.asarray(value, float), self._z[self._n:]])

    @property
    def dhat(self) -> np.ndarray | None:
        """The estimated input disturbance (the law cancels it); None when not estimated."""
        return self._z[self._n:] if self.g.disturbance else None

    def _leader_propagator(self, degree: float) -> LinearPropagator:
        """Of ``A0 − μ d K0 C0``, for the degree ``d`` of the neighbours present now."""
        key = round(float(degree), 9)
        if key not in self._Pe:
            d = self.d
            self._Pe[key] = LinearPropagator(d.A0 - d.mu * key * d.K0 @ d.C0)
        return self._Pe[key]

    def observe(self, t: float, peers: list[tuple[float, Peer]], leader: Peer | None) -> None:
        """Only the distributed observer to ``t``: it needs the neighbours, not the own
        vehicle, so it runs on while the vehicle is lost and the agent comes back with a
        current estimate of its leader."""
        _observe_many([self], np.array([float(t)]), [peers], [leader])

    def resume(self, t: float, y: np.ndarray, xhat: np.ndarray | None,
               v: np.ndarray | None = None) -> None:
        """Start the own-state observer again at ``t`` from a measured state (after the
        vehicle was lost: the held output of before the gap says nothing about now); the
        disturbance estimate is kept (the vehicle's error did not go away)."""
        if xhat is not None:
            self.xhat = np.asarray(xhat, float).copy()
        self.t, self.y = t, self._measurement(y, v)
        self.u_old = self.u

    def _measurement(self, y, v) -> np.ndarray:
        """What the own-state observer measures: ``y``, or ``[y; y']``."""
        y = np.asarray(y, float)
        if not self._velocity:
            return y
        if v is None:
            m = self.g.model
            v = m.C @ m.A @ self.xhat
        return np.concatenate([y, np.asarray(v, float)])

    def tick(self, t: float, y: np.ndarray, v: np.ndarray, peers: list[tuple[float, Peer]],
             leader: Peer | None, others: list[Peer]) -> TickResult:
        """Advance the observers to ``t`` and return the command for ``[t, t + period]``.

        Parameters
        ----------
        t : float
            Mission time of this tick.
        y, v : (p,) arrays
            Own measured position and velocity at ``t``.
        peers : list of (a_ij, Peer)
            Communication neighbours with fresh data (stale ones are left out by the caller).
        leader : Peer or None
            The own leader (``eta`` = its state) when pinned and fresh.
        others : list of Peer
            Agents that carry potential fields with this one.
        """
        return tick_many([(self, TickInput(t, y, v, peers, leader, others))])[0]


def _group(keys) -> dict:
    out: dict = {}
    for k, key in enumerate(keys):
        out.setdefault(key, []).append(k)
    return out


def _weighted_many(f0: SampledFollower, times: np.ndarray, peers, leaders, rows, w0s):
    """For the followers ``rows`` (indices into ``times``, ``peers``, ``leaders`` and their
    pinnings ``w0s``): the weighted sums ``Σ a_ij ŷ_j(t) + ω_i0 ŷ_0(t)`` of their
    neighbours' estimates, each propagated to its follower's time, and the degrees of the
    neighbours present, as ``(len(rows), p)`` and ``(len(rows),)``; the propagations of all
    neighbours in one stack."""
    d = f0.d
    p = d.C0.shape[0]
    who, w, moving, etas, taus, held, yhats = [], [], [], [], [], [], []
    for r, i in enumerate(rows):
        entries = list(peers[i])
        if leaders[i] is not None:
            entries.append((w0s[i], leaders[i]))
        for wij, q in entries:
            if q.eta is None:
                held.append(len(who))
                yhats.append(q.yhat)
            else:
                moving.append(len(who))
                etas.append(q.eta)
                taus.append(times[i] - q.stamp_s)
            who.append(r)
            w.append(wij)
    if not who:
        return np.zeros((len(rows), p)), np.zeros(len(rows))
    Y = np.empty((len(who), p))
    if moving:
        Y[moving] = f0._P0.expm_apply(np.array(taus), np.array(etas, float)) @ d.C0.T
    if held:
        Y[held] = np.array(yhats, float)
    # the sums per follower: a (followers × neighbours) matrix of the weights
    W = np.zeros((len(rows), len(who)))
    W[who, np.arange(len(who))] = w
    return W @ Y, W.sum(axis=1)


def _observe_many(fs: list[SampledFollower], t: np.ndarray, peers, leaders):
    """The distributed observers ``η̂`` of ``fs`` to their times ``t`` (neighbours' data at
    both ends of the interval, for the same neighbour set); returns ``(s_now, degree keys)``
    for the law."""
    f0 = fs[0]
    N = len(fs)
    leaders = [lead if lead is not None and f.w0 > 0 else None for f, lead in zip(fs, leaders, strict=True)]
    s_now, deg = _weighted_many(f0, t, peers, leaders, range(N), [f.w0 for f in fs])
    keys = [round(float(x), 9) for x in deg]
    due = [i for i, f in enumerate(fs) if f.t_eta is not None and t[i] > f.t_eta]
    if due:
        t_prev = np.array([f.t_eta if f.t_eta is not None else 0.0 for f in fs])
        s_prev, _ = _weighted_many(f0, t_prev, peers, leaders, due, [f.w0 for f in fs])
        for key, members in _group(keys[i] for i in due).items():
            idx = [due[k] for k in members]
            Fe, S0, S1 = f0._leader_propagator(key).foh_many(
                f0._muK0, [t[i] - fs[i].t_eta for i in idx])
            E = np.array([fs[i].eta for i in idx])
            E = _apply(Fe, E) + _apply(S0, s_prev[members]) + _apply(S1, s_now[idx])
            for k, i in enumerate(idx):
                fs[i].eta = E[k]
    for i, f in enumerate(fs):
        if f.t_eta is None or t[i] > f.t_eta:
            f.t_eta = float(t[i])
    return s_now, keys


def tick_many(items) -> list[TickResult]:
    """:meth:`SampledFollower.tick` of many followers at once, as arrays: one stack of matrix
    exponentials per vehicle model for the own-state observers and per neighbour degree for
    the distributed observers, the pairs' fields in one array; the law of each follower is
    exactly its own tick's (a follower's tick is this with one item).

    Parameters
    ----------
    items : sequence of (SampledFollower, TickInput)
        Followers of one design (one mission), each at most once.
    """
    if not items:
        return []
    fs = [f for f, _ in items]
    ins = [x for _, x in items]
    f0 = fs[0]
    d = f0.d
    N = len(fs)
    t = np.array([float(x.t) for x in ins])
    Y = np.array([np.asarray(x.y, float) for x in ins])
    V = np.array([np.asarray(x.v, float) for x in ins])
    s_now, keys = _observe_many(fs, t, [x.peers for x in ins], [x.leader for x in ins])
    tau = np.array([f.lead_s + f.period / 2 for f in fs])
    # the distributed observer at the middle of the interval the command will act in
    eta_m = np.empty((N, d.A0.shape[0]))
    for key, idx in _group(keys).items():
        Fe, Se = f0._leader_propagator(key).zoh_many(f0._muK0, tau[idx])
        E = np.array([fs[i].eta for i in idx])
        eta_m[idx] = _apply(Fe, E) + _apply(Se, s_now[idx])
    # the formation and its compensation at that time
    H = np.array([f.formation.h(t[i] + tau[i]) for i, f in enumerate(fs)])
    Hd = np.array([f.formation.hdot(t[i] + tau[i]) for i, f in enumerate(fs)])
    comp = H @ d.A0.T - Hd
    F, dist = _fields_many(fs, ins, t, Y, V, tau)
    out: list[TickResult | None] = [None] * N
    for idx in _group(f._class for f in fs).values():
        c = fs[idx[0]]
        y = np.hstack([Y[idx], V[idx]]) if c._velocity else Y[idx]
        xh = _own_observer_many([fs[i] for i in idx], t[idx], y, c)
        # the law at the middle of the interval, the output held at its latest value
        Fm, Bm, Y0m, Y1m = c._Px.holds_many(c._B, c._mL0, tau[idx])
        U = np.array([fs[i].u for i in idx])
        xhat_m = _apply(Fm, xh) + _apply(Bm, U) + _apply(Y0m + Y1m, y)
        for k, i in enumerate(idx):
            f = fs[i]
            r = f._R @ comp[i]
            u_law = control(f._K1, f.g.K2, f._K3Ct, xhat_m[k], eta_m[i] + H[i], r,
                            F[i] if f.safety is not None else None)
            u, clipped = f.bound.apply(u_law)
            extra = {}
            if f._predict_b is not None:
                u_b, extra = _barrier_step(f, ins[i], t[i], Y[i], V[i], xh[k], u)
                u = u_b
            f.u_old, f.u = f.u, u
            out[i] = TickResult(u=u, u_law=u_law, clipped=clipped, F=F[i], yhat=d.C0 @ f.eta,
                                distances=dist.get(i), **extra)
    return out


def _barrier_step(f: SampledFollower, x: TickInput, t: float, y, v, xhat, u_nom):
    """The braking barrier over the bounded command ``u_nom`` (:mod:`gfmav.core.barrier`):
    the own output predicted to when this command acts, the others' from their plans, the
    nearest command that keeps every pair's half of the barrier; with altitude slots, the
    slot to fly (:mod:`gfmav.core.vertical`). Without the barrier (law (21) alone, slots on)
    the prediction and ``h`` only."""
    b = f._predict_b
    horizon = f.lead_s + f.plant_delay_s
    loop = f._loop
    xhat = np.asarray(xhat, float)
    # the vehicle flies u + d̂ as far as the observer knows it (0: no disturbance estimated)
    dh = xhat[f._n:] if f.g.disturbance else np.zeros_like(u_nom)
    x_now = f._T @ np.concatenate([y, v]) if f._T is not None else xhat[:f._n]
    t_c = t + horizon
    # the loop flies its own commands open-loop for the acceleration it is at now (the jerk
    # bound's memory), from the measured state on
    loop.advance(t)
    loop.x = x_now
    x_c = loop.predict(t_c)
    model = f.g.model
    y_c, v_c = model.C @ x_c, model.C @ model.A @ x_c
    plan = BarrierPlan(t_s=t_c, y=y_c, vel=v_c)
    extra = {"plan": plan}
    if x.others:
        oy, ov = [], []
        for q in x.others:
            if q.plan is not None:
                py, pv = q.plan.at(t_c)
            else:
                pv = np.zeros_like(y) if q.vel is None else q.vel
                py = q.position_at(t_c)
            oy.append(py)
            ov.append(pv)
        e, r, h, _ = pair_constraints(y_c[None, :] - np.array(oy), v_c[None, :] - np.array(ov),
                                      b, f.period)
        if f.vertical is not None:
            extra["alt_offset_m"] = f.vertical.update(h)
        # a_i = C A² x_c + C A B u: e·a_i >= r  <=>  (e C A B) u >= r − e·C A² x_c
        a_free = f._CA2 @ x_c
        G = e @ f._CAB
        c = r - e @ a_free - G @ dh
        if f.barrier is not None and np.any(G @ u_nom < c - 1e-9):
            disks, box = [], None
            if f.bound.kind == "norm":
                disks.append((np.zeros(2), f.bound.limit))
            else:
                box = f.bound.limit
            if f._accel_disk is not None:
                # the acceleration the autopilot flies is bounded: ask for no more
                disks.append((-a_free * f._accel_disk - dh,
                              b.accel_limit_m_s2 * abs(f._accel_disk)))
            u_nom, extra["barrier_feasible"] = nearest_feasible(u_nom, G, c, disks, box)
            extra["barrier_acted"] = True
    elif f.vertical is not None:
        extra["alt_offset_m"] = f.vertical.update(None)
    loop.command(t_c, u_nom + dh)
    return u_nom, extra


def _own_observer_many(fs: list[SampledFollower], t: np.ndarray, Y: np.ndarray,
                       c: SampledFollower) -> np.ndarray:
    """The own-state observers of followers of one model (``c``'s) to their times ``t``
    from the outputs ``Y``: the previous command held until the new one reached the
    vehicle (``lead``), then this one; returns the stacked ``x̂``."""
    X = np.array([f._z for f in fs], float)
    due = [k for k, f in enumerate(fs) if f.t is not None and t[k] > f.t]
    if due:
        dt = np.array([t[k] - fs[k].t for k in due])
        lead = np.minimum(np.array([fs[k].lead_s for k in due]), 0.5 * dt)
        Yp = np.array([fs[k].y for k in due])
        Yn = Y[due]
        U = np.array([fs[k].u for k in due])
        split = lead > 0
        new = np.empty((len(due), X.shape[1]))
        if split.any():
            s = np.flatnonzero(split)
            y_mid = Yp[s] + (Yn[s] - Yp[s]) * (lead[s] / dt[s])[:, None]
            Uo = np.array([fs[due[k]].u_old for k in s])
            Fd, Bd, Y0, Y1 = c._Px.holds_many(c._B, c._mL0, lead[s])
            xh = _apply(Fd, X[[due[k] for k in s]]) + _apply(Bd, Uo) + _apply(Y0, Yp[s]) \
                + _apply(Y1, y_mid)
            Fd, Bd, Y0, Y1 = c._Px.holds_many(c._B, c._mL0, dt[s] - lead[s])
            new[s] = _apply(Fd, xh) + _apply(Bd, U[s]) + _apply(Y0, y_mid) + _apply(Y1, Yn[s])
        if (~split).any():
            s = np.flatnonzero(~split)
            Fd, Bd, Y0, Y1 = c._Px.holds_many(c._B, c._mL0, dt[s])
            new[s] = _apply(Fd, X[[due[k] for k in s]]) + _apply(Bd, U[s]) + _apply(Y0, Yp[s]) \
                + _apply(Y1, Yn[s])
        X[due] = new
    for k, f in enumerate(fs):
        f._z = X[k]
        f.t, f.y = float(t[k]), Y[k]
    return X


def _apply(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M_k x_k`` for a stack of matrices and the rows of ``X``."""
    return (M @ X[:, :, None])[:, :, 0]


def _fields_many(fs, ins, t, Y, V, tau) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """``F_i`` of each follower (:func:`predicted_forces`), all pairs in one array per set of
    safety parameters; and, by follower, the distances to its others at its time."""
    F = np.zeros_like(Y)
    dist: dict[int, np.ndarray] = {}
    rows: dict[int, list] = {}
    for i, (f, x) in enumerate(zip(fs, ins, strict=True)):
        if f.safety is None or not x.others:
            continue
        hold = f.period if f.hold_s is None else max(f.hold_s, f.period)
        rows.setdefault(id(f.safety), []).append((i, f.safety, hold))
    zero = np.zeros(Y.shape[1])
    for group in rows.values():
        params = group[0][1]
        who, holds, qs = [], [], []
        for i, _, hold in group:
            for q in ins[i].others:
                who.append(i)
                holds.append(hold)
                qs.append(q)
        who_a = np.array(who)
        # each partner where it is at its follower's time (Peer.position_at, all at once)
        qv = np.array([zero if q.vel is None else q.vel for q in qs], float)
        age = t[who_a] - np.array([q.stamp_s for q in qs])
        oy = np.array([q.y for q in qs], float) + qv * age[:, None]
        rel = Y[who_a] - oy
        terms = pair_terms(rel, V[who_a] - qv, params, tau[who_a],
                           np.array(holds) + tau[who_a])
        np.add.at(F, who_a, terms)  # one follower's pairs summed in order
        D = np.linalg.norm(rel, axis=1)
        # a follower's pairs are consecutive rows
        cuts = np.flatnonzero(np.diff(who_a)) + 1
        for rows_i, D_i in zip(np.split(who_a, cuts), np.split(D, cuts), strict=True):
            dist[int(rows_i[0])] = D_i
    return F, dist


class SampledLeader:
    """A leader vehicle flying its group's reference ``x_0(t) = e^{A0 t} x_0(0)``.

    The vehicle's model differs from ``A0``, so the reference is tracked with the same
    machinery as a follower: law (5) with the exact reference in place of ``η̂`` and no
    formation, gains from Algorithm 1 for this one vehicle.
    """

    def __init__(self, gains: FollowerGains, A0: np.ndarray, C0: np.ndarray, x0: np.ndarray,
                 period_s: float, bound: Bound):
        self.g, self.A0, self.C0 = gains, A0, C0
        self.x0 = np.asarray(x0, float)
        self.period, self.bound = float(period_s), bound
        obs = gains.observer_model
        A, B, C, L0 = obs.A, obs.B, obs.C, gains.L0
        self._Px = LinearPropagator(A + L0 @ C)
        self._P0 = LinearPropagator(A0)
        self._B, self._mL0 = B, -L0
        self._K1 = gains.K1_observer
        self._n = gains.model.n
        self._velocity = obs.C.shape[0] > gains.model.C.shape[0]
        self._z: np.ndarray | None = None
        """``x̂`` (then ``d̂`` when estimated); None until the first tick."""
        self._d = np.zeros(obs.n - self._n)
        """``d̂`` kept over a restart of the observer (the vehicle's error is still there)."""
        self.u = np.zeros(gains.model.m)
        self.t: float | None = None
        self.y: np.ndarray | None = None

    @property
    def xhat(self) -> np.ndarray | None:
        """The estimate of the vehicle's state; set None to start it again from a
        measured state at the next tick (the disturbance estimate is kept)."""
        return None if self._z is None else self._z[:self._n]

    @xhat.setter
    def xhat(self, value) -> None:
        if value is None:
            if self._z is not None:
                self._d = self._z[self._n:].copy()
            self._z = None
        else:
            self._z = np.concatenate([np.asarray(value, float), self._d])

    @property
    def dhat(self) -> np.ndarray | None:
        """The estimated input disturbance; None when not estimated or before the first tick."""
        return self._z[self._n:] if self.g.disturbance and self._z is not None else None

    def reference(self, t: float) -> np.ndarray:
        """``x_0(t)``."""
        return self._P0.expm(t) @ self.x0

    def tick(self, t: float, y: np.ndarray, initial_state: np.ndarray | None = None,
             v: np.ndarray | None = None) -> TickResult:
        """The command for ``[t, t + period]`` from the measured position ``y`` (and velocity
        ``v``, which an observer with a disturbance estimate needs)."""
        y = np.asarray(y, float)
        if self._velocity:
            if v is None:
                raise ValueError(f"leader {self.g.id}: its observer estimates a disturbance "
                                 "and needs the measured velocity")
            y = np.concatenate([y, np.asarray(v, float)])
        if self._z is None:
            self.xhat = (np.zeros(self.g.model.n) if initial_state is None
                         else np.asarray(initial_state, float))
        elif t > self.t:
            Fd, Bd, Y0, Y1 = self._Px.holds(self._B, self._mL0, t - self.t)
            self._z = Fd @ self._z + Bd @ self.u + Y0 @ self.y + Y1 @ y
        self.t, self.y = t, y
        tau = self.period / 2
        Fd, Bd, Y0m, Y1m = self._Px.holds(self._B, self._mL0, tau)
        xhat_m = Fd @ self._z + Bd @ self.u + (Y0m + Y1m) @ y
        ref = self.reference(t + tau)
        u_law = control(self._K1, self.g.K2, 0.0, xhat_m, ref, 0.0)
        u, clipped = self.bound.apply(u_law)
        self.u = u
        return TickResult(u=u, u_law=u_law, clipped=clipped, F=np.zeros(self.C0.shape[0]),
                          yhat=self.C0 @ self.reference(t))
