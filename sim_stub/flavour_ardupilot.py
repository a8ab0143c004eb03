"""The ArduPilot rules of the stub: what Copter and Rover share (:class:`_ArduPilotFlavour`:
stream groups, the C-cast parameter encoding, GUIDED's setpoint timeout), then
:class:`ArduCopterFlavour` (ArduCopter 4.5-like) and :class:`ArduRoverFlavour`.

May import :mod:`gfmav.mavlink`, :mod:`sim_stub.flavour_base` (the shared machinery),
:mod:`sim_stub.mission`, :mod:`sim_stub.modes` and :mod:`sim_stub.navigator`. Not
:mod:`sim_stub.flavour_px4` (the flavours are independent of each other) nor
:mod:`sim_stub.flavours` (which imports this module).
"""

from __future__ import annotations

import math

from gfmav.mavlink.codec import copter_guided_target, rover_guided_target
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import (
    ARDUCOPTER,
    ARDUROVER,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
)
from sim_stub.flavour_base import (
    _INT8,
    _INT16,
    _INT32,
    _REAL32,
    _RESULT_ACCEPTED,
    _RESULT_DENIED,
    _RESULT_FAILED,
    ARDUPILOT_PORTS,
    STREAMABLE,
    Flavour,
    GpsReport,
    ParamSpec,
    _reposition_target,
)
from sim_stub.mission import ARDUPILOT_MISSION_RULES
from sim_stub.modes import Behaviour
from sim_stub.navigator import Plan, copter_rtl_legs, mission_legs

__all__ = ["ArduCopterFlavour", "ArduRoverFlavour", "PILOT_SPEED_UP_M_S"]

PILOT_SPEED_UP_M_S = 2.5
"""ArduCopter's default PILOT_SPEED_UP (250 cm/s), the descent rate of LOITER with the
throttle at minimum when PILOT_SPEED_DN is 0 (its default)."""


class _ArduPilotFlavour(Flavour):
    """ArduPilot 4.5-like behaviour shared by Copter and Rover.

    - Nothing but HEARTBEAT (and TIMESYNC and replies) is sent until a client asks with
      SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM: the SRn_* stream rates default to 0
      (``GCS_MAVLINK_Parameters::var_info`` in ``ArduCopter/GCS_Mavlink.cpp``). Stream
      groups (``STREAM_*_msgs`` there): POSITION: GLOBAL_POSITION_INT and LOCAL_POSITION_NED;
      EXTRA1: ATTITUDE; EXTENDED_STATUS: SYS_STATUS, GPS_RAW_INT (``MSG_GPS_RAW``) and, a
      stub choice, EXTENDED_SYS_STATE; ALL: every one.
    - REQUEST_DATA_STREAM sets the group's rate (``handle_request_data_stream`` sets
      ``streamRates[group]``); SET_MESSAGE_INTERVAL with 0 restores the message's default,
      its group's current rate, and -1 stops it (``GCS_MAVLINK::set_message_interval`` in
      ``libraries/GCS_MAVLink/GCS_Common.cpp``).
    - Setpoints are only taken in GUIDED (others are counted and dropped). When velocity,
      acceleration or attitude setpoints stop for GUID_TIMEOUT (3 s) the vehicle stops
      and holds where it is, staying in GUIDED; position targets do not time out.
    - SYS_STATUS reports the geofence present and healthy but not enabled, as ArduPilot does
      with FENCE_ENABLE = 0 and the default FENCE_TYPE (which includes the circle).
    - Parameters use the C-cast encoding.
    """

    external_entry_forgets_target = True
    """ArduCopter ``ModeGuided::init`` (``ArduCopter/mode_guided.cpp``) starts velocity-
    acceleration control with zero targets: a target sent before GUIDED was entered (or in an
    earlier GUIDED) is gone, the vehicle holds."""

    autopilot_type = ml.MAV_AUTOPILOT_ARDUPILOTMEGA
    param_bytewise = False
    mission_rules = ARDUPILOT_MISSION_RULES
    streamable = STREAMABLE
    mode_rejected_result = _RESULT_FAILED
    ports = ARDUPILOT_PORTS
    flight_sw_version = (4 << 24) | (5 << 16) | (0 << 8) | ml.FIRMWARE_VERSION_TYPE_OFFICIAL
    deny_prefix = "PreArm: "
    request_unknown_result = _RESULT_FAILED
    """``GCS_MAVLINK::handle_command_request_message``: no ``ap_message`` for the id
    (``mavlink_id_to_ap_message_id`` returns MSG_LAST) -> MAV_RESULT_FAILED. PROTOCOL_VERSION
    has none, so ArduPilot does not answer it either."""
    gps = GpsReport(satellites=10, hdop=1.0, vdop=1.0, h_acc_m=1.0, v_acc_m=1.5, vel_acc_m_s=0.3)
    """SITL-like values (10 satellites, SIM_GPS_NUMSATS' default); the DOPs and accuracies are
    plausible numbers, not taken from ArduPilot's source."""
    stream_groups = {
        ml.MAV_DATA_STREAM_EXTENDED_STATUS: (ml.MAVLINK_MSG_ID_SYS_STATUS,
                                             ml.MAVLINK_MSG_ID_GPS_RAW_INT,
                                             ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                             ml.MAVLINK_MSG_ID_MISSION_CURRENT),
        ml.MAV_DATA_STREAM_POSITION: (ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                      ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
        ml.MAV_DATA_STREAM_EXTRA1: (ml.MAVLINK_MSG_ID_ATTITUDE,),
        ml.MAV_DATA_STREAM_EXTRA2: (ml.MAVLINK_MSG_ID_VFR_HUD,),
        ml.MAV_DATA_STREAM_EXTRA3: (ml.MAVLINK_MSG_ID_SYSTEM_TIME,
                                    ml.MAVLINK_MSG_ID_BATTERY_STATUS),
    }
    """The stub's messages by stream group (``STREAM_EXTENDED_STATUS_msgs`` lists MSG_SYS_STATUS
    and MSG_GPS_RAW, ``STREAM_POSITION_msgs`` MSG_LOCATION and MSG_LOCAL_POSITION,
    ``STREAM_EXTRA1_msgs`` MSG_ATTITUDE, ``STREAM_EXTRA2_msgs`` MSG_VFR_HUD, ``STREAM_EXTRA3_msgs``
    MSG_SYSTEM_TIME and MSG_BATTERY_STATUS, EXTENDED_STATUS also MSG_CURRENT_WAYPOINT
    (MISSION_CURRENT) in ``ArduCopter/GCS_Mavlink.cpp``; ATTITUDE_QUATERNION and ALTITUDE are
    in no group, so they come only by SET_MESSAGE_INTERVAL; ArduPilot streams
    EXTENDED_SYS_STATE in no group, the stub keeps it with SYS_STATUS)."""

    def sys_status_flags(self, v):
        """``GCS_MAVLINK::update_sensor_status_flags`` (``libraries/GCS_MAVLink/
        GCS_Common.cpp``) sets MAV_SYS_STATUS_GEOFENCE from ``AC_Fence::sys_status_present``
        (``present()``: the configured FENCE_TYPE has the circle, default
        ``AC_FENCE_TYPE_DEFAULT`` in ``libraries/AC_Fence/AC_Fence.cpp``), ``sys_status_enabled``
        (FENCE_ENABLE, default 0) and ``!sys_status_failed`` (no breach): present, not
        enabled, healthy. (MAVProxy's ``mavproxy_fence.py`` says "fence breach" when the health
        bit goes from set to clear.)"""
        fence = ml.MAV_SYS_STATUS_GEOFENCE
        return fence, 0, fence

    def group_of(self, msg_id: int) -> int | None:
        for group, ids in self.stream_groups.items():
            if msg_id in ids:
                return group
        return None

    def set_message_interval(self, v, msg_id, interval_us):
        """``GCS_MAVLINK::set_message_interval``: ``(int32_t)param2``; 0 is "reset to default
        rate" (``get_default_interval_for_ap_message``: 1 s for HEARTBEAT, else the rate of the
        message's stream group, FAILED when it is in none); -1 is "stop sending"; other values
        below 1000 us are 1 ms ("don't squash sub-ms times to zero"), above 60 s are 60 s;
        otherwise whole milliseconds. An id without an ``ap_message`` is FAILED."""
        if msg_id not in self.streamable:
            return _RESULT_FAILED
        us = int(max(-2.0**31, min(2.0**31 - 1, interval_us)))   # the C cast truncates
        if us == 0:
            if msg_id == ml.MAVLINK_MSG_ID_HEARTBEAT:
                interval_s = 1.0
            else:
                group = self.group_of(msg_id)
                if group is None:
                    return _RESULT_FAILED
                hz = v.stream_rates_hz.get(group, 0.0)
                interval_s = min(1.0 / hz, 60.0) if hz > 0 else 0.0
        elif us == -1:
            interval_s = 0.0
        elif us < 1000:
            interval_s = 0.001
        elif us > 60_000_000:
            interval_s = 60.0
        else:
            interval_s = (us // 1000) * 1e-3
        v.set_stream(msg_id, interval_s)
        return _RESULT_ACCEPTED

    def mode_from_command(self, param1, param2, param3):
        if not all(math.isfinite(p) for p in (param1, param2)):
            return None
        if not int(param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        mode = int(param2)
        return mode if 0 <= mode <= 255 else None

    def base_mode(self, v):
        return super().base_mode(v) | MAV_MODE_FLAG_MANUAL_INPUT_ENABLED

    def accepts_setpoints(self, v):
        return v.behaviour is Behaviour.EXTERNAL

    def check_setpoint_loss(self, v):
        sp = v.target
        if v.behaviour is Behaviour.EXTERNAL and sp is not None and sp.times_out \
                and v.t - sp.t > v.param("GUID_TIMEOUT"):
            v.stop_here("Guided: setpoint timeout, stopping")

    def setpoint_timeout(self, v):
        sp = v.target
        if v.behaviour is Behaviour.EXTERNAL and sp is not None and sp.times_out:
            return sp.t, v.param("GUID_TIMEOUT")
        return None

    def request_data_stream(self, v, stream_id, rate_hz, start):
        """``GCS_MAVLINK::handle_request_data_stream``: the group's rate becomes
        ``req_message_rate`` (0 when ``start_stop`` is 0; ALL sets every group) and every
        message of the group is sent at it."""
        hz = max(0.0, rate_hz) if start else 0.0
        if stream_id == ml.MAV_DATA_STREAM_ALL:
            groups = list(self.stream_groups)
        else:
            groups = [stream_id] if stream_id in self.stream_groups else []
        for group in groups:
            v.stream_rates_hz[group] = hz
            for mid in self.stream_groups[group]:
                v.set_stream(mid, min(1.0 / hz, 60.0) if hz > 0 else 0.0)
        return True


class ArduCopterFlavour(_ArduPilotFlavour):
    """ArduCopter: boots in STABILIZE; GUIDED, LOITER, LAND, BRAKE and STABILIZE simulated.

    - No RC input reaches the stub, so the throttle stick reads its minimum, as on ArduPilot
      SITL without a joystick: LOITER and STABILIZE descend (LOITER at PILOT_SPEED_DN, which
      defaults to PILOT_SPEED_UP, 2.5 m/s: ``ArduCopter/mode_loiter.cpp``,
      ``get_pilot_desired_climb_rate``), land and disarm. BRAKE stops and holds position and
      altitude whatever the sticks say (``ArduCopter/mode_brake.cpp``); so does GUIDED with a
      position target, which never times out.
    - Arming is refused in LAND and BRAKE; armed and not taken off within DISARM_DELAY
      (10 s), or landed, the copter disarms itself.
    - NAV_TAKEOFF only in GUIDED and armed: ``param7`` is the altitude above home (m); the
      copter climbs and stays in GUIDED holding that point.
    - NAV_LAND enters LAND (LAND_SPEED, cm/s); after touchdown it disarms at once.
    - SET_POSITION_TARGET_LOCAL_NED is read as ArduCopter reads it
      (:func:`gfmav.mavlink.codec.copter_guided_target`): a combination it does not support
      makes it hold where it is; SET_POSITION_TARGET_GLOBAL_INT as the same local target.
    - RTL (mode or NAV_RETURN_TO_LAUNCH; not armable) climbs to RTL_ALT (cm; cone
      RTL_CONE_SLOPE), returns at RTL_SPEED or WPNAV_SPEED, loiters RTL_LOIT_TIME, lands
      (RTL_ALT_FINAL 0) and disarms. AUTO flies the mission from item 1 (item 0 is home;
      refused without items), waypoints reached within WPNAV_RADIUS. DO_REPOSITION
      (COMMAND_INT) is a GUIDED position target; DO_CHANGE_SPEED applies in GUIDED/AUTO/RTL.
    """

    name = "ardupilot"
    initial_mode = "STABILIZE"
    params = (
        ParamSpec("GUID_TIMEOUT", 3.0, _REAL32, 0.1, 5.0, doc="Guided mode timeout, s"),
        ParamSpec("DISARM_DELAY", 10, _INT8, 0, 127, doc="Auto-disarm delay, s (0: never)"),
        ParamSpec("LAND_SPEED", 50, _INT16, 30, 200, doc="Landing speed, cm/s"),
        ParamSpec("RTL_ALT", 1500, _INT32, 30, 300000, doc="RTL return altitude, cm"),
        ParamSpec("RTL_ALT_FINAL", 0, _INT16, 0, 1000,
                  doc="RTL final altitude, cm (0: land)"),
        ParamSpec("RTL_LOIT_TIME", 5000, _INT32, 0, 60000,
                  doc="RTL loiter time over home before descending, ms"),
        ParamSpec("RTL_CONE_SLOPE", 3.0, _REAL32, 0.0, 10.0,
                  doc="RTL cone slope (< 0.5: no cone)"),
        ParamSpec("RTL_SPEED", 0, _INT16, 0, 2000, doc="RTL speed, cm/s (0: WPNAV_SPEED)"),
        ParamSpec("WPNAV_SPEED", 1000.0, _REAL32, 20.0, 100000.0,
                  doc="Horizontal speed of AUTO, GUIDED position targets and RTL, cm/s"),
        ParamSpec("WPNAV_RADIUS", 200.0, _REAL32, 5.0, 1000.0,
                  doc="Waypoint radius, cm"),
        # read by an agent before it arms (gfmav.runtime.vehicle_params), under the names and
        # defaults ArduCopter 4.8.0-dev SITL answers (the stub's WPNAV_* above are the older
        # names the agent also reads)
        ParamSpec("ATC_ANGLE_MAX", 30.0, _REAL32, 10.0, 90.0, doc="Maximum lean angle, deg"),
        ParamSpec("FS_GCS_ENABLE", 0, _INT8, 0, 7, doc="Ground station failsafe (0: disabled)"),
        ParamSpec("WP_ACC", 2.5, _REAL32, 0.5, 10.0,
                  doc="Horizontal acceleration of GUIDED's shaping, m/s^2 (not flown by the stub: "
                      "its profile's shaping_accel_m_s2 is)"),
        ParamSpec("PSC_JERK_NE", 5.0, _REAL32, 1.0, 20.0,
                  doc="Horizontal jerk of the position controller, m/s^3 (not flown by the stub)"),
    )
    rtl_mode = "RTL"
    alt_acceptance_m = 0.8
    """Stub value (ArduCopter's wp_nav reaches a 3D point within WPNAV_RADIUS)."""

    def __init__(self, frame: str):
        super().__init__(frame)
        self.modes = ARDUCOPTER
        self.behaviours = {
            "STABILIZE": Behaviour.LAND, "LOITER": Behaviour.LAND, "BRAKE": Behaviour.HOLD,
            "GUIDED": Behaviour.EXTERNAL, "LAND": Behaviour.LAND, "AUTO": Behaviour.AUTO,
            "RTL": Behaviour.AUTO,
        }
        self.armable = frozenset({"STABILIZE", "LOITER", "GUIDED"})

    def _rtl_plan(self, v, name):
        speed = v.param("RTL_SPEED") or v.param("WPNAV_SPEED")
        v.cruise_m_s = speed / 100.0
        if not v.in_air:
            return Plan([], name=name)
        return Plan(copter_rtl_legs(
            v.position_ne_m, v.alt_m, v.home_ne, rtl_alt_m=v.param("RTL_ALT") / 100.0,
            cone_slope=v.param("RTL_CONE_SLOPE"), loiter_s=v.param("RTL_LOIT_TIME") / 1000.0,
            alt_final_m=v.param("RTL_ALT_FINAL") / 100.0,
            radius_m=v.param("WPNAV_RADIUS") / 100.0), self.alt_acceptance_m, name)

    def plan(self, v, name):
        """RTL: ``ArduCopter/mode_rtl.cpp`` (RTL_SPEED, else WPNAV_SPEED). AUTO:
        ``ArduCopter/mode_auto.cpp`` from the current item (item 0 is home and not flown),
        every waypoint reached within WPNAV_RADIUS, at WPNAV_SPEED."""
        if name == "RTL":
            return self._rtl_plan(v, name)
        v.cruise_m_s = v.param("WPNAV_SPEED") / 100.0
        return Plan(mission_legs(v.missions.items(), max(1, v.mission_start_seq()), v.to_ne,
                                 v.home.alt_m, default_acceptance_m=v.param("WPNAV_RADIUS") / 100,
                                 takeoff_alt_m=None, use_item_acceptance=False),
                    self.alt_acceptance_m, name)

    def mission_rtl(self, v):
        """``ModeAuto::do_RTL``: the return is flown inside AUTO (sub mode RTL)."""
        v.plan = self._rtl_plan(v, "AUTO")

    def mode_refusal(self, v, name):
        why = super().mode_refusal(v, name)
        if why is None and name == "AUTO" and v.missions.count(0) <= 1:
            why = "AUTO denied: no mission"  # ModeAuto::init: mission.num_commands() > 1
        return why

    def change_speed(self, v, params):
        """``GCS_MAVLINK_Copter::handle_MAV_CMD_DO_CHANGE_SPEED``: ``param2`` must be
        positive; an air or ground speed (param1 0/1) is ``flightmode->set_speed_xy``, which
        only GUIDED, AUTO and RTL take (otherwise FAILED); climb/descent speeds (2/3) are
        accepted and not simulated."""
        if not (math.isfinite(params[1]) and params[1] > 0):
            return _RESULT_FAILED, "Change speed failed: param2 must be > 0"
        if int(params[0]) in (2, 3):
            return _RESULT_ACCEPTED, None
        if v.behaviour not in (Behaviour.EXTERNAL, Behaviour.AUTO):
            return _RESULT_FAILED, f"Change speed failed: not in {v.mode}"
        v.cruise_m_s = params[1]
        return _RESULT_ACCEPTED, None

    def reposition(self, v, params, frame):
        """``GCS_MAVLINK_Copter::handle_command_int_do_reposition``
        (``ArduCopter/GCS_MAVLink_Copter.cpp``): outside GUIDED without the change-mode flag
        DENIED; a bad latitude/longitude DENIED; else GUIDED (FAILED if it cannot be
        entered) with the point as its position target, flown at WPNAV_SPEED. (MAVSDK's
        ``goto_location`` on ArduPilot sets GUIDED first, then sends this COMMAND_INT in
        MAV_FRAME_GLOBAL_INT with the change-mode flag: ``action_impl.cpp``.)"""
        flags = int(params[1]) if math.isfinite(params[1]) else 0
        change = flags & ml.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if v.behaviour is not Behaviour.EXTERNAL and not change:
            return _RESULT_DENIED, "Reposition denied: not in GUIDED"
        lat = params[4] * 1e-7 if frame is not None else params[4]
        lon = params[5] * 1e-7 if frame is not None else params[5]
        if math.isfinite(lat) and not (-90 <= lat <= 90 and -180 <= lon <= 180):
            return _RESULT_DENIED, "Reposition denied: bad latitude/longitude"
        if v.behaviour is not Behaviour.EXTERNAL:
            why = self.mode_refusal(v, "GUIDED")
            if why is not None:
                return _RESULT_FAILED, why
            v.set_mode("GUIDED")
        ne, alt_m = _reposition_target(v, params, frame)
        v.guided_position(ne, alt_m)
        v.cruise_m_s = v.param("WPNAV_SPEED") / 100.0
        return _RESULT_ACCEPTED, None

    def position_target(self, pt):
        submode, target = copter_guided_target(pt)
        if submode is None:
            return None, "unsupported type_mask combination (GCS_MAVLink_Copter.cpp), holding", True
        return target, None, False

    def takeoff(self, v, params):
        if not v.armed:
            return "Takeoff denied: motors not armed"
        if v.behaviour is not Behaviour.EXTERNAL:
            return "Takeoff denied: not in GUIDED"
        if v.in_air:
            return "Takeoff denied: already flying"
        alt = params[6]
        if not (math.isfinite(alt) and alt > 0):
            return "Takeoff denied: param7 must be > 0 m"
        v.guided_takeoff(alt)
        return None

    def land_speed_m_s(self, v):
        if v.mode not in ("LAND", "RTL", "AUTO"):
            return PILOT_SPEED_UP_M_S  # throttle at minimum, no pilot
        return v.param("LAND_SPEED") / 100.0

    def auto_disarm_delay_s(self, v):
        # LAND, and the landings of RTL and AUTO, disarm on touchdown
        if v.has_flown and v.behaviour in (Behaviour.LAND, Behaviour.AUTO):
            return 0.0
        delay = v.param("DISARM_DELAY")
        return None if delay <= 0 else delay


class ArduRoverFlavour(_ArduPilotFlavour):
    """ArduRover: boots in MANUAL (stopped: no pilot input); HOLD, LOITER, GUIDED simulated.

    Takeoff and landing are refused; GUID_TIMEOUT is exposed although Rover's timeout is
    fixed at 3 s upstream; no auto-disarm.
    """

    name = "ardupilot"
    initial_mode = "MANUAL"
    params = (
        ParamSpec("GUID_TIMEOUT", 3.0, _REAL32, 0.1, 5.0, doc="Guided setpoint timeout, s"),
    )

    def __init__(self, frame: str):
        super().__init__(frame)
        self.modes = ARDUROVER
        self.behaviours = {
            "MANUAL": Behaviour.HOLD, "HOLD": Behaviour.HOLD, "LOITER": Behaviour.HOLD,
            "GUIDED": Behaviour.EXTERNAL,
        }
        self.armable = frozenset(self.behaviours)

    def position_target(self, pt):
        submode, target = rover_guided_target(pt)
        if submode is None:
            return None, "acceleration must be ignored, or no full position/velocity group", False
        return target, None, False

    def takeoff(self, v, params):
        return "Takeoff denied: a rover cannot take off"

    def land_speed_m_s(self, v):
        return 0.5
