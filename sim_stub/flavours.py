"""Autopilot flavours of the stub: one strategy class per autopilot, no ``if px4:`` elsewhere.

A flavour decides everything in which PX4 and ArduPilot differ as seen from a MAVLink
client: identity in HEARTBEAT and AUTOPILOT_VERSION, mode numbers and which modes may be
entered or armed in, how a takeoff is commanded, which parameters exist and how they are
encoded, which streams run before a client asks, what happens when setpoints stop, when
the vehicle disarms itself, and the default UDP port layout. :class:`sim_stub.vehicle.StubVehicle`
asks its flavour and carries out the answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gfmav.mavlink.codec import PositionTarget, copter_guided_target, rover_guided_target
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import (
    ARDUCOPTER,
    ARDUROVER,
    MAV_MODE_FLAG_AUTO_ENABLED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_GUIDED_ENABLED,
    MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_MODE_FLAG_STABILIZE_ENABLED,
    PX4_MULTIROTOR,
    PX4_ROVER,
    ModeTable,
    px4_custom_mode,
)
from sim_stub.mission import ARDUPILOT_MISSION_RULES, PX4_MISSION_RULES, MissionRules
from sim_stub.modes import FORCE_MAGIC, Behaviour
from sim_stub.navigator import Plan, copter_rtl_legs, mission_legs, px4_rtl_legs

if TYPE_CHECKING:
    from sim_stub.vehicle import StubVehicle

__all__ = [
    "Behaviour", "ParamSpec", "PortLayout", "GpsReport", "Flavour", "Px4Flavour", "StubFlavour",
    "ArduCopterFlavour", "ArduRoverFlavour", "flavour_for", "PX4_PORTS", "ARDUPILOT_PORTS",
    "FORCE_MAGIC", "STREAMABLE",
]

PILOT_SPEED_UP_M_S = 2.5
"""ArduCopter's default PILOT_SPEED_UP (250 cm/s), the descent rate of LOITER with the
throttle at minimum when PILOT_SPEED_DN is 0 (its default)."""

@dataclass(frozen=True)
class ParamSpec:
    """One parameter of the minimal parameter protocol."""

    name: str
    default: float
    param_type: int
    """``MAV_PARAM_TYPE`` (9 = REAL32, 6 = INT32, 2 = INT8, 4 = INT16)."""
    lo: float
    hi: float
    allowed: tuple[float, ...] | None = None
    """When given, the only values accepted (enumerations)."""
    doc: str = ""

    def check(self, value: float) -> str | None:
        """Why ``value`` is refused, or ``None``."""
        if not math.isfinite(value):
            return f"{self.name}: not a finite number"
        if self.param_type != ml.MAV_PARAM_TYPE_REAL32 and value != int(value):
            return f"{self.name}: must be an integer"
        if not self.lo <= value <= self.hi:
            return f"{self.name}: {value:g} outside [{self.lo:g}, {self.hi:g}]"
        if self.allowed is not None and value not in self.allowed:
            return f"{self.name}: {value:g} not one of {', '.join(f'{a:g}' for a in self.allowed)}"
        return None


@dataclass(frozen=True)
class PortLayout:
    """UDP ports of instance ``i``: the stream goes to ``base + stride*i``; the stub binds
    ``base + stride*i + local_offset`` (where clients may also send to)."""

    base_port: int
    stride: int
    local_offset: int

    def remote_port(self, instance: int) -> int:
        return self.base_port + self.stride * instance

    def local_port(self, instance: int) -> int:
        return self.remote_port(instance) + self.local_offset


PX4_PORTS = PortLayout(base_port=14540, stride=1, local_offset=40)
"""PX4 multi-vehicle SITL: instance ``i`` streams to 14540+i from its own port 14580+i."""
ARDUPILOT_PORTS = PortLayout(base_port=14550, stride=10, local_offset=5)
"""ArduPilot ``sim_vehicle.py -I i``: MAVProxy's ``--out 127.0.0.1:14550+10*i``; the stub
binds 14555+10*i, inside the instance's block of ten and unused by sim_vehicle.py."""

_REAL32 = ml.MAV_PARAM_TYPE_REAL32
_INT32 = ml.MAV_PARAM_TYPE_INT32
_INT16 = ml.MAV_PARAM_TYPE_INT16
_INT8 = ml.MAV_PARAM_TYPE_INT8

#: Telemetry the stub can stream or send on request, by message id.
STREAMABLE = (
    ml.MAVLINK_MSG_ID_HEARTBEAT, ml.MAVLINK_MSG_ID_SYS_STATUS, ml.MAVLINK_MSG_ID_ATTITUDE,
    ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, ml.MAVLINK_MSG_ID_HOME_POSITION,
    ml.MAVLINK_MSG_ID_GPS_RAW_INT, ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    ml.MAVLINK_MSG_ID_ALTITUDE, ml.MAVLINK_MSG_ID_VFR_HUD, ml.MAVLINK_MSG_ID_BATTERY_STATUS,
    ml.MAVLINK_MSG_ID_SYSTEM_TIME, ml.MAVLINK_MSG_ID_MISSION_CURRENT,
)
PX4_ONLY_STREAMABLE = (ml.MAVLINK_MSG_ID_ODOMETRY,)
"""ArduPilot Copter and Rover have no ODOMETRY stream (it is an input to them)."""

_RESULT_ACCEPTED = ml.MAV_RESULT_ACCEPTED
_RESULT_FAILED = ml.MAV_RESULT_FAILED
_RESULT_DENIED = ml.MAV_RESULT_DENIED
_RESULT_UNSUPPORTED = ml.MAV_RESULT_UNSUPPORTED
_RESULT_TEMPORARILY_REJECTED = ml.MAV_RESULT_TEMPORARILY_REJECTED
_INT32_MAX = 2**31 - 1


@dataclass(frozen=True)
class GpsReport:
    """What the simulated receiver reports in GPS_RAW_INT (always a 3D fix)."""

    satellites: int
    hdop: float
    vdop: float
    h_acc_m: float
    v_acc_m: float
    vel_acc_m_s: float


class Flavour:
    """Behaviour shared by every flavour; subclasses fill in the differences."""

    name = "abstract"
    autopilot_type = ml.MAV_AUTOPILOT_GENERIC
    param_bytewise = True
    ports = PX4_PORTS
    flight_sw_version = 0
    modes: ModeTable
    behaviours: dict[str, Behaviour]
    """The modes the stub simulates; every other mode of the table is refused."""
    armable: frozenset[str]
    initial_mode: str
    deny_prefix = "Arming denied: "
    params: tuple[ParamSpec, ...] = ()

    def __init__(self, frame: str):
        self.frame = frame

    # identity ---------------------------------------------------------------------------
    def mav_type(self) -> int:
        return ml.MAV_TYPE_GROUND_ROVER if self.frame == "rover" else ml.MAV_TYPE_QUADROTOR

    def capabilities(self) -> int:
        caps = (ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | ml.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | ml.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | ml.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | ml.MAV_PROTOCOL_CAPABILITY_MISSION_INT | ml.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | ml.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
        if self.param_bytewise:
            caps |= ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        else:
            caps |= ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        return caps

    def base_mode(self, v: StubVehicle) -> int:
        flags = (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
                 | MAV_MODE_FLAG_GUIDED_ENABLED)
        if v.behaviour in (Behaviour.EXTERNAL, Behaviour.TAKEOFF, Behaviour.LAND,
                           Behaviour.AUTO):
            flags |= MAV_MODE_FLAG_AUTO_ENABLED
        if v.armed:
            flags |= MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def streams_at_start(self, rate_hz: float) -> dict[int, float]:
        """Message id -> interval (s) of the streams running before any client asks."""
        return {}

    gps = GpsReport(satellites=10, hdop=1.0, vdop=1.0, h_acc_m=1.0, v_acc_m=1.5, vel_acc_m_s=0.3)

    def sys_status_flags(self, v: StubVehicle) -> tuple[int, int, int]:
        """Extra SYS_STATUS ``(present, enabled, health)`` bits of this autopilot."""
        return 0, 0, 0

    # message protocol ------------------------------------------------------------------
    external_entry_forgets_target = False
    """Whether entering the external mode drops the last setpoint (the vehicle holds until a
    new one); PX4's OFFBOARD flies the latest setpoint it has."""
    answers_protocol_version = False
    """Whether MAV_CMD_REQUEST_MESSAGE(PROTOCOL_VERSION) is answered."""
    request_unknown_result = ml.MAV_RESULT_DENIED
    """COMMAND_ACK result of a REQUEST_MESSAGE for a message the autopilot cannot send."""

    def set_message_interval(self, v: StubVehicle, msg_id: int, interval_us: float) -> int:
        """Carry out MAV_CMD_SET_MESSAGE_INTERVAL (finite arguments); the MAV_RESULT."""
        raise NotImplementedError

    # modes -----------------------------------------------------------------------------
    def mode_from_command(self, param1: float, param2: float, param3: float) -> int | None:
        """``custom_mode`` asked for by MAV_CMD_DO_SET_MODE, ``None`` if malformed."""
        raise NotImplementedError

    def mode_refusal(self, v: StubVehicle, name: str) -> str | None:
        """Why the vehicle may not enter mode ``name`` now (already known to be simulated)."""
        if v.booting:
            return f"{name} denied: {v.boot_reason()}"
        return None

    def arm_refusal(self, v: StubVehicle) -> str | None:
        if v.booting:
            return self.deny_prefix + v.boot_reason()
        if v.mode not in self.armable:
            return self.deny_prefix + f"cannot arm in {v.mode}"
        return None

    def disarm_refusal(self, v: StubVehicle) -> str | None:
        if v.in_air:
            return "Disarming denied: not landed"
        return None

    def user_mode_changed(self, v: StubVehicle, name: str) -> None:
        """The mode was changed on request (command, takeoff/landing, end of takeoff); not
        by a failsafe or a disarm."""

    def mode_after_disarm(self, v: StubVehicle) -> str | None:
        """The mode the vehicle switches to when it disarms (``None``: it stays)."""
        return None

    # takeoff and landing ------------------------------------------------------------------
    def takeoff(self, v: StubVehicle, params: tuple[float, ...]) -> str | None:
        """Carry out MAV_CMD_NAV_TAKEOFF; the refusal reason, or ``None`` when accepted."""
        raise NotImplementedError

    def land(self, v: StubVehicle) -> str | None:
        """Carry out MAV_CMD_NAV_LAND."""
        if self.modes.land is None:
            return "Land denied: a rover cannot land"
        why = self.mode_refusal(v, self.modes.land)
        if why is None:
            v.set_mode(self.modes.land)
        return why

    def land_speed_m_s(self, v: StubVehicle) -> float:
        raise NotImplementedError

    # setpoints -----------------------------------------------------------------------------
    def accepts_setpoints(self, v: StubVehicle) -> bool:
        """Whether a setpoint received now is kept (PX4 keeps them in any mode)."""
        return True

    def position_target(self, pt: PositionTarget) -> tuple[PositionTarget | None, str | None, bool]:
        """What the autopilot's parser keeps of a SET_POSITION_TARGET_LOCAL_NED.

        Returns ``(target, refusal, hold)``: the fields the autopilot uses, or None with the
        reason; ``hold`` when the autopilot then stops and holds where it is (rather than
        dropping the message and keeping the previous target). PX4 reads each axis on its
        own (``src/modules/mavlink/mavlink_receiver.cpp``: an ignored field becomes NaN in
        ``trajectory_setpoint``, so position z with velocity x/y is a valid mix).
        """
        if pt.force:
            return None, "force not supported", False
        return pt, None, False

    def check_setpoint_loss(self, v: StubVehicle) -> None:
        """Called every physics step: react to a setpoint stream that stopped."""

    def setpoint_timeout(self, v: StubVehicle) -> tuple[float, float] | None:
        """``(t0, limit)``: :meth:`check_setpoint_loss` acts at the first step that starts at
        ``v.t`` with ``v.t - t0 > limit``, unless a setpoint comes first; None: it does not
        act. A flavour that overrides one overrides both (:mod:`sim_stub.fleet` steps a
        vehicle as an array row until then)."""
        return None

    def auto_disarm_delay_s(self, v: StubVehicle) -> float | None:
        """How long the vehicle stays armed on the ground before disarming itself."""
        return None

    def request_data_stream(self, v: StubVehicle, stream_id: int, rate_hz: float,
                            start: bool) -> bool:
        """REQUEST_DATA_STREAM; ``False`` when the flavour ignores it."""
        return False


    # automatic flight ---------------------------------------------------------------------
    mission_rules: MissionRules = PX4_MISSION_RULES
    streamable = STREAMABLE + PX4_ONLY_STREAMABLE
    """Message ids SET_MESSAGE_INTERVAL and REQUEST_MESSAGE may name."""
    rtl_mode: str | None = None
    """The return-to-launch mode (MAV_CMD_NAV_RETURN_TO_LAUNCH enters it)."""
    mode_rejected_result = ml.MAV_RESULT_TEMPORARILY_REJECTED
    """COMMAND_ACK of a mode-changing command whose mode cannot be entered now (PX4
    ``printRejectMode`` paths; ArduPilot's ``set_mode`` failing is FAILED)."""

    def plan(self, v: StubVehicle, name: str) -> Plan | None:
        """The plan flown in the AUTO mode ``name``, entered now."""
        return None

    def mission_rtl(self, v: StubVehicle) -> None:
        """A NAV_RETURN_TO_LAUNCH mission item was reached."""
        v.set_mode(self.rtl_mode, user=False)

    def change_speed(self, v: StubVehicle, params) -> tuple[int, str | None]:
        """MAV_CMD_DO_CHANGE_SPEED."""
        return _RESULT_UNSUPPORTED, None

    def reposition(self, v: StubVehicle, params, frame: int | None) -> tuple[int, str | None]:
        """MAV_CMD_DO_REPOSITION (``frame`` None: COMMAND_LONG, degrees in param5/6)."""
        return _RESULT_UNSUPPORTED, None


def _reposition_target(v: StubVehicle, params, frame: int | None):
    """``(north_east, alt_above_home)`` of a DO_REPOSITION, the current ones where a field is
    unset: NaN, or INT32_MAX in COMMAND_INT's x/y (MAVLink: "INT32_MAX: not set"), or
    0/0 (ArduPilot's ``Location::sanitize``). ``z`` is AMSL unless the frame is relative."""
    lat, lon, alt = params[4], params[5], params[6]
    if frame is not None:
        unset = lat >= _INT32_MAX or lon >= _INT32_MAX or (lat == 0 and lon == 0)
        lat, lon = (math.nan, math.nan) if unset else (lat * 1e-7, lon * 1e-7)
    if math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180:
        n, e, _ = v.plane.to_ned(lat, lon)
        ne = np.array([n, e], dtype=float)
    else:
        ne = v.position_ne_m
    if not math.isfinite(alt):
        alt_m = v.alt_target_m
    elif frame in (ml.MAV_FRAME_GLOBAL_RELATIVE_ALT, ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        alt_m = alt
    else:
        alt_m = alt - v.home.alt_m
    return ne, max(0.0, float(alt_m))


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


def flavour_for(autopilot: str, frame: str) -> Flavour:
    """The flavour of a profile's ``autopilot`` and ``frame``."""
    if autopilot == "px4":
        return Px4Flavour(frame)
    if autopilot == "stub":
        return StubFlavour(frame)
    if autopilot == "ardupilot":
        return ArduRoverFlavour(frame) if frame == "rover" else ArduCopterFlavour(frame)
    raise ValueError(f"unknown autopilot {autopilot!r}")
