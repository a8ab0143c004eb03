"""The stub vehicle as a pure state machine: MAVLink messages in, MAVLink messages out.

No sockets, no clock, no asyncio. :meth:`StubVehicle.handle` takes one decoded message
(pymavlink objects are plain data here) and queues the replies; :meth:`StubVehicle.advance`
moves simulated time on in fixed physics steps and queues the telemetry that falls due;
:meth:`StubVehicle.drain` hands the queued messages to whoever sends them.

Dynamics (SPEC §4)
------------------
The horizontal state ``x`` is the profile's, in the mission frame (``C x`` = mission-frame
north/east), and follows ``x' = A x + B u`` exactly: ``u`` is held over each physics step
(default 100 Hz) and the step is the zero-order-hold map of :func:`gfmav.core.dynamics.zoh`.
``u`` is

- the setpoint field named by the profile's input when the setpoint carries it and no
  position (velocity profile: ``vx, vy``; acceleration profile: ``afx, afy``; attitude
  profile: SET_ATTITUDE_TARGET's ``[tilt_n, tilt_e] = [-pitch, roll]``);
- otherwise the output of the autopilot's position tracker,
  :class:`gfmav.core.tracker.OutputTracker`, which inverts the model's output dynamics
  (gains ``tracker_kp``, ``tracker_kv`` of the profile's ``[stub]`` table; the offline twin
  flies a failsafe hold with the same tracker). Attitude setpoints on a non-attitude
  profile enter as ``a_ff = g tan(tilt)``. Holding, takeoff and landing track the point where they began.

The altitude is not part of the model: it follows its target with a first-order lag
(``alt_tau_s``), rate-limited to ``limits.climb_m_s``; targets come from takeoff, landing
(at the flavour's landing speed), position ``z`` (``alt = -z``) or velocity ``vz``
(integrated). A multirotor moves horizontally only when armed and above 0.1 m; a rover
whenever armed. Setpoint fields beyond the profile's limits are clamped, counted and
reported by STATUSTEXT (at most one every 2 s per kind); NaN/inf setpoints are refused.

The autopilot's own flights (PX4 AUTO.MISSION/AUTO.RTL, ArduCopter AUTO/RTL) fly a
:class:`sim_stub.navigator.Plan` the flavour builds on entering the mode: the tracker flies
the current leg's point at the cruise speed (``cruise_m_s``: MPC_XY_CRUISE, WPNAV_SPEED,
DO_CHANGE_SPEED, which also limits DO_REPOSITION targets), the altitude follows the leg's,
a landing leg descends at the landing speed. Missions, fences and rally points are stored
and transferred by :class:`sim_stub.mission.MissionServer`.

Frames: LOCAL_POSITION_NED is relative to the vehicle's home (where it was switched on:
``C x0``); GLOBAL_POSITION_INT is the mission-frame position converted around the
mission origin with :class:`gfmav.mavlink.geo.LocalTangentPlane`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np

from gfmav.core.dynamics import LinearPropagator, zoh
from gfmav.core.tracker import OutputTracker, clip_norm
from gfmav.errors import ConfigError
from gfmav.mavlink.codec import (
    AttitudeTargetMask,
    euler_from_quaternion,
    param_from_wire,
    param_to_wire,
    position_target_fields,
    quaternion_from_euler,
    tilt_from_quaternion,
)
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.vehicle import GRAVITY_M_S2, VehicleProfile
from sim_stub import telemetry
from sim_stub.flavours import FORCE_MAGIC, Behaviour, Flavour, flavour_for
from sim_stub.mavlink_extras import MAVLINK_MSG_ID_PROTOCOL_VERSION, ProtocolVersionMessage, ftp_reply
from sim_stub.mission import MISSION, MissionItem, MissionServer
from sim_stub.navigator import Plan

__all__ = ["StubVehicle", "Counters", "Setpoint", "DEFAULT_ORIGIN", "AIR_M"]

DEFAULT_ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich), used when neither mission nor CLI gives an origin."""
AIR_M = 0.1
"""Above this altitude a multirotor is in the air, m."""

STAMP_WINDOW_S = 1.0
"""A setpoint's ``time_boot_ms`` within this of the vehicle's clock is a lockstep stamp
(a client stamping with its own boot time is almost never this close)."""
_STATUSTEXT_MIN_INTERVAL_S = 2.0
_ACK = ml.MAV_RESULT_ACCEPTED
_DENIED = ml.MAV_RESULT_DENIED
_UNSUPPORTED = ml.MAV_RESULT_UNSUPPORTED
_FAILED = ml.MAV_RESULT_FAILED
_STREAMED_ONLY = (ml.MAVLINK_MSG_ID_ODOMETRY,)
"""Messages REQUEST_MESSAGE may ask for only where the flavour streams them."""


@dataclass
class Counters:
    """What the vehicle has seen and done; every refusal and oddity is counted here."""

    rx_messages: int = 0
    rx_bad_frames: int = 0
    """Garbage bytes, bad CRC, bad length (counted by the transport's codec)."""
    rx_truncated: int = 0
    """Datagrams ending in an unfinished frame."""
    rx_unknown_id: int = 0
    rx_signing_rejected: int = 0
    """Frames dropped by MAVLink 2 signing: unsigned, badly signed, replayed (the endpoint's
    ``signing.counts`` has them by reason; :mod:`sim_stub.signing`)."""
    rx_other_target: int = 0
    """Messages addressed to another system or component."""
    rx_ignored: int = 0
    """Well-formed messages the stub does not act on."""
    rx_invalid: int = 0
    """Messages with values the stub refuses (NaN, out of range, unknown parameter)."""
    setpoints: int = 0
    setpoints_clamped: int = 0
    setpoints_rejected: int = 0
    """Non-finite values, unsupported frame or type mask."""
    setpoints_ignored: int = 0
    """Well-formed setpoints the flavour does not take in the current mode."""
    setpoints_held: int = 0
    """Setpoints the autopilot answers by holding where it is (an unsupported type_mask)."""
    commands: int = 0
    commands_denied: int = 0
    commands_unsupported: int = 0
    failsafes: int = 0
    statustexts: int = 0
    statustexts_suppressed: int = 0
    tx_messages: int = 0
    tx_errors: int = 0
    physics_steps: int = 0
    setpoints_stale: int = 0
    """Stamped setpoints older than one already taken (lockstep; not applied)."""
    lockstep_releases: int = 0
    """Times lockstep stopped waiting for this vehicle's controller (it fell silent)."""
    lockstep_repeats: int = 0
    """Latest position samples sent again while lockstep waited for this controller."""
    nonfinite_state: int = 0
    """Physics steps discarded because the state would have become NaN/inf."""
    internal_errors: int = 0
    """Messages whose handling failed unexpectedly (dropped; the stub keeps running)."""

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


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


class StubVehicle:
    """One simulated vehicle with its autopilot.

    Parameters
    ----------
    profile : VehicleProfile
        Model, input kind, limits, stub parameters and autopilot flavour.
    system_id : int
        MAVLink system id (component id is 1, the autopilot).
    origin : GeoPoint
        Geodetic mission origin; the vehicle's home is ``origin`` shifted by ``C x0``.
    x0 : array, optional
        Initial state in the mission frame (default zeros).
    flavour : Flavour, optional
        Default: from ``profile.autopilot`` and ``profile.frame``.
    boot_delay_s : float, optional
        Time before the vehicle is armable (default ``profile.stub.boot_delay_s``).
    telemetry_rate_hz : float
        Rate of LOCAL_POSITION_NED, GLOBAL_POSITION_INT and ATTITUDE for flavours that
        stream from start.
    physics_rate_hz : float
        Fixed rate of the physics step.
    """

    def __init__(self, profile: VehicleProfile, *, system_id: int = 1,
                 origin: GeoPoint = DEFAULT_ORIGIN, x0=None, flavour: Flavour | None = None,
                 boot_delay_s: float | None = None, telemetry_rate_hz: float = 10.0,
                 physics_rate_hz: float = 100.0, name: str | None = None):
        if not 1 <= int(system_id) <= 255:
            raise ConfigError(f"system id must be 1..255, got {system_id}")
        if not (telemetry_rate_hz > 0 and physics_rate_hz > 0):
            raise ConfigError("telemetry and physics rates must be > 0 Hz")
        self.profile = profile
        self.name = name or profile.name
        self.system_id = int(system_id)
        self.flavour = flavour or flavour_for(profile.autopilot, profile.frame)
        self.dt = 1.0 / float(physics_rate_hz)
        self.telemetry_rate_hz = float(telemetry_rate_hz)
        self.boot_delay_s = (profile.stub.boot_delay_s if boot_delay_s is None
                             else float(boot_delay_s))
        self.counters = Counters()
        self._prepare_model(profile)

        n = profile.model.n
        x = np.zeros(n) if x0 is None else np.array(x0, dtype=float).reshape(-1)
        if x.shape != (n,) or not np.all(np.isfinite(x)):
            raise ConfigError(f"{self.name}: x0 must be {n} finite numbers, got {x0!r}")
        self.x = x
        self.u = np.zeros(2)
        self.home_ne = self._C @ x
        self.plane = LocalTangentPlane(origin)
        self._deg_per_m = (math.degrees(1.0 / self.plane.meridian_radius_m),
                           math.degrees(1.0 / self.plane.parallel_radius_m))
        lat, lon, _ = self.plane.to_geodetic(self.home_ne[0], self.home_ne[1], 0.0)
        self.home = GeoPoint(float(lat), float(lon), origin.alt_m)

        self.steps = 0
        self.t = 0.0
        self._x_t = 0.0
        """Time the horizontal state ``x`` refers to (a setpoint may split a physics step)."""
        self._t_clock = 0.0
        """The clock's time when the last datagram was handled (TIMESYNC answers with it)."""
        self._t_requested = 0.0
        self.alt_m = 0.0
        self.alt_target_m = 0.0
        self.alt_rate_m_s = 0.0
        self.yaw_rad = 0.0
        self.armed = False
        self.has_flown = False
        self.ground_since: float | None = None
        self.takeoff_alt_m = 0.0
        self.hold_ne = self.home_ne.copy()
        self.target: Setpoint | None = None
        self.last_setpoint_t: float | None = None
        self.stamp_t: float | None = None
        """Latest controller time stamp (``time_boot_ms`` of a setpoint, on this vehicle's
        clock) of a setpoint taken in an external mode; what lockstep waits for."""
        self.lockstep_hold_s: float | None = None
        """In lockstep (set by the server): how long one stamped setpoint holds, s."""
        self._gate_released = False
        self.failsafe_t: float | None = None
        """Simulated time of the last setpoint-loss failsafe."""
        self.mode = self.flavour.initial_mode
        self.behaviour = self.flavour.behaviours[self.mode]
        self.mode_after_disarm = self.mode
        """Where the flavour's disarm returns to (PX4: the last armable mode asked for)."""

        self.params = {p.name: float(p.default) for p in self.flavour.params}
        self._param_specs = {p.name: p for p in self.flavour.params}
        self.streams: dict[int, float] = {}
        self.stream_rates_hz: dict[int, float] = {}
        """Stream-group rates (MAV_DATA_STREAM -> Hz) for flavours with stream groups."""
        self._next_due: dict[int, float] = {}
        self._earliest_due = math.inf
        self.set_stream(ml.MAVLINK_MSG_ID_HEARTBEAT, 1.0)
        for mid, interval in self.flavour.streams_at_start(telemetry_rate_hz).items():
            self.set_stream(mid, interval)
        self._last_text_t: dict[str, float] = {}
        self.outbox: list = []
        self._after_ack: list = []
        self._cmd_frame: int | None = None
        """The frame of the COMMAND_INT being handled (``None``: a COMMAND_LONG)."""

        self.missions = MissionServer(self.flavour.mission_rules, self._home_item)
        self.plan: Plan | None = None
        """What the vehicle flies in an AUTO mode (mission, return to launch)."""
        self.cruise_m_s: float | None = None
        """Speed limit of the position tracker in the autopilot's own modes (MPC_XY_CRUISE,
        WPNAV_SPEED, DO_CHANGE_SPEED); ``None``: the profile's limit."""
        self.mission_seq = 0
        """The current mission item (MISSION_CURRENT.seq)."""
        self.mission_reached: list[tuple[float, int]] = []
        """``(t, seq)`` of every MISSION_ITEM_REACHED sent."""
        self.mission_complete = False
        self._mission_version = 0
        self.unix_boot_s = time.time()
        """UNIX time at simulated time 0 (SYSTEM_TIME); the server may set it."""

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

    # public state ------------------------------------------------------------------------
    @property
    def position_ne_m(self) -> np.ndarray:
        """Mission-frame north/east, m."""
        return self._C @ self.x

    @property
    def local_position_ne_m(self) -> np.ndarray:
        """North/east relative to home, m (LOCAL_POSITION_NED)."""
        return self._C @ self.x - self.home_ne

    @property
    def moving(self) -> bool:
        return self.armed and (self._is_rover or self.alt_m > AIR_M)

    @property
    def velocity_ne_m_s(self) -> np.ndarray:
        if not self.moving:
            return np.zeros(2)
        return self._CA @ self.x + self._CB @ self.u

    @property
    def in_air(self) -> bool:
        return not self._is_rover and self.alt_m > AIR_M

    @property
    def booting(self) -> bool:
        return self.t < self.boot_delay_s

    def boot_reason(self) -> str:
        return f"EKF not ready ({self.boot_delay_s - self.t:.1f} s)"

    def param(self, name: str) -> float:
        return self.params[name]

    # lockstep ----------------------------------------------------------------------------
    def gate_t(self) -> float:
        """Simulated time up to which this vehicle may run without a newer setpoint.

        In lockstep, an armed vehicle in an external mode whose controller stamps its
        setpoints (``time_boot_ms`` on this vehicle's clock) holds the clock at its latest
        stamp plus the hold: the command for the next interval has to arrive first.
        Otherwise (not in lockstep, another mode, unstamped setpoints, released): ``inf``.
        """
        if (self.lockstep_hold_s is None or self.stamp_t is None or self._gate_released
                or not self.armed or self.behaviour is not Behaviour.EXTERNAL):
            return math.inf
        return self.stamp_t + self.lockstep_hold_s

    def release_gate(self) -> None:
        """Stop waiting for this vehicle's controller until it sends a newer stamp."""
        self._gate_released = True

    def drain(self) -> list:
        """The queued outgoing messages (the queue is emptied)."""
        out, self.outbox = self.outbox, []
        self.counters.tx_messages += len(out)
        return out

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
        u = self._clamp_u(self._control())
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
            u = self._clamp_u(self._control())
            h_x = (self.steps + 1) * h - self._x_t  # the part of the step not yet integrated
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

    def _after_step(self) -> None:
        if self.in_air:
            self.has_flown = True
            self.ground_since = None
        elif self.armed and self.ground_since is None:
            self.ground_since = self.t
        if self.behaviour is Behaviour.TAKEOFF and self.armed \
                and self.alt_m >= 0.95 * self.takeoff_alt_m:
            self.set_mode(self.flavour.modes.hold)
        if self.behaviour is Behaviour.AUTO and self.plan is not None and self.armed:
            self._fly_plan()
        if self.missions.upload is not None:
            self._send_mission(self.missions.tick(self.t))
        if self.armed and not self.in_air and self.ground_since is not None \
                and self.alt_target_m <= AIR_M and self.behaviour is not Behaviour.TAKEOFF:
            delay = self.flavour.auto_disarm_delay_s(self)
            if delay is not None and self.t - self.ground_since >= delay:
                self.disarm()
                self.statustext("Disarmed: landed" if self.has_flown
                                else "Disarmed: no takeoff after arming", ml.MAV_SEVERITY_INFO)

    # control -----------------------------------------------------------------------------
    def _hold_setpoint(self) -> Setpoint:
        return Setpoint(t=self.t, pos_ne=self.hold_ne, vel_ne=np.zeros(2))

    def _control(self) -> np.ndarray:
        sp = self.target if self.behaviour is Behaviour.EXTERNAL else None
        if self.behaviour is Behaviour.AUTO and self.plan is not None:
            sp = Setpoint(t=self.t, pos_ne=self.plan.target_ne(self.position_ne_m),
                          vel_ne=np.zeros(2))
        if sp is None:
            sp = self._hold_setpoint()
        if sp.u is not None:
            return sp.u
        return self._track(sp)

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

    # actions the flavour calls -----------------------------------------------------------
    def set_mode(self, name: str, takeoff_alt_m: float | None = None, user: bool = True) -> None:
        """Enter mode ``name``; ``user`` when it was asked for (a command, a takeoff or landing,
        the end of a takeoff), not a failsafe's or a disarm's choice."""
        if user:
            self.flavour.user_mode_changed(self, name)
        behaviour = self.flavour.behaviours[name]
        if behaviour is Behaviour.EXTERNAL and self.behaviour is not Behaviour.EXTERNAL:
            self.stamp_t = None  # lockstep waits only for stamps taken in this engagement
        self.mode = name
        self.behaviour = behaviour
        self.hold_ne = self.position_ne_m
        if self.behaviour is Behaviour.TAKEOFF:
            self.takeoff_alt_m = (takeoff_alt_m if takeoff_alt_m is not None
                                  else self.params.get("MIS_TAKEOFF_ALT", 2.5))
        self.cruise_m_s = None
        self.plan = None
        if self.behaviour is Behaviour.AUTO:
            self.plan = self.flavour.plan(self, name)
            if name != self.flavour.rtl_mode:
                self.mission_complete = False
                self.outbox.append(self._msg_mission_current())

    def failsafe(self, mode: str, text: str) -> None:
        self.counters.failsafes += 1
        self.failsafe_t = self.t
        self.set_mode(mode, user=False)
        self.statustext(text, ml.MAV_SEVERITY_WARNING, key="failsafe", min_interval=0.0)

    def stop_here(self, text: str) -> None:
        self.counters.failsafes += 1
        self.failsafe_t = self.t
        self.target = Setpoint(t=self.t, pos_ne=self.position_ne_m, vel_ne=np.zeros(2),
                               alt_m=self.alt_target_m)
        self.statustext(text, ml.MAV_SEVERITY_INFO, key="failsafe", min_interval=0.0)

    def guided_takeoff(self, alt_m: float) -> None:
        self.target = Setpoint(t=self.t, pos_ne=self.position_ne_m, vel_ne=np.zeros(2),
                               alt_m=float(alt_m))

    def guided_position(self, pos_ne: np.ndarray, alt_m: float) -> None:
        """A position target of the external mode (ArduPilot GUIDED), as a setpoint."""
        self.target = Setpoint(t=self.t, pos_ne=np.asarray(pos_ne, dtype=float),
                               vel_ne=np.zeros(2), alt_m=float(alt_m))
        self.last_setpoint_t = self.t

    def to_ne(self, lat_deg: float, lon_deg: float) -> np.ndarray:
        """Mission-frame north/east of a geodetic point."""
        n, e, _ = self.plane.to_ned(lat_deg, lon_deg)
        return np.array([n, e], dtype=float)

    def mission_start_seq(self) -> int:
        """Where an AUTO mission starts: the current item, or 0 after a finished mission."""
        n = self.missions.count(MISSION)
        return 0 if self.mission_complete or self.mission_seq >= n else self.mission_seq

    def _home_item(self) -> MissionItem:
        # AP_Mission's item 0: home, absolute altitude
        return MissionItem(0, ml.MAV_FRAME_GLOBAL_INT, ml.MAV_CMD_NAV_WAYPOINT,
                           x=int(round(self.home.lat_deg * 1e7)),
                           y=int(round(self.home.lon_deg * 1e7)), z=float(self.home.alt_m))

    def _plan_lands(self) -> bool:
        return (self.behaviour is Behaviour.AUTO and self.plan is not None
                and (leg := self.plan.leg) is not None and leg.land)

    def _fly_plan(self) -> None:
        """One step of the plan: report items reached and the current item, hand over to
        the flavour at an RTL item, hold where the plan ends."""
        plan = self.plan
        for event, value in plan.step(self.t, self.position_ne_m, self.alt_m, not self.in_air):
            if event == "speed":
                self.cruise_m_s = value
            elif event == "current" and plan.name != self.flavour.rtl_mode:
                self.mission_seq = value
                self.outbox.append(self._msg_mission_current())
            elif event == "reached" and plan.name != self.flavour.rtl_mode:
                self.mission_reached.append((self.t, value))
                self.outbox.append(ml.MAVLink_mission_item_reached_message(value))
            elif event == "rtl":
                self.flavour.mission_rtl(self)
                return
            elif event == "done" and plan.name != self.flavour.rtl_mode:
                self.mission_complete = True
                self.outbox.append(self._msg_mission_current())
        if plan.done:
            self.hold_ne = plan.target_ne(self.position_ne_m)

    def _send_mission(self, replies: list) -> None:
        self.outbox.extend(replies)
        for text in self.missions.texts:
            self.statustext(text, ml.MAV_SEVERITY_CRITICAL, key="mission")

    def arm(self) -> None:
        self.armed = True
        self.has_flown = False
        self.ground_since = self.t
        self.hold_ne = self.position_ne_m

    def disarm(self) -> None:
        self.armed = False
        self.alt_target_m = 0.0
        mode = self.flavour.mode_after_disarm(self)
        if mode is not None and mode != self.mode:
            self.set_mode(mode, user=False)

    def set_stream(self, msg_id: int, interval_s: float) -> None:
        """Stream ``msg_id`` every ``interval_s`` simulated seconds (0: stop)."""
        if interval_s > 0:
            interval = self.streams[msg_id] = max(float(interval_s), self.dt)
            # a whole number of physics steps: on multiples of the interval (a 50 Hz stream
            # falls on a 50 Hz controller's tick times)
            self._next_due[msg_id] = (self._on_grid(math.ceil(self.t / interval - 1e-6) * interval)
                                      if self._whole_steps(interval) else self.t)
        else:
            self.streams.pop(msg_id, None)
            self._next_due.pop(msg_id, None)
        self._earliest_due = min(self._next_due.values(), default=math.inf)

    def statustext(self, text: str, severity: int = ml.MAV_SEVERITY_INFO, key: str | None = None,
                   min_interval: float = _STATUSTEXT_MIN_INTERVAL_S) -> None:
        """Queue a STATUSTEXT; with ``key``, at most one per ``min_interval`` s of that key."""
        if key is not None:
            last = self._last_text_t.get(key)
            if last is not None and self.t - last < min_interval:
                self.counters.statustexts_suppressed += 1
                return
            self._last_text_t[key] = self.t
        self.counters.statustexts += 1
        self.outbox.append(ml.MAVLink_statustext_message(
            severity, text.encode("ascii", "replace")[:50]))

    # incoming ----------------------------------------------------------------------------
    def handle(self, msg) -> None:
        """Act on one decoded message and queue the replies."""
        self.counters.rx_messages += 1
        handler = self._HANDLERS.get(msg.get_msgId())
        if handler is None:
            self.counters.rx_ignored += 1
            return
        target_system = getattr(msg, "target_system", 0)
        target_component = getattr(msg, "target_component", 0)
        if target_system not in (0, self.system_id) or target_component not in (0, 1):
            self.counters.rx_other_target += 1
            return
        try:
            handler(self, msg)
        except (ValueError, OverflowError, TypeError):
            # A value the handlers did not foresee (e.g. an absurd float in an int field).
            self.counters.rx_invalid += 1

    def _on_command_long(self, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7)
        self._cmd_frame = None
        self._command(msg.command, params, msg)

    def _on_command_int(self, msg) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                  msg.z)
        self._cmd_frame = msg.frame
        self._command(msg.command, params, msg)

    def _command(self, command: int, params: tuple, msg) -> None:
        self.counters.commands += 1
        self._after_ack: list = []
        handler = self._COMMANDS.get(command)
        if handler is None:
            result, text = _UNSUPPORTED, None
        else:
            result, text = handler(self, tuple(float(p) for p in params))
        if result == _UNSUPPORTED:
            self.counters.commands_unsupported += 1
        elif result != _ACK:
            self.counters.commands_denied += 1
        self.outbox.append(ml.MAVLink_command_ack_message(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if text:
            self.statustext(text, ml.MAV_SEVERITY_CRITICAL if result != _ACK
                            else ml.MAV_SEVERITY_INFO)
        self.outbox.extend(self._after_ack)

    def _on_set_mode(self, msg) -> None:
        self.counters.commands += 1
        if not msg.base_mode & 1:
            result, text = _DENIED, "Mode denied: custom mode flag not set"
        else:
            result, text = self._enter_mode(int(msg.custom_mode))
        if result != _ACK:
            self.counters.commands_denied += 1
        self.outbox.append(ml.MAVLink_command_ack_message(
            ml.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if text:
            self.statustext(text, ml.MAV_SEVERITY_CRITICAL)

    def _enter_mode(self, custom_mode: int) -> tuple[int, str | None]:
        name = self.flavour.modes.name_of(custom_mode)
        if name is None:
            return _DENIED, f"Mode denied: unknown mode {custom_mode:#x}"
        if name == self.mode:
            return _ACK, None
        if name not in self.flavour.behaviours:
            return _DENIED, f"Mode denied: {name} not simulated"
        why = self.flavour.mode_refusal(self, name)
        if why is not None:
            return _DENIED, why
        self.set_mode(name)
        return _ACK, None

    def _on_position_target(self, msg) -> None:
        if msg.coordinate_frame != ml.MAV_FRAME_LOCAL_NED:
            return self._reject_setpoint(f"Setpoint refused: frame {msg.coordinate_frame} "
                                         f"(use LOCAL_NED)", "frame")
        pt, refusal, hold = self.flavour.position_target(position_target_fields(msg))
        if pt is None:
            if hold and self.flavour.accepts_setpoints(self):
                self.counters.setpoints_held += 1
                self.target = Setpoint(t=self.t, pos_ne=self.position_ne_m, vel_ne=np.zeros(2),
                                       alt_m=self.alt_m)
            return self._reject_setpoint(f"Setpoint type_mask {msg.type_mask}: {refusal}", "mask")
        if not all(math.isfinite(v) for v in pt.used_values()):
            return self._reject_setpoint("Setpoint refused: non-finite value", "nan")
        lim = self.profile.limits
        clamped = False
        vel = acc = pos = None
        if pt.vel_ne is not None:
            vel, c = _clip_norm_flag(np.array(pt.vel_ne), lim.speed_m_s)
            clamped |= c
        if pt.acc_ne is not None:
            acc, c = _clip_norm_flag(np.array(pt.acc_ne), lim.accel_m_s2)
            clamped |= c
        climb = None
        alt = None
        if pt.pos_d is not None:
            alt = -pt.pos_d
        elif pt.vel_d is not None:
            climb = -pt.vel_d
            if abs(climb) > lim.climb_m_s:
                climb = math.copysign(lim.climb_m_s, climb)
                clamped = True
        u = None
        if pt.pos_ne is not None:
            pos = np.array(pt.pos_ne) + self.home_ne
        elif self.profile.input == "velocity" and vel is not None:
            u = vel
        elif self.profile.input == "acceleration" and acc is not None:
            u = acc
        elif vel is None and acc is None:
            pos = self.position_ne_m
        sp = Setpoint(t=self.t, pos_ne=pos, vel_ne=vel, acc_ne=acc, u=u, alt_m=alt,
                      climb_m_s=climb, yaw_rad=pt.yaw_rad,
                      times_out=pt.pos_ne is None and (vel is not None or acc is not None))
        self._take_setpoint(sp, clamped, msg.time_boot_ms)

    def _on_position_target_global(self, msg) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT, read as the LOCAL_NED target at the same point
        (ArduCopter ``handle_message_set_position_target_global_int``, PX4
        ``MavlinkReceiver::handle_message_set_position_target_global_int``): lat/lon in
        degrees x 1e7; ``alt`` AMSL (GLOBAL_INT) or above home (RELATIVE_ALT_INT, and
        TERRAIN_ALT_INT over the stub's flat ground); velocities NED as in LOCAL_NED."""
        frames = {ml.MAV_FRAME_GLOBAL_INT: self.home.alt_m,
                  ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: 0.0,
                  ml.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: 0.0}
        if msg.coordinate_frame not in frames:
            return self._reject_setpoint(f"Setpoint refused: frame {msg.coordinate_frame} "
                                         f"(use GLOBAL_INT or GLOBAL_RELATIVE_ALT_INT)", "frame")
        lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return self._reject_setpoint("Setpoint refused: latitude/longitude out of range",
                                         "nan")
        north, east = self.to_ne(lat, lon) - self.home_ne
        local = ml.MAVLink_set_position_target_local_ned_message(
            msg.time_boot_ms, msg.target_system, msg.target_component, ml.MAV_FRAME_LOCAL_NED,
            msg.type_mask, float(north), float(east), -(msg.alt - frames[msg.coordinate_frame]),
            msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate)
        self._on_position_target(local)

    def _on_attitude_target(self, msg) -> None:
        if msg.type_mask & AttitudeTargetMask.ATTITUDE_IGNORE:
            return self._reject_setpoint("Setpoint refused: rate-only attitude", "rates")
        try:
            tilt = np.array(tilt_from_quaternion(msg.q))
            _, _, yaw = euler_from_quaternion(msg.q)
        except ValueError:
            return self._reject_setpoint("Setpoint refused: non-finite quaternion", "nan")
        lim = self.profile.limits.tilt_rad
        clamped = bool(np.any(np.abs(tilt) > lim))
        tilt = np.clip(tilt, -lim, lim)
        if self.profile.input == "attitude":
            sp = Setpoint(t=self.t, u=tilt, yaw_rad=yaw, times_out=True)
        else:
            sp = Setpoint(t=self.t, acc_ne=GRAVITY_M_S2 * np.tan(tilt), yaw_rad=yaw,
                          times_out=True)
        self._take_setpoint(sp, clamped, msg.time_boot_ms)

    def _reject_setpoint(self, text: str, key: str) -> None:
        self.counters.setpoints_rejected += 1
        self.counters.rx_invalid += 1
        self.statustext(text, ml.MAV_SEVERITY_WARNING, key="sp-" + key)

    def _take_setpoint(self, sp: Setpoint, clamped: bool, time_boot_ms: int = 0) -> None:
        if not self.flavour.accepts_setpoints(self):
            self.counters.setpoints_ignored += 1
            return
        stamp = time_boot_ms * 1e-3
        if time_boot_ms > 0 and abs(stamp - self.t) <= STAMP_WINDOW_S \
                and self.behaviour is Behaviour.EXTERNAL:
            hold = self.lockstep_hold_s
            if hold is not None and self.stamp_t is not None and stamp < self.stamp_t:
                # older than a command already taken (reordered on the way): not applied
                self.counters.setpoints_stale += 1
                return
            # a stamp whose interval is already over (a late controller) is applied but
            # holds nothing
            if hold is None or stamp + hold >= self.t - 1e-9:
                if self.stamp_t is None or stamp > self.stamp_t:
                    self._gate_released = False
                self.stamp_t = stamp
        if clamped:
            self.counters.setpoints_clamped += 1
            self.statustext(f"Setpoint clamped to limits "
                            f"({self.counters.setpoints_clamped} so far)",
                            ml.MAV_SEVERITY_WARNING, key="clamp")
        self.counters.setpoints += 1
        self.last_setpoint_t = self.t
        previous = self.target
        if sp.climb_m_s is not None and (previous is None or previous.climb_m_s is None):
            self.alt_target_m = self.alt_m
        if sp.yaw_rad is not None:
            self.yaw_rad = sp.yaw_rad
        self.target = sp

    def _on_param_request_list(self, msg) -> None:
        for i in range(len(self.params)):
            self.outbox.append(self._param_value(i))

    def _on_param_request_read(self, msg) -> None:
        names = list(self.params)
        if 0 <= msg.param_index < len(names):
            self.outbox.append(self._param_value(msg.param_index))
        elif msg.param_id in self.params:
            self.outbox.append(self._param_value(names.index(msg.param_id)))
        else:
            self.counters.rx_invalid += 1

    def _on_param_set(self, msg) -> None:
        spec = self._param_specs.get(msg.param_id)
        if spec is None:
            self.counters.rx_invalid += 1
            self.statustext(f"Parameter {msg.param_id[:16]} unknown", ml.MAV_SEVERITY_WARNING,
                            key="param")
            return
        try:
            value = float(param_from_wire(msg.param_value, spec.param_type,
                                          self.flavour.param_bytewise))
            why = spec.check(value)
        except (ValueError, OverflowError):
            why = f"{spec.name}: not a number"
        if why is None:
            self.params[spec.name] = value
        else:
            self.counters.rx_invalid += 1
            self.statustext(f"Parameter refused: {why}", ml.MAV_SEVERITY_WARNING)
        self.outbox.append(self._param_value(list(self.params).index(spec.name)))

    def _param_value(self, index: int):
        name = list(self.params)[index]
        spec = self._param_specs[name]
        wire = param_to_wire(self.params[name], spec.param_type, self.flavour.param_bytewise)
        return ml.MAVLink_param_value_message(name.encode("ascii"), wire, spec.param_type,
                                              len(self.params), index)

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            now = max(self.t, self._t_clock)
            self.outbox.append(ml.MAVLink_timesync_message(int(now * 1e9), msg.ts1))

    def _on_request_data_stream(self, msg) -> None:
        if not self.flavour.request_data_stream(self, msg.req_stream_id,
                                                float(msg.req_message_rate), bool(msg.start_stop)):
            self.counters.rx_ignored += 1

    # mission protocol (sim_stub.mission) ------------------------------------------------
    def _on_mission_request_list(self, msg) -> None:
        self._send_mission(self.missions.on_request_list(msg, self.t))

    def _on_mission_count(self, msg) -> None:
        self._send_mission(self.missions.on_count(msg, self.t))
        self._mission_changed()

    def _on_mission_item_int(self, msg) -> None:
        self._send_mission(self.missions.on_item(msg, self.t))
        self._mission_changed()

    def _on_mission_request_int(self, msg) -> None:
        self._send_mission(self.missions.on_request_int(msg, self.t))

    def _on_mission_clear_all(self, msg) -> None:
        self._send_mission(self.missions.on_clear_all(msg, self.t))
        self._mission_changed()

    def _on_mission_ack(self, msg) -> None:
        pass  # the end of a download; nothing is pending on the vehicle's side

    def _on_mission_set_current(self, msg) -> None:
        self._set_mission_current(msg.seq)

    def _set_mission_current(self, seq: int) -> bool:
        """PX4 ``handle_mission_set_current`` / ArduPilot ``handle_mission_set_current``:
        a stored seq becomes current (in AUTO the vehicle flies on from it)."""
        if not 0 <= seq < self.missions.count(MISSION):
            self.statustext("WPM: WP CURR CMD: Not in list", ml.MAV_SEVERITY_CRITICAL,
                            key="mission")
            return False
        self.mission_seq = int(seq)
        self.mission_complete = False
        if self.behaviour is Behaviour.AUTO and self.mode != self.flavour.rtl_mode:
            self.plan = self.flavour.plan(self, self.mode)
        self.outbox.append(self._msg_mission_current())
        return True

    def _mission_changed(self) -> None:
        version = self.missions.version[MISSION]
        if version != self._mission_version:
            self._mission_version = version
            self.mission_seq = 0
            self.mission_complete = False

    def _on_heartbeat(self, msg) -> None:
        pass

    def _on_file_transfer_protocol(self, msg) -> None:
        # No files: NAK (or ACK where nothing can fail), see sim_stub.mavlink_extras.ftp_reply
        self.outbox.append(ml.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), ftp_reply(msg.payload)))

    _HANDLERS = {
        ml.MAVLINK_MSG_ID_HEARTBEAT: _on_heartbeat,
        ml.MAVLINK_MSG_ID_COMMAND_LONG: _on_command_long,
        ml.MAVLINK_MSG_ID_COMMAND_INT: _on_command_int,
        ml.MAVLINK_MSG_ID_SET_MODE: _on_set_mode,
        ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: _on_position_target,
        ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: _on_position_target_global,
        ml.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: _on_attitude_target,
        ml.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: _on_param_request_list,
        ml.MAVLINK_MSG_ID_PARAM_REQUEST_READ: _on_param_request_read,
        ml.MAVLINK_MSG_ID_PARAM_SET: _on_param_set,
        ml.MAVLINK_MSG_ID_TIMESYNC: _on_timesync,
        ml.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: _on_request_data_stream,
        ml.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: _on_mission_request_list,
        ml.MAVLINK_MSG_ID_MISSION_COUNT: _on_mission_count,
        ml.MAVLINK_MSG_ID_MISSION_ITEM_INT: _on_mission_item_int,
        ml.MAVLINK_MSG_ID_MISSION_REQUEST_INT: _on_mission_request_int,
        ml.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: _on_mission_clear_all,
        ml.MAVLINK_MSG_ID_MISSION_ACK: _on_mission_ack,
        ml.MAVLINK_MSG_ID_MISSION_SET_CURRENT: _on_mission_set_current,
        ml.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: _on_file_transfer_protocol,
    }

    # commands ----------------------------------------------------------------------------
    def _cmd_arm_disarm(self, p):
        force = p[1] == FORCE_MAGIC
        if p[0] == 1.0:
            if self.armed:
                return _ACK, None
            why = None if force else self.flavour.arm_refusal(self)
            if why is not None:
                return _DENIED, why
            self.arm()
            return _ACK, None
        if p[0] == 0.0:
            if not self.armed:
                return _ACK, None
            why = None if force else self.flavour.disarm_refusal(self)
            if why is not None:
                return _DENIED, why
            self.disarm()
            return _ACK, None
        return _DENIED, "Arm denied: param1 must be 0 or 1"

    def _cmd_set_mode(self, p):
        custom = self.flavour.mode_from_command(p[0], p[1], p[2])
        if custom is None:
            return _DENIED, "Mode change denied: malformed DO_SET_MODE"
        return self._enter_mode(custom)

    def _cmd_takeoff(self, p):
        why = self.flavour.takeoff(self, p)
        return (_DENIED, why) if why else (_ACK, None)

    def _cmd_land(self, p):
        why = self.flavour.land(self)
        return (_DENIED, why) if why else (_ACK, None)

    def _cmd_set_message_interval(self, p):
        mid, interval_us = p[0], p[1]
        if not (math.isfinite(mid) and math.isfinite(interval_us)):
            return _FAILED, None
        # interval < 0 stops, 0 restores the default, > 0 sets: each autopilot's own rules
        return self.flavour.set_message_interval(self, int(round(mid)), interval_us), None

    def _cmd_get_message_interval(self, p):
        if not math.isfinite(p[0]):
            return _DENIED, None
        mid = int(p[0])
        interval = self.streams.get(mid)
        us = -1 if interval is None else int(round(interval * 1e6))
        self._after_ack.append(ml.MAVLink_message_interval_message(mid, us))
        return _ACK, None

    def _cmd_request_message(self, p):
        if not math.isfinite(p[0]):
            return self.flavour.request_unknown_result, None
        mid = int(round(p[0]))
        if mid == MAVLINK_MSG_ID_PROTOCOL_VERSION and self.flavour.answers_protocol_version:
            return self._cmd_request_protocol_version(p)
        build = self._BUILDERS.get(mid)
        if build is None or (mid not in self.flavour.streamable and mid in _STREAMED_ONLY):
            return self.flavour.request_unknown_result, None
        self._after_ack.append(build(self))
        return _ACK, None

    def _cmd_request_protocol_version(self, p):
        """PX4 ``Mavlink::send_protocol_version`` (``src/modules/mavlink/mavlink_main.cpp``):
        version = protocol in use x 100 (MAVLink 2 here), min 100, max 200, sent as MAVLink 2.
        ArduPilot has no PROTOCOL_VERSION (see ``_ArduPilotFlavour.request_unknown_result``)."""
        if not self.flavour.answers_protocol_version:
            return _UNSUPPORTED, None
        self._after_ack.append(ProtocolVersionMessage(200, 100, 200))
        return _ACK, None

    def _cmd_autopilot_capabilities(self, p):
        self._after_ack.append(self._msg_autopilot_version())
        return _ACK, None

    def _cmd_get_home(self, p):
        self._after_ack.append(self._msg_home_position())
        return _ACK, None

    def _cmd_return_to_launch(self, p):
        """PX4 Commander (VEHICLE_CMD_NAV_RETURN_TO_LAUNCH: AUTO.RTL, TEMPORARILY_REJECTED
        when it cannot); ArduCopter ``GCS_MAVLINK_Copter`` (``set_mode(RTL)``, FAILED)."""
        mode = self.flavour.rtl_mode
        if mode is None:
            return _UNSUPPORTED, None
        result, text = self._enter_mode(self.flavour.modes.custom_mode(mode))
        if result == _ACK:
            return _ACK, None
        return self.flavour.mode_rejected_result, text

    def _cmd_reposition(self, p):
        return self.flavour.reposition(self, p, self._cmd_frame)

    def _cmd_change_speed(self, p):
        return self.flavour.change_speed(self, p)

    def _cmd_set_mission_current(self, p):
        if not math.isfinite(p[0]):
            return _DENIED, None
        return (_ACK, None) if self._set_mission_current(int(p[0])) else (_DENIED, None)

    _COMMANDS = {
        ml.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        ml.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        ml.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        ml.MAV_CMD_NAV_LAND: _cmd_land,
        ml.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        ml.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        ml.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_autopilot_capabilities,
        ml.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
        ml.MAV_CMD_REQUEST_PROTOCOL_VERSION: _cmd_request_protocol_version,
        ml.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_return_to_launch,
        ml.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        ml.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        ml.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
    }

    # telemetry ---------------------------------------------------------------------------
    def _emit_due(self) -> None:
        t = self.t + 1e-9
        if t < self._earliest_due:
            return
        for mid, due in self._next_due.items():
            if due <= t:
                interval = self.streams[mid]
                nxt = due + interval
                if self._whole_steps(interval):
                    nxt = self._on_grid(nxt)  # no drift over hours of additions
                self._next_due[mid] = nxt if nxt > self.t - interval else self.t + interval
                self.outbox.append(self._BUILDERS[mid](self))
        self._earliest_due = min(self._next_due.values())

    def _whole_steps(self, interval: float) -> bool:
        k = interval / self.dt
        return abs(k - round(k)) < 1e-6

    def _on_grid(self, t: float) -> float:
        return round(t / self.dt) * self.dt

    def _time_boot_ms(self) -> int:
        return int(round(self.t * 1000)) & 0xFFFFFFFF

    def _msg_heartbeat(self):
        if self.booting:
            status = ml.MAV_STATE_BOOT
        else:
            status = ml.MAV_STATE_ACTIVE if self.armed else ml.MAV_STATE_STANDBY
        return ml.MAVLink_heartbeat_message(
            self.flavour.mav_type(), self.flavour.autopilot_type, self.flavour.base_mode(self),
            self.flavour.modes.custom_mode(self.mode), status, 3)

    def _msg_sys_status(self):
        sensors = (ml.MAV_SYS_STATUS_SENSOR_3D_GYRO | ml.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | ml.MAV_SYS_STATUS_SENSOR_3D_MAG | ml.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | ml.MAV_SYS_STATUS_SENSOR_GPS | ml.MAV_SYS_STATUS_AHRS
                   | ml.MAV_SYS_STATUS_PREARM_CHECK)
        health = sensors & ~ml.MAV_SYS_STATUS_PREARM_CHECK if self.booting else sensors
        present, enabled, healthy = self.flavour.sys_status_flags(self)
        return ml.MAVLink_sys_status_message(sensors | present, sensors | enabled,
                                             health | healthy, 0, 16000, -1, 100,
                                             0, 0, 0, 0, 0, 0)

    def _msg_gps_raw_int(self):
        """GPS_RAW_INT of a receiver with a 3D fix at the vehicle's position (no noise): the
        fields as PX4's ``src/modules/mavlink/streams/GPS_RAW_INT.hpp`` and ArduPilot's
        ``AP_GPS::send_mavlink_gps_raw`` fill them (eph/epv = HDOP/VDOP x 100, vel cm/s,
        cog cdeg, alt and alt_ellipsoid mm AMSL, accuracies mm)."""
        g = self.flavour.gps
        lat, lon = self._geodetic(*self.position_ne_m)
        v = self.velocity_ne_m_s
        speed = float(np.hypot(v[0], v[1]))
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000 if speed > 0 else 0
        alt_mm = int(round((self.plane.origin.alt_m + self.alt_m) * 1000))
        return ml.MAVLink_gps_raw_int_message(
            int(round(self.t * 1e6)), ml.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
            int(round(lon * 1e7)), alt_mm, int(round(g.hdop * 100)), int(round(g.vdop * 100)),
            min(int(round(speed * 100)), 65534), cog, g.satellites, alt_mm,
            int(round(g.h_acc_m * 1000)), int(round(g.v_acc_m * 1000)),
            int(round(g.vel_acc_m_s * 1000)), 0, 0)

    def _landed_state(self) -> int:
        if not self.in_air:
            if self.armed and self.behaviour is Behaviour.TAKEOFF:
                return ml.MAV_LANDED_STATE_TAKEOFF
            return ml.MAV_LANDED_STATE_ON_GROUND
        if self.behaviour is Behaviour.LAND or self._plan_lands():
            return ml.MAV_LANDED_STATE_LANDING
        if self.behaviour is Behaviour.TAKEOFF:
            return ml.MAV_LANDED_STATE_TAKEOFF
        return ml.MAV_LANDED_STATE_IN_AIR

    def _msg_extended_sys_state(self):
        return ml.MAVLink_extended_sys_state_message(ml.MAV_VTOL_STATE_UNDEFINED,
                                                     self._landed_state())

    def _msg_local_position_ned(self):
        p = self.local_position_ne_m
        v = self.velocity_ne_m_s
        return ml.MAVLink_local_position_ned_message(
            self._time_boot_ms(), float(p[0]), float(p[1]), -self.alt_m,
            float(v[0]), float(v[1]), -self.alt_rate_m_s)

    def _msg_global_position_int(self):
        p = self.position_ne_m
        v = self.velocity_ne_m_s
        lat, lon = self._geodetic(p[0], p[1])
        alt = self.plane.origin.alt_m + self.alt_m
        hdg = int(round(math.degrees(self.yaw_rad) * 100)) % 36000
        return ml.MAVLink_global_position_int_message(
            self._time_boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), int(round(self.alt_m * 1000)),
            _i16(v[0] * 100), _i16(v[1] * 100), _i16(-self.alt_rate_m_s * 100), hdg)

    def _geodetic(self, north_m: float, east_m: float) -> tuple[float, float]:
        # LocalTangentPlane.to_geodetic on scalars, without numpy (it runs at every report)
        o = self.plane.origin
        lon = o.lon_deg + float(east_m) * self._deg_per_m[1]
        return o.lat_deg + float(north_m) * self._deg_per_m[0], (lon + 180.0) % 360.0 - 180.0

    def _tilt(self) -> np.ndarray:
        if not self.moving or self._is_rover:
            return np.zeros(2)
        if self.profile.input == "attitude":
            return self.u
        acc = self._CA @ (self._A @ self.x + self._B @ self.u)
        return np.arctan(acc / GRAVITY_M_S2)

    def _msg_attitude(self):
        tilt_n, tilt_e = self._tilt()
        return ml.MAVLink_attitude_message(self._time_boot_ms(), float(tilt_e), float(-tilt_n),
                                           _wrap_pi(self.yaw_rad), 0.0, 0.0, 0.0)

    def _msg_mission_current(self):
        return telemetry.mission_current(self)

    def _msg_home_position(self):
        return ml.MAVLink_home_position_message(
            int(round(self.home.lat_deg * 1e7)), int(round(self.home.lon_deg * 1e7)),
            int(round(self.home.alt_m * 1000)), 0.0, 0.0, 0.0,
            quaternion_from_euler(0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(self.t * 1e6))

    def _msg_autopilot_version(self):
        vendor = 0x6766 if self.flavour.name == "stub" else 0
        return ml.MAVLink_autopilot_version_message(
            self.flavour.capabilities(), self.flavour.flight_sw_version, 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, vendor, 0, 0x67666D6176000000 + self.system_id)

    _BUILDERS = {
        ml.MAVLINK_MSG_ID_HEARTBEAT: _msg_heartbeat,
        ml.MAVLINK_MSG_ID_SYS_STATUS: _msg_sys_status,
        ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _msg_extended_sys_state,
        ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _msg_local_position_ned,
        ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _msg_global_position_int,
        ml.MAVLINK_MSG_ID_ATTITUDE: _msg_attitude,
        ml.MAVLINK_MSG_ID_HOME_POSITION: _msg_home_position,
        ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _msg_autopilot_version,
        ml.MAVLINK_MSG_ID_GPS_RAW_INT: _msg_gps_raw_int,
        ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: telemetry.attitude_quaternion,
        ml.MAVLINK_MSG_ID_ALTITUDE: telemetry.altitude,
        ml.MAVLINK_MSG_ID_VFR_HUD: telemetry.vfr_hud,
        ml.MAVLINK_MSG_ID_BATTERY_STATUS: telemetry.battery_status,
        ml.MAVLINK_MSG_ID_SYSTEM_TIME: telemetry.system_time,
        ml.MAVLINK_MSG_ID_ODOMETRY: telemetry.odometry,
        ml.MAVLINK_MSG_ID_MISSION_CURRENT: telemetry.mission_current,
    }


def _clip_norm_flag(v: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    n = float(np.hypot(v[0], v[1]))
    return (v * (limit / n), True) if n > limit else (v, False)


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
