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

from gfmav.core.design import Design, FollowerGains
from gfmav.core.dynamics import LinearPropagator
from gfmav.core.formation import Formation
from gfmav.core.law import bound_box, bound_norm, compensation, control
from gfmav.core.potential import SafetyParams, force_magnitude

__all__ = ["Peer", "SampledFollower", "SampledLeader", "predicted_forces", "TickResult",
           "LOOKAHEAD_MARGIN_M", "Bound"]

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
    rel = y[None, :] - others_y
    vrel = v[None, :] - others_v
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
    return (f[:, None] * e).sum(axis=0)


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
                 lead_s: float = 0.0):
        self.lead_s = float(lead_s)
        """Expected time from a tick to its command acting on the vehicle (compute, link and
        autopilot latency); the law is evaluated for the interval the command will act in."""
        self.hold_s: float | None = None
        """How long the coming command may be held (default: the period). A host that
        stalls holds it longer; the barrier is then felt over that longer horizon."""
        self.u_old = np.zeros(gains.model.m)
        self.g, self.d, self.formation = gains, d, formation
        self.w0, self.period, self.bound, self.safety = float(pinning), float(period_s), bound, safety
        A, B, C, L0 = gains.model.A, gains.model.B, gains.model.C, gains.L0
        self._Px = LinearPropagator(A + L0 @ C)
        self._B, self._mL0 = B, -L0
        self._P0 = LinearPropagator(d.A0)
        self._Pe: dict[float, LinearPropagator] = {}
        self._muK0 = d.mu * d.K0
        self._K3Ct = gains.K3 @ gains.model.C.T
        self.xhat = np.zeros(gains.model.n)
        self.eta = np.zeros(d.A0.shape[0])
        self.u = np.zeros(gains.model.m)
        self.t: float | None = None
        self.y: np.ndarray | None = None
        self.t_eta: float | None = None
        """Time of ``eta`` (it runs on without own measurements: :meth:`observe`)."""

    def _leader_propagator(self, degree: float) -> LinearPropagator:
        """Of ``A0 − μ d K0 C0``, for the degree ``d`` of the neighbours present now."""
        key = round(float(degree), 9)
        if key not in self._Pe:
            d = self.d
            self._Pe[key] = LinearPropagator(d.A0 - d.mu * key * d.K0 @ d.C0)
        return self._Pe[key]

    def _eta_of(self, p: Peer, t: float) -> np.ndarray | None:
        return None if p.eta is None else self._P0.expm(t - p.stamp_s) @ p.eta

    def _yhat_of(self, p: Peer, t: float) -> np.ndarray:
        e = self._eta_of(p, t)
        return p.yhat if e is None else self.d.C0 @ e

    def _weighted(self, peers: list[tuple[float, Peer]], leader: Peer | None, t: float):
        s = np.zeros(self.d.C0.shape[0])
        deg = 0.0
        for w, p in peers:
            s += w * self._yhat_of(p, t)
            deg += w
        if leader is not None and self.w0 > 0:
            s += self.w0 * self._yhat_of(leader, t)
            deg += self.w0
        return s, deg

    def _observe(self, t: float, peers: list[tuple[float, Peer]], leader: Peer | None):
        """The distributed observer ``eta`` to ``t`` (neighbours' data at both ends of the
        interval, for the same neighbour set); ``(s_now, Pe)`` for the law."""
        s_now, deg = self._weighted(peers, leader, t)
        Pe = self._leader_propagator(deg)
        if self.t_eta is not None and t > self.t_eta:
            s_prev, _ = self._weighted(peers, leader, self.t_eta)
            Fe, S0, S1 = Pe.foh(self._muK0, t - self.t_eta)
            self.eta = Fe @ self.eta + S0 @ s_prev + S1 @ s_now
        if self.t_eta is None or t > self.t_eta:
            self.t_eta = t
        return s_now, Pe

    def observe(self, t: float, peers: list[tuple[float, Peer]], leader: Peer | None) -> None:
        """Only the distributed observer to ``t``: it needs the neighbours, not the own
        vehicle, so it runs on while the vehicle is lost and the agent comes back with a
        current estimate of its leader."""
        self._observe(t, peers, leader)

    def resume(self, t: float, y: np.ndarray, xhat: np.ndarray | None) -> None:
        """Start the own-state observer again at ``t`` from a measured state (after the
        vehicle was lost: the held output of before the gap says nothing about now)."""
        if xhat is not None:
            self.xhat = np.asarray(xhat, float).copy()
        self.t, self.y = t, np.asarray(y, float)
        self.u_old = self.u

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
        d = self.d
        y = np.asarray(y, float)
        s_now, Pe = self._observe(t, peers, leader)
        if self.t is not None and t > self.t:
            dt = t - self.t
            lead = min(self.lead_s, 0.5 * dt)
            if lead > 0:
                # the previous command held until the new one reached the vehicle
                y_mid = self.y + (y - self.y) * (lead / dt)
                Fd, Bd, Y0, Y1 = self._Px.holds(self._B, self._mL0, lead)
                xh = Fd @ self.xhat + Bd @ self.u_old + Y0 @ self.y + Y1 @ y_mid
                Fd, Bd, Y0, Y1 = self._Px.holds(self._B, self._mL0, dt - lead)
                self.xhat = Fd @ xh + Bd @ self.u + Y0 @ y_mid + Y1 @ y
            else:
                Fd, Bd, Y0, Y1 = self._Px.holds(self._B, self._mL0, dt)
                self.xhat = Fd @ self.xhat + Bd @ self.u + Y0 @ self.y + Y1 @ y
        self.t, self.y = t, y
        # evaluate the law at the middle of the interval the command will act in
        tau = self.lead_s + self.period / 2
        Fm, Bm, Y0m, Y1m = self._Px.holds(self._B, self._mL0, tau)
        xhat_m = Fm @ self.xhat + Bm @ self.u + (Y0m + Y1m) @ y  # output held at its latest value
        Fe, Se = Pe.zoh(self._muK0, tau)
        eta_m = Fe @ self.eta + Se @ s_now
        h = self.formation.h(t + tau)
        r = compensation(self.g.R, d.A0, h, self.formation.hdot(t + tau))
        F = np.zeros(d.C0.shape[0])
        if self.safety is not None and others:
            oy = np.array([p.position_at(t) for p in others])
            ov = np.array([np.zeros_like(y) if p.vel is None else p.vel for p in others])
            hold = self.period if self.hold_s is None else max(self.hold_s, self.period)
            F = predicted_forces(y, np.asarray(v, float), oy, ov, self.safety, tau, hold + tau)
        u_law = control(self.g.K1, self.g.K2, self._K3Ct, xhat_m, eta_m + h, r,
                        F if self.safety is not None else None)
        u, clipped = self.bound.apply(u_law)
        self.u_old, self.u = self.u, u
        return TickResult(u=u, u_law=u_law, clipped=clipped, F=F, yhat=d.C0 @ self.eta)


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
        A, B, C, L0 = gains.model.A, gains.model.B, gains.model.C, gains.L0
        self._Px = LinearPropagator(A + L0 @ C)
        self._P0 = LinearPropagator(A0)
        self._B, self._mL0 = B, -L0
        self.xhat: np.ndarray | None = None
        self.u = np.zeros(gains.model.m)
        self.t: float | None = None
        self.y: np.ndarray | None = None

    def reference(self, t: float) -> np.ndarray:
        """``x_0(t)``."""
        return self._P0.expm(t) @ self.x0

    def tick(self, t: float, y: np.ndarray, initial_state: np.ndarray | None = None) -> TickResult:
        y = np.asarray(y, float)
        if self.xhat is None:
            self.xhat = (np.zeros(self.g.model.n) if initial_state is None
                         else np.asarray(initial_state, float))
        elif t > self.t:
            Fd, Bd, Y0, Y1 = self._Px.holds(self._B, self._mL0, t - self.t)
            self.xhat = Fd @ self.xhat + Bd @ self.u + Y0 @ self.y + Y1 @ y
        self.t, self.y = t, y
        tau = self.period / 2
        Fd, Bd, Y0m, Y1m = self._Px.holds(self._B, self._mL0, tau)
        xhat_m = Fd @ self.xhat + Bd @ self.u + (Y0m + Y1m) @ y
        ref = self.reference(t + tau)
        u_law = control(self.g.K1, self.g.K2, 0.0, xhat_m, ref, 0.0)
        u, clipped = self.bound.apply(u_law)
        self.u = u
        return TickResult(u=u, u_law=u_law, clipped=clipped, F=np.zeros(self.C0.shape[0]),
                          yhat=self.C0 @ self.reference(t))
