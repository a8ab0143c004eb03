"""The physics of a stub vehicle: the profile's linear model integrated exactly, and the altitude.

:class:`VehiclePhysics` is the part of :class:`sim_stub.vehicle.StubVehicle` that moves it
(SPEC §4): the horizontal state ``x`` follows ``x' = A x + B u`` with ``u`` held over each
physics step (the zero-order-hold map of :func:`gfmav.core.dynamics.zoh`; a setpoint that
arrives within a step splits it, :meth:`VehiclePhysics.sync_to`); ``u`` comes from the
vehicle's rules (``_control``: the setpoint's input, or the autopilot's position tracker,
:class:`gfmav.core.tracker.OutputTracker`), within the profile's limits. The altitude follows
its target with a first-order lag, rate-limited. Each step ends with the vehicle's rules
(``_after_step``) and its telemetry (``_emit_due``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gfmav.core.dynamics import LinearPropagator, zoh
from gfmav.core.plant import AccelShaper, DelayLine
from gfmav.core.tracker import OutputTracker, clip_norm
from gfmav.vehicle import VehicleProfile
from sim_stub.modes import Behaviour

__all__ = ["VehiclePhysics", "Setpoint"]


@dataclass(frozen=True)
class Setpoint:
    """A setpoint in the mission frame, as the physics step uses it."""

    t: float
    """Simulated time it was received, s."""
    pos_ne: np.ndarray | None = None
    """Mission-frame north/east, m."""
    vel_ne: np.ndarray | None = None
    acc_ne: np.ndarray | None = None
    u: np.ndarray | None = None
    """The profile's input itself, when the setpoint carried it."""
    alt_m: float | None = None
    """Altitude above home, m."""
    climb_m_s: float | None = None
    """Climb rate (``-vz``), m/s, when the altitude is rate-controlled."""
    yaw_rad: float | None = None
    times_out: bool = False
    """Velocity/acceleration/attitude control (ArduPilot's GUID_TIMEOUT applies)."""


class VehiclePhysics:
    """Model, integration and altitude of :class:`sim_stub.vehicle.StubVehicle` (a mixin)."""

    # model -------------------------------------------------------------------------------
    def _prepare_model(self, profile: VehicleProfile) -> None:
        A, B, C = profile.model.A, profile.model.B, profile.model.C
        self._A, self._B, self._C = A, B, C
        self._Ad, self._Bd = zoh(A, B, self.dt)
        self._prop = LinearPropagator(A)
        self.tracker = OutputTracker(A, B, C, profile.stub.tracker_kp, profile.stub.tracker_kv,
                                     where=str(profile.path))
        self._CA, self._CB = self.tracker.CA, self.tracker.CB
        self._alt_decay = math.exp(-self.dt / profile.stub.alt_tau_s)
        self._is_rover = profile.frame == "rover"
        # the autopilot's inner loop as the twin flies it (gfmav.core.plant): a setpoint acts
        # delay_s after it came, within the autopilot's acceleration bound
        model = profile.model
        self._delay_line = DelayLine(model.m, profile.delay_s) if profile.delay_s > 0 else None
        accel = profile.limits.shaping_accel_m_s2
        self._shaper = None if accel is None else AccelShaper(model, accel, profile.limits.shaping_jerk_m_s3)
        self._accel_ne = np.zeros(2)
        """The horizontal acceleration of the last step (the jerk bound's memory), m/s²."""

    def _inner_loop(self, t: float, u: np.ndarray, h: float) -> np.ndarray:
        """The input that acts over ``[t, t + h]``: the setpoints' ``u`` of ``delay_s`` ago
        (the autopilot's own modes act at once), shaped to the acceleration bound."""
        line = self._delay_line
        if line is not None:
            streamed = self.behaviour is Behaviour.EXTERNAL and self.target is not None \
                and self.target.times_out
            line.command(t if streamed else t - line.delay_s, u)
            u = line.acting(t)
            line.forget_before(t)
        if self._shaper is not None and h > 0:
            Ad, Bd = (self._Ad, self._Bd) if abs(h - self.dt) < 1e-12 else self._prop.zoh(self._B, h)
            u = self._shaper.shape_step(self.x, u, Ad, Bd, h, self._accel_ne)
            CA = self._CA
            self._accel_ne = (CA @ (Ad @ self.x + Bd @ u) - CA @ self.x) / h
        return u

    # time --------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Move simulated time on by ``dt`` s (whole physics steps; the rest is carried)."""
        if not dt >= 0:
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        self.advance_to(self._t_requested + dt)

    def advance_to(self, t: float) -> None:
        """Run every physics step up to simulated time ``t``."""
        self._t_requested = max(self._t_requested, float(t))
        target_steps = int(math.floor(self._t_requested / self.dt + 1e-6))
        while self.steps < target_steps:
            self._step()

    def sync_to(self, t: float) -> None:
        """Bring the horizontal state to exactly ``t`` with the command in force.

        Called when a datagram arrives, before it is handled, so that a setpoint takes effect
        at its arrival and not at the next physics-step boundary: the zero-order hold the
        vehicle applies then starts when the setpoint came, as on a real autopilot.
        """
        self.advance_to(t)
        self._t_clock = max(self._t_clock, float(t))
        t = min(float(t), (self.steps + 1) * self.dt)
        h = t - self._x_t
        if h <= 1e-9 or not self.moving:
            return
        u = self._inner_loop(self._x_t, self._clamp_u(self._control()), h)
        Ad, Bd = self._prop.zoh(self._B, h)
        x = Ad @ self.x + Bd @ u
        if math.isfinite(x @ x):
            self.x, self.u = x, u
            self._x_t = t

    def _step(self) -> None:
        self.flavour.check_setpoint_loss(self)
        h = self.dt
        self._step_altitude(h)
        if self.moving:
            h_x = (self.steps + 1) * h - self._x_t  # the part of the step not yet integrated
            u = self._inner_loop(self._x_t, self._clamp_u(self._control()), max(h_x, 0.0))
            if abs(h_x - h) < 1e-12:
                Ad, Bd = self._Ad, self._Bd
            else:
                Ad, Bd = self._prop.zoh(self._B, max(h_x, 0.0))
            x = Ad @ self.x + Bd @ u
            if math.isfinite(x @ x):      # one dot product: NaN, inf and overflow alike
                self.x, self.u = x, u
            else:
                self.counters.nonfinite_state += 1
        else:
            self.u = np.zeros(2)
        self.steps += 1
        self.t = self.steps * h
        self._x_t = self.t
        self.counters.physics_steps += 1
        self._after_step()
        self._emit_due()

    def _step_altitude(self, h: float) -> None:
        if self._is_rover:
            return
        old = self.alt_m
        if not self.armed:
            self.alt_m = self.alt_target_m = 0.0
        elif self.behaviour is Behaviour.LAND or self._plan_lands():
            self.alt_target_m = 0.0
            self.alt_m = max(0.0, old - self.flavour.land_speed_m_s(self) * h)
        else:
            if self.behaviour is Behaviour.AUTO and self.plan is not None \
                    and (leg := self.plan.leg) is not None and leg.alt_m is not None:
                self.alt_target_m = leg.alt_m
            if self.behaviour is Behaviour.TAKEOFF:
                self.alt_target_m = self.takeoff_alt_m
            elif self.behaviour is Behaviour.EXTERNAL and self.target is not None:
                sp = self.target
                if sp.alt_m is not None:
                    self.alt_target_m = sp.alt_m
                elif sp.climb_m_s is not None:
                    self.alt_target_m += sp.climb_m_s * h
            self.alt_target_m = max(0.0, self.alt_target_m)
            new = self.alt_target_m + (old - self.alt_target_m) * self._alt_decay
            step = self.profile.limits.climb_m_s * h
            self.alt_m = max(0.0, min(old + step, max(old - step, new)))
        self.alt_rate_m_s = (self.alt_m - old) / h

    def _track(self, sp: Setpoint) -> np.ndarray:
        lim = self.profile.limits
        # position targets of the autopilot's own modes fly at its cruise speed
        speed = lim.speed_m_s if self.cruise_m_s is None else min(lim.speed_m_s, self.cruise_m_s)
        return self.tracker.command(self.x, self.u, pos=sp.pos_ne, vel=sp.vel_ne, acc=sp.acc_ne,
                                    speed_m_s=lim.speed_m_s, pos_speed_m_s=speed, dt=self.dt)

    def _clamp_u(self, u: np.ndarray) -> np.ndarray:
        lim = self.profile.limits
        kind = self.profile.input
        if kind == "velocity":
            return clip_norm(u, lim.speed_m_s)
        if kind == "acceleration":
            return clip_norm(u, lim.accel_m_s2)
        return np.clip(u, -lim.tilt_rad, lim.tilt_rad)
