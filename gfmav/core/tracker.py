"""The autopilot's own position tracker on a linear model: what a vehicle does when it holds,
flies to a point or follows a velocity on its own (SPEC §4).

The tracker inverts the model's output dynamics. For a relative-degree-2 output (``C B = 0``,
every shipped profile) it asks for the output acceleration
``a = a_ff + kv (v_ref - y')`` with ``v_ref = v_ff + kp (p_sp - y)`` (speed-limited) and solves
``C A^2 x + C A B u = a`` for ``u``; for relative degree 1 it solves ``C A x + C B u = v_ref``.
Terms whose setpoint field is absent are dropped. The loop on the output is
``e'' + kv e' + kv kp e = 0`` (defaults 1 and 2: natural frequency ``sqrt 2`` rad/s, damping
0.71).

The stub vehicle (:mod:`sim_stub.vehicle`) flies its hold, takeoff, missions and position
setpoints with it; the offline twin (:func:`gfmav.sampled_sim.simulate_sampled`) flies a
stalled agent's vehicle in its autopilot's failsafe hold with it.
"""

from __future__ import annotations

import numpy as np

from gfmav.errors import ConfigError

__all__ = ["OutputTracker", "clip_norm"]


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to norm ``limit`` when longer (2-vectors)."""
    n = float(np.hypot(v[0], v[1]))
    return v * (limit / n) if n > limit else v


class OutputTracker:
    """The position/velocity tracker of one linear model ``x' = A x + B u``, ``y = C x``.

    Parameters
    ----------
    A, B, C : arrays
    kp, kv : float
        Position and velocity gains (a profile's ``[stub] tracker_kp``, ``tracker_kv``).
    where : str
        Names the model in the error raised when it cannot be tracked.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, kp: float, kv: float,
                 where: str = "model"):
        self.A, self.B, self.C = A, B, C
        self.CA, self.CB, self.CAA = C @ A, C @ B, C @ A @ A
        CAB = C @ A @ B
        scale = max(1.0, float(np.abs(B).max()))
        if np.linalg.matrix_rank(self.CB, tol=1e-9 * scale) == 2:
            self.rel_degree = 1
            self.inv = np.linalg.pinv(self.CB)
        elif np.abs(self.CB).max() <= 1e-9 * scale and np.linalg.matrix_rank(CAB) == 2:
            self.rel_degree = 2
            self.inv = np.linalg.pinv(CAB)
        else:
            raise ConfigError(f"{where}: the stub's position tracker needs C B or "
                              f"(with C B = 0) C A B of rank 2")
        self.kp, self.kv = float(kp), float(kv)

    def command(self, x: np.ndarray, u: np.ndarray, *, pos=None, vel=None, acc=None,
                speed_m_s: float, pos_speed_m_s: float | None = None, dt: float = 0.0) -> np.ndarray:
        """The input that tracks ``pos``/``vel``/``acc`` (mission-frame north/east; any may
        be None) from state ``x`` with ``u`` the input in force.

        ``speed_m_s`` limits the velocity asked for; ``pos_speed_m_s`` (default the same)
        when flying to a position (an autopilot's cruise speed). ``dt``: a relative-degree-1
        model with only an acceleration asks for the velocity it reaches in ``dt``."""
        pos_speed = speed_m_s if pos_speed_m_s is None else pos_speed_m_s
        y = self.C @ x
        v_ff = vel if vel is not None else np.zeros(2)
        a_ff = acc if acc is not None else np.zeros(2)
        if self.rel_degree == 1:
            if pos is not None:
                v_ref = v_ff + self.kp * (pos - y)
            elif vel is not None:
                v_ref = v_ff
            else:
                v_ref = self.CA @ x + self.CB @ u + a_ff * dt
            limit = pos_speed if pos is not None else speed_m_s
            return self.inv @ (clip_norm(v_ref, limit) - self.CA @ x)
        v = self.CA @ x
        if pos is not None:
            v_ref = clip_norm(v_ff + self.kp * (pos - y), pos_speed)
            a = a_ff + self.kv * (v_ref - v)
        elif vel is not None:
            a = a_ff + self.kv * (clip_norm(v_ff, speed_m_s) - v)
        else:
            a = a_ff
        return self.inv @ (a - self.CAA @ x)
