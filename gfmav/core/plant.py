"""A vehicle as its autopilot flies it: the profile's linear model, the inner loop's input
delay and the autopilot's bound on the horizontal acceleration.

One implementation for the offline twin (:mod:`gfmav.sampled_sim`), the stub vehicle
(:mod:`sim_stub.physics`) and the barrier's own prediction (:mod:`gfmav.core.barrier`):

- ``x' = A x + B u(t − delay)``: a command acts ``delay_s`` after it was sent (the identified
  shaping of ArduCopter's or PX4's setpoint, ``gfmav identify --delay``);
- the output's acceleration ``y'' = C A² x + C A B u`` is bounded in norm by ``accel_m_s2``
  (ArduCopter shapes a GUIDED velocity target with ``WPNAV_ACCEL``, PX4 with ``MPC_ACC_HOR``):
  a command that would exceed it acts as the command that reaches the bound in the same
  direction, ``u_eff = (C A B)⁻¹ (clip(a) − C A² x)``. Without the bound the model is
  integrated exactly (zero-order hold per piece of constant input); with it in steps of at
  most :data:`SHAPING_STEP_S`.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from gfmav.core.dynamics import LinearModel, LinearPropagator

__all__ = ["AccelShaper", "DelayLine", "InnerLoop", "SHAPING_STEP_S"]

SHAPING_STEP_S = 0.01
"""Longest integration step while the acceleration bound is in force, s (an autopilot's
position controller runs at 100-400 Hz)."""


class AccelShaper:
    """The input that keeps ``‖C A² x + C A B u‖ ≤ accel_m_s2`` (see the module's text).

    Parameters
    ----------
    model : LinearModel
        Relative degree two from ``u`` to ``y`` (``C B = 0``, ``C A B`` invertible), as every
        velocity, acceleration and attitude profile is.
    accel_m_s2 : float
    """

    def __init__(self, model: LinearModel, accel_m_s2: float, jerk_m_s3: float | None = None):
        A, B, C = model.A, model.B, model.C
        if np.abs(C @ B).max() > 1e-12:
            raise ValueError("an acceleration bound needs C B = 0 (the input acts on the "
                             "output's acceleration, not its velocity)")
        self.CA2, self.CAB = C @ A @ A, C @ A @ B
        if abs(np.linalg.det(self.CAB)) < 1e-12:
            raise ValueError("an acceleration bound needs C A B invertible")
        self.CAB_inv = np.linalg.inv(self.CAB)
        self._CA = C @ A
        self._step_inv: dict[int, tuple] = {}
        self.limit = float(accel_m_s2)
        self.jerk = None if jerk_m_s3 is None else float(jerk_m_s3)
        """Bound on the acceleration's rate of change (ArduCopter ``PSC_JERK_XY``), m/s³."""

    def accel(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``y''`` of the linear model."""
        return self.CA2 @ x + self.CAB @ u

    def shape(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The input whose instantaneous acceleration is the bounded one."""
        a = self.accel(x, u)
        n = float(np.linalg.norm(a))
        if n <= self.limit:
            return u
        return self.CAB_inv @ (a * (self.limit / n) - self.CA2 @ x)

    def shape_step(self, x: np.ndarray, u: np.ndarray, Ad: np.ndarray, Bd: np.ndarray,
                   h: float, a_prev: np.ndarray | None = None,
                   CAx: np.ndarray | None = None) -> np.ndarray:
        """The input held over a step of ``h`` (``x⁺ = Ad x + Bd u``) whose *mean*
        acceleration over the step is the bounded one, in the direction of the acceleration
        ``u`` asks for now (exact for a held input: no drift with the step's length); with a
        jerk bound, also within ``jerk · h`` of ``a_prev``, the previous step's. ``CAx``:
        ``C A x`` where the caller has it (a loop of steps carries it from the last one)."""
        a = self.accel(x, u)
        n = math.sqrt(a @ a)  # np.linalg.norm's sum, at a fifth of its cost on a 2-vector
        if n > self.limit:
            a = a * (self.limit / n)
        elif self.jerk is None or a_prev is None:
            return u
        if self.jerk is not None and a_prev is not None:
            step = a - a_prev
            sn = math.sqrt(step @ step)
            if sn > self.jerk * h:
                a = a_prev + step * (self.jerk * h / sn)
            elif n <= self.limit:
                return u
        key = id(Bd)
        inv = self._step_inv.get(key)
        if inv is None or inv[0] is not Bd or inv[1] is not Ad:
            # per step matrices: (C A Bd)⁻¹ and C A Ad
            inv = (Bd, Ad, np.linalg.inv(self._CA @ Bd), self._CA @ Ad)
            self._step_inv[key] = inv
        if CAx is None:
            CAx = self._CA @ x
        return inv[2] @ (CAx + a * h - inv[3] @ x)


class DelayLine:
    """Commands by the time they act: sent at ``t``, in force from ``t + delay_s`` until the
    next one acts."""

    def __init__(self, m: int, delay_s: float = 0.0):
        self.delay_s = float(delay_s)
        self._sent: deque[tuple[float, np.ndarray]] = deque([(-np.inf, np.zeros(m))])

    def command(self, t_sent: float, u) -> None:
        """``u`` is sent at ``t_sent`` (not before the last command's time)."""
        t_act = float(t_sent) + self.delay_s
        u = np.asarray(u, float).copy()
        while self._sent and self._sent[-1][0] >= t_act:
            self._sent.pop()   # a newer command sent at the same time replaces it
        self._sent.append((t_act, u))

    def acting(self, t: float) -> np.ndarray:
        """The command in force at ``t``."""
        u = self._sent[0][1]
        for t_act, v in self._sent:
            if t_act > t + 1e-12:
                break
            u = v
        return u

    def changes(self, t0: float, t1: float) -> list[float]:
        """When a command starts to act within ``(t0, t1)``."""
        return [ta for ta, _ in self._sent if t0 < ta < t1]

    def forget_before(self, t: float) -> None:
        """Drop the commands superseded before ``t`` (the one in force at ``t`` stays)."""
        while len(self._sent) > 1 and self._sent[1][0] <= t + 1e-12:
            self._sent.popleft()


class InnerLoop:
    """One vehicle's horizontal state under delayed, acceleration-bounded commands.

    Parameters
    ----------
    model : LinearModel
    x0 : (n,) array
        State at ``t0``.
    delay_s : float
        Input delay.
    accel_m_s2 : float or None
        Bound on the output's acceleration (None: the linear model alone).
    t0 : float
    gain, offset : float, (m,) array or None
        What the vehicle does that its model does not say: it flies ``gain · u + offset``
        for a command ``u`` (a gain error, drag, a steady wind). The offline twin's what-if;
        1 and None are the model.
    """

    def __init__(self, model: LinearModel, x0, delay_s: float = 0.0,
                 accel_m_s2: float | None = None, t0: float = 0.0, jerk_m_s3: float | None = None,
                 gain: float = 1.0, offset=None):
        self.model = model
        self.gain = float(gain)
        self.offset = None if offset is None else np.asarray(offset, float)
        self.x = np.asarray(x0, float).copy()
        self.t = float(t0)
        self.line = DelayLine(model.m, delay_s)
        self.shaper = None if accel_m_s2 is None else AccelShaper(model, accel_m_s2, jerk_m_s3)
        self.a = np.zeros(model.C.shape[0])
        """The output's mean acceleration over the last step (the jerk bound's memory)."""
        self._CA = model.C @ model.A
        self._prop = LinearPropagator(model.A)

    def command(self, t_sent: float, u) -> None:
        """``u`` is sent at ``t_sent`` (not before the last command's time)."""
        if self.gain != 1.0 or self.offset is not None:
            u = self.gain * np.asarray(u, float) + (0.0 if self.offset is None else self.offset)
        self.line.command(t_sent, u)

    def advance(self, t: float) -> np.ndarray:
        """Integrate to ``t``; returns the state."""
        self.x, self.a = self._integrate(self.x, self.t, float(t), self.a)
        self.t = max(self.t, float(t))
        self.line.forget_before(self.t)
        return self.x

    def predict(self, t: float, x: np.ndarray | None = None, t_from: float | None = None) -> np.ndarray:
        """The state at ``t`` under the commands already sent, from ``x`` at ``t_from``
        (default: the loop's own state and time); nothing is changed."""
        x = self.x if x is None else np.asarray(x, float)
        return self._integrate(x, self.t if t_from is None else float(t_from), float(t), self.a)[0]

    def _integrate(self, x: np.ndarray, t0: float, t1: float, a: np.ndarray):
        if t1 <= t0:
            return x.copy(), a
        edges = [t0] + self.line.changes(t0, t1) + [t1]
        B = self.model.B
        acc = a
        for a, b in zip(edges, edges[1:], strict=False):
            u = self.line.acting(a)
            if self.shaper is None:
                Ad, Bd = self._prop.zoh(B, b - a)
                x = Ad @ x + Bd @ u
                continue
            k = max(1, int(np.ceil((b - a) / SHAPING_STEP_S - 1e-9)))
            h = (b - a) / k
            Ad, Bd = self._prop.zoh(B, h)
            CA, shape = self._CA, self.shaper.shape_step
            CAx = CA @ x
            for _ in range(k):
                x = Ad @ x + Bd @ shape(x, u, Ad, Bd, h, acc, CAx)
                CAx_new = CA @ x
                acc = (CAx_new - CAx) / h
                CAx = CAx_new
        return x, acc
