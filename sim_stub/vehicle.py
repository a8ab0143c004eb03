"""The stub vehicle as a pure state machine: MAVLink messages in, MAVLink messages out.

No sockets, no clock, no asyncio. :meth:`StubVehicle.handle` takes one decoded message
(pymavlink objects are plain data here) and queues the replies; :meth:`StubVehicle.advance`
moves simulated time on in fixed physics steps and queues the telemetry that falls due;
:meth:`StubVehicle.drain` hands the queued messages to whoever sends them.

Where each part lives: the physics (model, exact integration, altitude) in
:mod:`sim_stub.physics`; the MAVLink protocol (every message and command handler, setpoint
parsing) in :mod:`sim_stub.protocol`; the telemetry streams and message builders in
:mod:`sim_stub.telemetry`; the autopilot's rules in :mod:`sim_stub.flavours` (one class per
autopilot) and here (modes, arming, which setpoint flies, failsafes, missions flown, auto
disarm). :class:`StubVehicle` joins them and holds the state.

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

from gfmav.errors import ConfigError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.vehicle import VehicleProfile
from sim_stub.flavours import Behaviour, Flavour, flavour_for
from sim_stub.mission import MISSION, MissionItem, MissionServer
from sim_stub.navigator import Plan
from sim_stub.physics import Setpoint, VehiclePhysics
from sim_stub.protocol import MavlinkProtocol
from sim_stub.telemetry import TelemetryStreams

__all__ = ["StubVehicle", "Counters", "Setpoint", "DEFAULT_ORIGIN", "AIR_M"]

DEFAULT_ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich), used when neither mission nor CLI gives an origin."""
AIR_M = 0.1
"""Above this altitude a multirotor is in the air, m."""

_STATUSTEXT_MIN_INTERVAL_S = 2.0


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


class StubVehicle(VehiclePhysics, MavlinkProtocol, TelemetryStreams):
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
        self._made_with = dict(system_id=system_id, origin=origin, x0=x0, flavour=flavour,
                               boot_delay_s=boot_delay_s, telemetry_rate_hz=telemetry_rate_hz,
                               physics_rate_hz=physics_rate_hz, name=name)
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
        self._caps_from_profile()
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

    def rebooted(self) -> StubVehicle:
        """The vehicle as it boots again after a power cycle: made as this one was (on the
        ground at its home, disarmed, in the initial mode, default parameters, no mission,
        its clock from 0), keeping nothing but its identity."""
        return StubVehicle(self.profile, **self._made_with)

    def start_at(self, t: float) -> None:
        """Power on at time ``t`` of a simulation that has been running (a vehicle booted under
        a lockstep simulator takes its time from it): its clock starts at the last physics
        step at or before ``t``, as if it had counted every step since 0, it is armable
        ``boot_delay_s`` later, and its streams are due from then. Only before anything
        else has happened to it (a vehicle just made or :meth:`rebooted`)."""
        if self.steps or self.armed:
            raise RuntimeError(f"{self.name!r}: start_at on a vehicle that has already run")
        self.steps = int(math.floor(t / self.dt + 1e-6))
        self.t = self._x_t = self._t_requested = self._t_clock = self.steps * self.dt
        self.boot_delay_s += self.t
        for mid in list(self._next_due):
            self._next_due[mid] = self.t
        self._earliest_due = self.t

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

    def _caps_from_profile(self) -> None:
        """The autopilot's speed and tilt caps raised to what the profile flies: the stub
        flies its profile's model as it is (the paper's leaders at 80 m/s, followers at up to
        1000 m/s²), so it says so to an agent that reads them (gfmav.runtime.vehicle_params);
        a real vehicle's defaults are the ParamSpecs'."""
        from gfmav.runtime.vehicle_params import needed_tilt_deg

        lim = self.profile.limits
        tilt = needed_tilt_deg(self.profile)
        caps = {"MPC_XY_VEL_MAX": lim.speed_m_s, "WPNAV_SPEED": lim.speed_m_s * 100.0,
                "MPC_TILTMAX_AIR": tilt, "ATC_ANGLE_MAX": tilt}
        for name, need in caps.items():
            if name in self.params and need is not None and need > self.params[name]:
                self.params[name] = float(need)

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

    # actions the flavour calls -----------------------------------------------------------
    def set_mode(self, name: str, takeoff_alt_m: float | None = None, user: bool = True) -> None:
        """Enter mode ``name``; ``user`` when it was asked for (a command, a takeoff or landing,
        the end of a takeoff), not a failsafe's or a disarm's choice."""
        if user:
            self.flavour.user_mode_changed(self, name)
        behaviour = self.flavour.behaviours[name]
        if behaviour is Behaviour.EXTERNAL and self.behaviour is not Behaviour.EXTERNAL:
            self.stamp_t = None  # lockstep waits only for stamps taken in this engagement
            if self.flavour.external_entry_forgets_target:
                self.target = None  # holds where it is until a new target comes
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
        if not self.in_air:
            # touched down (within AIR_M): on the ground from the disarm on, not from the next
            # step (a client that saw the disarm between two steps read 0.096 m)
            self.alt_m = 0.0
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

