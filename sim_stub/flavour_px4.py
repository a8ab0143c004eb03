"""The PX4 rules of the stub: :class:`Px4Flavour` (PX4 v1.14-like, multirotor and rover) and
:class:`StubFlavour` (the ``stub`` autopilot: the same rules, its own vendor id).

May import :mod:`gfmav.mavlink`, :mod:`sim_stub.flavour_base` (the shared machinery),
:mod:`sim_stub.modes` and :mod:`sim_stub.navigator`; :mod:`sim_stub.vehicle` only under
``TYPE_CHECKING``. Not :mod:`sim_stub.flavour_ardupilot` (the flavours are independent of
each other) nor :mod:`sim_stub.flavours` (which imports this module).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MULTIROTOR, PX4_ROVER, px4_custom_mode
from sim_stub.flavour_base import (
    _INT32,
    _REAL32,
    _RESULT_ACCEPTED,
    _RESULT_DENIED,
    _RESULT_FAILED,
    _RESULT_TEMPORARILY_REJECTED,
    _RESULT_UNSUPPORTED,
    PX4_PORTS,
    Flavour,
    GpsReport,
    ParamSpec,
    _reposition_target,
)
from sim_stub.modes import Behaviour
from sim_stub.navigator import Plan, mission_legs, px4_rtl_legs

if TYPE_CHECKING:
    from sim_stub.vehicle import StubVehicle

__all__ = ["Px4Flavour", "StubFlavour"]


class Px4Flavour(Flavour):
    """PX4 v1.14-like (multirotor and rover).

    - Boots in POSCTL. Arming in POSCTL, AUTO.LOITER, AUTO.TAKEOFF or OFFBOARD (with an
      offboard signal); a multirotor disarms itself when not taken off within
      COM_DISARM_PRFLT (10 s) and COM_DISARM_LAND (2 s) after touching down.
    - OFFBOARD (entering it, or arming in it) needs an offboard signal: a setpoint received
      less than COM_OF_LOSS_T (1 s) ago, as PX4's
      ``src/modules/commander/HealthAndArmingChecks/checks/offboardCheck.cpp`` decides
      ``offboard_control_signal_lost`` (``now < offboard_control_mode.timestamp +
      COM_OF_LOSS_T``; the mavlink receiver publishes ``offboard_control_mode`` for every
      setpoint, in any mode). One setpoint then ``offboard.start()`` (MAVSDK's examples) is
      accepted. Armed in OFFBOARD, no setpoint for COM_OF_LOSS_T switches to the
      COM_OBL_RC_ACT mode (stub default 5 = Hold; 4 = Land, 0 = Position) with a STATUSTEXT.
    - NAV_TAKEOFF: ``param7`` is the AMSL altitude; NaN (MAVSDK) or less than 1 m above
      home means MIS_TAKEOFF_ALT. The vehicle enters AUTO.TAKEOFF and AUTO.LOITER on
      arrival. NAV_LAND enters AUTO.LAND (MPC_LAND_SPEED).
    - On disarming it returns to the last mode asked for that does not prevent arming and is
      not a takeoff (``src/modules/commander/UserModeIntention.cpp``), e.g. AUTO.LOITER after
      takeoff, hold and landing: a second sortie can be armed at once.
    - Streams run from start, at the stub's rates except GPS_RAW_INT, which comes at the rate
      of PX4 SITL's offboard link (``mavlink start ... -m onboard`` in
      ``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``). SET_MESSAGE_INTERVAL as
      ``src/modules/mavlink/mavlink_receiver.cpp``; PROTOCOL_VERSION on request; integer
      parameters are encoded bytewise.
    - Multirotor AUTO modes (:mod:`sim_stub.navigator`): AUTO.RTL (mode or
      NAV_RETURN_TO_LAUNCH) climbs to RTL_RETURN_ALT (cone RTL_CONE_ANG within
      RTL_MIN_DIST), flies home at MPC_XY_CRUISE, descends to RTL_DESCEND_ALT, waits
      RTL_LAND_DELAY, lands and disarms (COM_DISARM_LAND); it prevents arming, so the disarm
      returns to the last armable mode. AUTO.MISSION flies the uploaded mission (refused
      without one). DO_REPOSITION moves AUTO.LOITER's point; DO_CHANGE_SPEED sets the cruise
      speed of AUTO.LOITER/AUTO.*.
    """

    name = "px4"
    autopilot_type = ml.MAV_AUTOPILOT_PX4
    param_bytewise = True
    ports = PX4_PORTS
    flight_sw_version = (1 << 24) | (14 << 16) | (0 << 8) | ml.FIRMWARE_VERSION_TYPE_OFFICIAL
    initial_mode = "POSCTL"
    answers_protocol_version = True
    gps = GpsReport(satellites=10, hdop=0.7, vdop=1.1, h_acc_m=0.9, v_acc_m=1.78, vel_acc_m_s=0.4)
    """PX4's simulated receiver (``src/modules/simulation/sensor_gps_sim/SensorGpsSim.cpp``:
    hdop 0.7, vdop 1.1, eph 0.9 m, epv 1.78 m, speed variance 0.4 m/s, SIM_GPS_USED = 10),
    reported as ``src/modules/mavlink/streams/GPS_RAW_INT.hpp`` does (eph/epv = DOP x 100)."""
    gps_interval_s = 0.125
    """GPS_RAW_INT on the offboard link: ``unlimited_rate`` in the onboard profile
    (``src/modules/mavlink/mavlink_main.cpp``), i.e. every sample of the simulated receiver,
    which SensorGpsSim schedules every 125 ms (8 Hz)."""
    params = (
        ParamSpec("COM_OF_LOSS_T", 1.0, _REAL32, 0.0, 60.0,
                  doc="Offboard loss timeout, s"),
        ParamSpec("COM_OBL_RC_ACT", 5, _INT32, 0, 7, allowed=(0, 4, 5),
                  doc="Offboard loss action: 0 Position, 4 Land, 5 Hold"),
        ParamSpec("COM_DISARM_PRFLT", 10.0, _REAL32, -1.0, 20.0,
                  doc="Auto-disarm when not taken off, s (< 0: never)"),
        ParamSpec("COM_DISARM_LAND", 2.0, _REAL32, -1.0, 20.0,
                  doc="Auto-disarm after landing, s (< 0: never)"),
        ParamSpec("MIS_TAKEOFF_ALT", 2.5, _REAL32, 0.0, 80.0, doc="Takeoff altitude, m"),
        ParamSpec("MPC_LAND_SPEED", 0.7, _REAL32, 0.1, 5.0, doc="Landing speed, m/s"),
        ParamSpec("RTL_RETURN_ALT", 60.0, _REAL32, 0.0, 150.0,
                  doc="Return altitude above home, m"),
        ParamSpec("RTL_DESCEND_ALT", 30.0, _REAL32, 2.0, 100.0,
                  doc="Altitude above home RTL descends to before landing, m"),
        ParamSpec("RTL_LAND_DELAY", 0.0, _REAL32, -1.0, 300.0,
                  doc="Loiter at RTL_DESCEND_ALT before landing, s (< 0: no landing)"),
        ParamSpec("RTL_CONE_ANG", 45, _INT32, 0, 90, allowed=(0, 25, 45, 65, 80, 90),
                  doc="Half angle of the return cone, deg (0: no cone)"),
        ParamSpec("RTL_MIN_DIST", 10.0, _REAL32, 0.5, 100.0,
                  doc="Within this of home the cone lowers the return altitude, m"),
        ParamSpec("MPC_XY_CRUISE", 5.0, _REAL32, 3.0, 20.0,
                  doc="Cruise speed of the automatic modes, m/s"),
        ParamSpec("NAV_ACC_RAD", 2.0, _REAL32, 0.05, 200.0,
                  doc="Default acceptance radius, m (rc.mc_defaults: 2 m)"),
        # read by an agent before it arms (gfmav.runtime.vehicle_params); defaults as PX4
        # v1.16.2 SITL (SIH) answers them
        # (the speed and tilt caps are raised to what the vehicle's profile flies:
        # StubVehicle._caps_from_profile)
        ParamSpec("MPC_XY_VEL_MAX", 12.0, _REAL32, 0.0, 1000.0, doc="Maximum horizontal velocity, m/s"),
        ParamSpec("MPC_TILTMAX_AIR", 45.0, _REAL32, 20.0, 90.0, doc="Maximum tilt in the air, deg"),
        ParamSpec("COM_RCL_EXCEPT", 0, _INT32, 0, 7, doc="RC loss exceptions (bit 2: offboard)"),
        ParamSpec("NAV_DLL_ACT", 0, _INT32, 0, 6, doc="GCS link loss action (0: disabled)"),
        ParamSpec("COM_LOW_BAT_ACT", 3, _INT32, 0, 3, doc="Low battery action"),
    )
    alt_acceptance_m = 0.8
    """NAV_MC_ALT_RAD: altitude acceptance of a multicopter, m."""

    def __init__(self, frame: str):
        super().__init__(frame)
        self.modes = PX4_ROVER if frame == "rover" else PX4_MULTIROTOR
        self.behaviours = {
            "POSCTL": Behaviour.HOLD, "AUTO.LOITER": Behaviour.HOLD,
            "OFFBOARD": Behaviour.EXTERNAL,
        }
        if frame != "rover":
            self.behaviours |= {"AUTO.TAKEOFF": Behaviour.TAKEOFF, "AUTO.LAND": Behaviour.LAND,
                                "AUTO.MISSION": Behaviour.AUTO, "AUTO.RTL": Behaviour.AUTO}
            self.rtl_mode = "AUTO.RTL"
        self.armable = frozenset({"POSCTL", "AUTO.LOITER", "AUTO.TAKEOFF", "OFFBOARD",
                                  "AUTO.MISSION"} & set(self.behaviours))
        self.prevents_arming = frozenset(self.behaviours) - self.armable
        """AUTO.LAND (``mode_req_prevent_arming`` in
        ``src/modules/commander/ModeUtil/mode_requirements.cpp``)."""

    def streams_at_start(self, rate_hz: float) -> dict[int, float]:
        fast = 1.0 / rate_hz
        return {
            ml.MAVLINK_MSG_ID_SYS_STATUS: 1.0, ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
            ml.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
            ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED: fast, ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: fast,
            ml.MAVLINK_MSG_ID_ATTITUDE: fast, ml.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_interval_s,
            ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: fast, ml.MAVLINK_MSG_ID_ALTITUDE: fast,
            ml.MAVLINK_MSG_ID_VFR_HUD: fast, ml.MAVLINK_MSG_ID_ODOMETRY: fast,
            ml.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0, ml.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
            ml.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
        }

    def set_message_interval(self, v, msg_id, interval_us):
        """As ``MavlinkReceiver::set_message_interval`` (``src/modules/mavlink/
        mavlink_receiver.cpp``): HEARTBEAT and unknown ids FAILED; interval < 0 stops the
        stream, > 0 sets it, 0 restores the link's default rate (``rate = -2`` ->
        ``Mavlink::configure_streams_to_default(name)`` in ``mavlink_main.cpp``; a stream
        that is not in the default set is disabled)."""
        if msg_id == ml.MAVLINK_MSG_ID_HEARTBEAT or msg_id not in self.streamable:
            return _RESULT_FAILED
        if interval_us < -0.00001:
            v.set_stream(msg_id, 0.0)
        elif interval_us > 0.00001:
            v.set_stream(msg_id, interval_us * 1e-6)
        else:
            v.set_stream(msg_id, self.streams_at_start(v.telemetry_rate_hz).get(msg_id, 0.0))
        return _RESULT_ACCEPTED

    def mode_from_command(self, param1, param2, param3):
        if not all(math.isfinite(p) for p in (param1, param2, param3)):
            return None
        if not int(param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        main, sub = int(param2), int(param3)
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return None
        return px4_custom_mode(main, sub)

    def offboard_signal(self, v: StubVehicle) -> bool:
        """A setpoint came less than COM_OF_LOSS_T ago (``offboardCheck.cpp``:
        ``hrt_absolute_time() < offboard_control_mode.timestamp + COM_OF_LOSS_T``)."""
        return v.last_setpoint_t is not None and v.t < v.last_setpoint_t + v.param("COM_OF_LOSS_T")

    def mode_refusal(self, v, name):
        why = super().mode_refusal(v, name)
        if why is None and self.behaviours[name] is Behaviour.EXTERNAL \
                and not self.offboard_signal(v):
            why = (f"Offboard denied: no setpoint in the last COM_OF_LOSS_T "
                   f"({v.param('COM_OF_LOSS_T'):g} s)")
        if why is None and name == "AUTO.MISSION" and not v.missions.items():
            why = "Mission denied: no valid mission"  # commander's mode_req_mission
        return why

    def arm_refusal(self, v):
        why = super().arm_refusal(v)
        if why is None and self.behaviours[v.mode] is Behaviour.EXTERNAL \
                and not self.offboard_signal(v):
            why = self.deny_prefix + "no offboard signal"
        return why

    def user_mode_changed(self, v, name):
        """``UserModeIntention::change``: a mode that does not prevent arming and is not a
        takeoff (``isTakeOffIntended``) becomes ``_nav_state_after_disarming``."""
        if name not in self.prevents_arming and self.behaviours[name] is not Behaviour.TAKEOFF:
            v.mode_after_disarm = name

    def mode_after_disarm(self, v):
        """``Commander::disarm`` calls ``UserModeIntention::onDisarm``, which makes
        ``_nav_state_after_disarming`` the mode again. (PX4 starts it at AUTO.LOITER; the stub,
        which boots in POSCTL, starts it at its boot mode.)"""
        return v.mode_after_disarm

    def takeoff(self, v, params):
        if self.frame == "rover":
            return "Takeoff denied: a rover cannot take off"
        if not v.armed:
            return "Takeoff denied: disarmed"
        if v.in_air:
            return "Takeoff denied: already flying"
        why = self.mode_refusal(v, "AUTO.TAKEOFF")
        if why is not None:
            return why
        alt = v.param("MIS_TAKEOFF_ALT")
        amsl = params[6]
        if math.isfinite(amsl) and amsl - v.home.alt_m >= 1.0:
            alt = amsl - v.home.alt_m
        v.set_mode("AUTO.TAKEOFF", takeoff_alt_m=alt)
        return None

    def plan(self, v, name):
        """AUTO.RTL: ``src/modules/navigator/rtl.cpp`` / ``rtl_direct.cpp`` to home (no
        rally points or mission landing; landed: stays landed). AUTO.MISSION:
        ``mission.cpp``/``mission_block.cpp`` from the current item; on the ground it first
        climbs to max(MIS_TAKEOFF_ALT, the first item's altitude), as PX4 inserts a takeoff;
        a finished mission starts again from item 0."""
        v.cruise_m_s = v.param("MPC_XY_CRUISE")
        if name == "AUTO.RTL":
            if not v.in_air:
                return Plan([], name=name)
            return Plan(px4_rtl_legs(
                v.position_ne_m, v.alt_m, v.home_ne, return_alt_m=v.param("RTL_RETURN_ALT"),
                descend_alt_m=v.param("RTL_DESCEND_ALT"), cone_deg=v.param("RTL_CONE_ANG"),
                min_dist_m=v.param("RTL_MIN_DIST"), acc_rad_m=v.param("NAV_ACC_RAD"),
                land_delay_s=v.param("RTL_LAND_DELAY")), self.alt_acceptance_m, name)
        items = v.missions.items()
        start = v.mission_start_seq()
        takeoff = None
        if not v.in_air:
            first_alt = next((it.z for it in items[start:] if it.is_global), 0.0)
            takeoff = max(v.param("MIS_TAKEOFF_ALT"), first_alt)
        return Plan(mission_legs(items, start, v.to_ne, v.home.alt_m,
                                 default_acceptance_m=v.param("NAV_ACC_RAD"),
                                 takeoff_alt_m=takeoff), self.alt_acceptance_m, name)

    def change_speed(self, v, params):
        """``src/modules/navigator/navigator_main.cpp``, VEHICLE_CMD_DO_CHANGE_SPEED: param2
        > 0 sets the cruise speed of the navigator's current setpoint, otherwise the default
        (MPC_XY_CRUISE) again; it has no effect outside the navigator's modes. (The stub keeps
        it until the next mode change.)"""
        if not math.isfinite(params[1]):
            return _RESULT_DENIED, "Change speed denied: param2 not a number"
        if v.behaviour in (Behaviour.HOLD, Behaviour.AUTO) and v.mode != "POSCTL":
            v.cruise_m_s = params[1] if params[1] > 0 else v.param("MPC_XY_CRUISE")
        return _RESULT_ACCEPTED, None

    def reposition(self, v, params, frame):
        """Commander (``src/modules/commander/Commander.cpp``, VEHICLE_CMD_DO_REPOSITION):
        param2 must be exactly MAV_DO_REPOSITION_FLAGS_CHANGE_MODE (else UNSUPPORTED); the
        mode becomes AUTO.LOITER (TEMPORARILY_REJECTED when it cannot). The navigator then
        flies to the point (unset fields: the current ones) at param1 m/s when > 0, else
        MPC_XY_CRUISE, and yaws to param4 when finite. The stub moves the loiter point only
        in the air."""
        flags = int(params[1]) if math.isfinite(params[1]) else 0
        if flags != ml.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            return _RESULT_UNSUPPORTED, "Reposition unsupported: param2 must be 1 (change mode)"
        if "AUTO.LOITER" not in self.behaviours or self.mode_refusal(v, "AUTO.LOITER"):
            return _RESULT_TEMPORARILY_REJECTED, "Reposition rejected: cannot enter AUTO.LOITER"
        ne, alt_m = _reposition_target(v, params, frame)
        if v.mode != "AUTO.LOITER":
            v.set_mode("AUTO.LOITER")
        if v.in_air:
            v.hold_ne = ne
            v.alt_target_m = alt_m
            v.cruise_m_s = params[0] if params[0] > 0 else v.param("MPC_XY_CRUISE")
        if math.isfinite(params[3]):
            v.yaw_rad = params[3]
        return _RESULT_ACCEPTED, None

    def land_speed_m_s(self, v):
        return v.param("MPC_LAND_SPEED")

    def check_setpoint_loss(self, v):
        if v.armed and v.behaviour is Behaviour.EXTERNAL and v.last_setpoint_t is not None \
                and v.t - v.last_setpoint_t > v.param("COM_OF_LOSS_T"):
            action = int(v.param("COM_OBL_RC_ACT"))
            target = {0: "POSCTL", 4: "AUTO.LAND", 5: "AUTO.LOITER"}.get(action, "AUTO.LOITER")
            if target not in self.behaviours:
                target = "AUTO.LOITER"
            v.failsafe(target, f"Failsafe: offboard lost, switching to {target}")

    def setpoint_timeout(self, v):
        if v.armed and v.behaviour is Behaviour.EXTERNAL and v.last_setpoint_t is not None:
            return v.last_setpoint_t, v.param("COM_OF_LOSS_T")
        return None

    def auto_disarm_delay_s(self, v):
        if self.frame == "rover":
            return None
        delay = v.param("COM_DISARM_LAND" if v.has_flown else "COM_DISARM_PRFLT")
        return None if delay < 0 else delay


class StubFlavour(Px4Flavour):
    """The ``stub`` autopilot: the PX4 rule set and protocol, unchanged.

    It reports itself as PX4 in HEARTBEAT so that MAVSDK, QGroundControl and the runtime's
    PX4 strategy drive it as they drive PX4; only the AUTOPILOT_VERSION vendor id differs.
    """

    name = "stub"
