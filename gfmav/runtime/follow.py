"""Does the vehicle do what it is told?

An autopilot that does not take a setpoint often says nothing: ArduCopter answers a
``type_mask`` it does not support by holding position, PX4 drops a setpoint outside
OFFBOARD, a geofence or a pilot may take over. :class:`FollowMonitor` notices it from the
telemetry alone: over a window it propagates the profile's model from the measured state
with the commands that were sent, and compares the velocity it predicts with the measured
one. When the commands should have changed the velocity and the vehicle did not move the
way the model says, window after window, it reports it in one line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gfmav.core.dynamics import LinearModel, LinearPropagator

__all__ = ["FollowMonitor", "FollowVerdict"]


@dataclass(frozen=True)
class FollowVerdict:
    """The outcome of one window."""

    t: float
    """End of the window on the agent's clock, s."""
    predicted_m_s: np.ndarray
    """Velocity the model predicts from the window's start and the commands sent."""
    measured_m_s: np.ndarray
    change_m_s: float
    """How much the model says the commands change the velocity over the window."""
    error_m_s: float
    """``‖measured − predicted‖``."""
    follows: bool | None
    """False when the error is a large part of the change; None when the commands ask for
    too little change to tell."""


class FollowMonitor:
    """Checks, window by window, that the measured velocity follows the model's prediction.

    Parameters
    ----------
    model : LinearModel
        The profile's model (with the autopilot's inner loop closed).
    window_s : float
        Length of one window.
    min_change_m_s : float
        Windows whose predicted change of velocity is smaller say nothing.
    max_ratio : float
        A window fails when ``error > max_ratio · change``.
    strikes : int
        Consecutive failed windows before the vehicle is reported as not following (and
        passed windows before it is reported as following again).
    """

    def __init__(self, model: LinearModel, window_s: float = 1.0, min_change_m_s: float = 0.5,
                 max_ratio: float = 0.6, strikes: int = 3):
        if not (window_s > 0 and min_change_m_s > 0 and max_ratio > 0 and strikes >= 1):
            raise ValueError("window_s, min_change_m_s and max_ratio must be > 0, strikes >= 1")
        self.model = model
        self._prop = LinearPropagator(model.A)
        self.window_s = window_s
        self.min_change = min_change_m_s
        self.max_ratio = max_ratio
        self.strikes = strikes
        self.following = True
        self.last: FollowVerdict | None = None
        self._bad = 0
        self._good = 0
        self._reset()

    def _reset(self) -> None:
        self._t0 = self._t = None
        self._x = None
        self._v0 = None
        self._u = None

    def update(self, t: float, x_meas: np.ndarray | None, vel_meas: np.ndarray,
               u_sent: np.ndarray) -> str | None:
        """One tick: the measured state and velocity at ``t`` and the command sent then.

        Returns a line to report when the verdict changes (not following / following again),
        else None.
        """
        if x_meas is None or not np.isfinite(x_meas).all() or not np.isfinite(u_sent).all():
            self._reset()
            return None
        if self._t is None or t <= self._t:
            self._t0 = self._t = t
            self._x = np.array(x_meas, float)
            self._v0 = np.array(vel_meas, float)
            self._u = np.array(u_sent, float)
            return None
        Ad, Bd = self._prop.zoh(self.model.B, t - self._t)
        self._x = Ad @ self._x + Bd @ self._u
        self._t = t
        line = None
        if t - self._t0 >= self.window_s - 1e-9:
            line = self._judge(t, np.asarray(vel_meas, float))
            self._t0 = t
            self._x = np.array(x_meas, float)
            self._v0 = np.array(vel_meas, float)
        self._u = np.array(u_sent, float)
        return line

    def _judge(self, t: float, vel: np.ndarray) -> str | None:
        pred = self.model.output_rate(self._x, self._u)
        change = float(np.linalg.norm(pred - self._v0))
        err = float(np.linalg.norm(vel - pred))
        follows = None if change < self.min_change else err <= self.max_ratio * change
        self.last = FollowVerdict(t, pred, vel, change, err, follows)
        if follows is False:
            self._bad += 1
            self._good = 0
        elif follows is True:
            self._good += 1
            self._bad = 0
        if self.following and self._bad >= self.strikes:
            self.following = False
            return (f"the vehicle does not follow its setpoints: over the last "
                    f"{self.strikes * self.window_s:g} s its velocity should have changed by "
                    f"{change:.2f} m/s, it is {err:.2f} m/s off the model "
                    f"(predicted {_vec(pred)}, measured {_vec(vel)} m/s); check the autopilot's "
                    f"mode, setpoint type and profile")
        if not self.following and self._good >= self.strikes:
            self.following = True
            return "the vehicle follows its setpoints again"
        return None


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.2f}" for x in v) + "]"
