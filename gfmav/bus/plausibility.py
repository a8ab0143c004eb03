"""Is a neighbour's state physically possible? Checked at the receiver, whatever the transport.

A state that decodes is not yet a state to steer by: a faulty or forged publisher can send
positions a kilometre away, estimates of 1e300, a copy of a leader shifted by 20 m, or time
stamps from the future. :class:`Plausibility` refuses, per neighbour,

- positions farther from the mission origin than the mission's area allows, and velocities
  above the sender's profile limit;
- leader-observer estimates (``η̂``, ``ŷ``) outside the same area;
- a position that moved farther since the previous accepted state than the sender's speed
  allows over the time between their stamps (plus a measurement margin);
- a time stamp ahead of the receiver's mission clock, and a sequence number that jumps far
  ahead of the previous one;
- a leader's reference (``η̂ = x_0``, ``ŷ = C_0 x_0``) that is not the mission's: every
  receiver knows ``A_0`` and the leader's ``x_0(0)``, so ``x_0(t) = e^{A_0 t} x_0(0)`` at the
  state's stamp is checked to 1 mm, whatever time has passed since the last accepted state;
- a position or velocity the sender cannot have reached from its last accepted state with
  its acceleration bound (``accel_m_s2``): the velocity changes by at most ``a·dt``, the
  position by at most ``a·dt²/2`` from where the last velocity would have taken it.

A refused state is counted and never becomes the neighbour's latest; a neighbour whose
every state is refused goes stale and is left out as a silent one. A forged leader is
refused at any rate and for any length of time. A compromised follower can bend the
formation only within physically possible states: a plausible lie (a position 1 m off,
moving as the vehicle could) still passes — docs/security.md and docs/live-system.md say what it costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gfmav.bus.payload import StateMsg
from gfmav.core.memo import IdentityMemo

__all__ = ["LeaderReference", "Plausibility", "for_mission"]

_SEQ_MOD = 2**32


@dataclass(frozen=True)
class Plausibility:
    """What one neighbour's states may be.

    Parameters
    ----------
    speed_m_s : float
        Largest horizontal speed of the sender's vehicle (its profile's limit).
    area_m : float
        Largest distance from the mission origin of any position or estimate.
    margin_m : float
        Slack on the position jump between two states (measurement noise, timing).
    clock_ahead_s : float
        How far a stamp may be ahead of the receiver's mission clock.
    max_seq_jump : int
        Largest forward jump of the sequence number (beyond the stamps' distance).
    accel_m_s2 : float, optional
        Largest horizontal acceleration of the sender (None: not checked).
    margin_m_s : float
        Slack on the velocity change between two states.
    reference : LeaderReference, optional
        A leader's reference the mission fixes (None: a follower, not checked).
    """

    speed_m_s: float
    area_m: float
    margin_m: float = 2.0
    clock_ahead_s: float = 0.5
    max_seq_jump: int = 1000
    accel_m_s2: float | None = None
    margin_m_s: float = 1.0
    reference: LeaderReference | None = field(default=None, compare=False)

    def refusal(self, msg: StateMsg, previous: StateMsg | None,
                mission_now_s: float | None = None) -> str | None:
        """Why ``msg`` is not a possible successor of ``previous`` (None: it is)."""
        why = _ALONE.get(msg, self, lambda: self._alone(msg))
        if why is not None:
            return why
        if mission_now_s is not None and msg.stamp_s > mission_now_s + self.clock_ahead_s:
            return f"stamp {msg.stamp_s:.3f} s ahead of the mission clock ({mission_now_s:.3f} s)"
        if previous is None:
            return None
        dt = abs(msg.stamp_s - previous.stamp_s)
        jump = math.dist(msg.y, previous.y)
        if jump > self.speed_m_s * dt + self.margin_m:
            return (f"moved {jump:.3g} m in {dt:.3g} s, more than its speed allows "
                    f"({self.speed_m_s:g} m/s)")
        a = self.accel_m_s2
        if a is not None and msg.vel is not None and previous.vel is not None:
            dv = math.dist(msg.vel, previous.vel)
            if dv > a * dt + self.margin_m_s:
                return (f"velocity changed {dv:.3g} m/s in {dt:.3g} s, more than its "
                        f"acceleration allows ({a:g} m/s^2)")
            ahead = (previous.y[0] + previous.vel[0] * dt, previous.y[1] + previous.vel[1] * dt)
            off = math.dist(msg.y, ahead)
            if off > 0.5 * a * dt * dt + self.margin_m:
                return (f"position {off:.3g} m from where its velocity took it in {dt:.3g} s, "
                        f"more than its acceleration allows ({a:g} m/s^2)")
        step = (msg.seq - previous.seq) % _SEQ_MOD
        if step < _SEQ_MOD // 2 and step > self.max_seq_jump + 100 * dt:
            return f"sequence number jumped by {step}"
        return None

    def _alone(self, msg: StateMsg) -> str | None:
        """Why ``msg`` is impossible whatever came before it (None: it is possible)."""
        if _norm(msg.y) > self.area_m:
            return f"position {_norm(msg.y):.3g} m from the origin, beyond the area ({self.area_m:g} m)"
        if msg.vel is not None and _norm(msg.vel) > 1.5 * self.speed_m_s:
            return f"speed {_norm(msg.vel):.3g} m/s above the sender's limit ({self.speed_m_s:g} m/s)"
        if _norm(msg.yhat) > self.area_m:
            return f"estimate y_hat {_norm(msg.yhat):.3g} m from the origin, beyond the area"
        if msg.eta is not None and not all(abs(v) <= 10 * self.area_m for v in msg.eta):
            return "estimate eta_hat beyond the area"
        if self.reference is not None:
            return self.reference.refusal(msg)
        return None


class LeaderReference:
    """A leader's reference as the mission fixes it: ``x_0(t) = e^{A_0 t} x_0(0)``, and
    ``ŷ = C_0 x_0``. The leader publishes exactly this (:class:`gfmav.core.sampled.
    SampledLeader.reference`); a receiver checks a state's ``η̂`` and ``ŷ`` against it."""

    TOLERANCE_M = 1e-3
    """Largest difference in any component (m, m/s): floating point, not physics."""

    def __init__(self, A0, C0, x0) -> None:
        from gfmav.core.dynamics import LinearPropagator

        self._P = LinearPropagator(np.asarray(A0, float))
        self.C0, self.x0 = np.asarray(C0, float), np.asarray(x0, float)

    def at(self, t: float) -> np.ndarray:
        return self._P.expm(t) @ self.x0

    def refusal(self, msg: StateMsg) -> str | None:
        if msg.eta is None:
            return "a leader's state without its reference x_0"
        x0 = self.at(msg.stamp_s)
        if len(msg.eta) != len(x0):
            return f"a leader's reference of dimension {len(msg.eta)}, the mission's is {len(x0)}"
        off = float(np.max(np.abs(np.asarray(msg.eta) - x0)))
        off_y = float(np.max(np.abs(np.asarray(msg.yhat) - self.C0 @ x0)))
        if max(off, off_y) > self.TOLERANCE_M:
            return (f"leader reference {max(off, off_y):.3g} from the mission's x_0(t) at "
                    f"t = {msg.stamp_s:.3f} s (e^(A0 t) x_0(0): every receiver knows it)")
        return None


_ALONE = IdentityMemo(4096)
"""The verdict of :meth:`Plausibility._alone` on the latest states, by message and bounds: the
agents of one process share each state message, and each of its receivers checks it."""


def for_mission(mission, agents, samples: int = 400) -> dict[str, Plausibility]:
    """The bounds of each of ``agents`` (ids) from the mission.

    An agent's speed bound is 1.5 times the fastest its group's reference moves over the
    horizon (the leader's ``C0 A0 x_0(t)`` plus, for a follower, the formation's
    ``C0 h'(t)``), and at least its profile's speed limit. The area holds every initial
    position plus the horizon at the fastest bound. A follower's acceleration bound is 1.5
    times what its profile can fly (:meth:`gfmav.vehicle.VehicleProfile.available_accel`;
    none for a profile of relative degree one); a leader's reference is the mission's.
    """
    import numpy as np
    import scipy.linalg as sla

    # cheap: it runs while every agent of a mission starts at once
    t = np.linspace(0.0, mission.horizon_s, samples)
    A0, C0 = mission.A0, mission.C0
    step = sla.expm(A0 * (t[1] - t[0]))
    ref_speed = {}
    for g in mission.groups:
        x = np.empty((samples, A0.shape[0]))
        x[0] = mission.agent(g.leader).x0
        for k in range(1, samples):
            x[k] = step @ x[k - 1]
        ref_speed[g.id] = float(np.max(np.linalg.norm(x @ (C0 @ A0).T, axis=1)))
    speed = {}
    for a in mission.agents:
        v = ref_speed[a.group]
        if not a.is_leader and a.formation is not None and a.id in agents:
            v += max(float(np.linalg.norm(C0 @ a.formation.hdot(tk))) for tk in t[::8])
        speed[a.id] = max(a.vehicle.limits.speed_m_s, 1.5 * v)
    start = max(float(np.linalg.norm((C0 @ a.x0) if a.is_leader else (a.vehicle.model.C @ a.x0)))
                for a in mission.agents)
    area = start + max(speed.values()) * mission.horizon_s + 100.0
    out = {}
    for aid in agents:
        a = mission.agent(aid)
        if a.is_leader:
            out[aid] = Plausibility(speed_m_s=speed[aid], area_m=area,
                                    reference=LeaderReference(A0, C0, a.x0))
        else:
            acc = a.vehicle.available_accel()
            out[aid] = Plausibility(speed_m_s=speed[aid], area_m=area,
                                    accel_m_s2=1.5 * acc if acc > 0 else None)
    return out


def _norm(v) -> float:
    return math.hypot(*v) if v is not None else 0.0
