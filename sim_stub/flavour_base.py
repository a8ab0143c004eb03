"""The rule machinery every autopilot flavour shares (:mod:`sim_stub.flavours`).

Holds :class:`Flavour`, the base class whose methods the vehicle asks (with the answers PX4
and ArduPilot agree on, or that a subclass replaces), and what a flavour is made of: its
parameters (:class:`ParamSpec`), its UDP port layout (:class:`PortLayout`, :data:`PX4_PORTS`,
:data:`ARDUPILOT_PORTS`), its GPS receiver (:class:`GpsReport`), the messages the stub can
stream (:data:`STREAMABLE`), and the DO_REPOSITION target both autopilots compute alike.

May import :mod:`gfmav.mavlink`, :mod:`sim_stub.mission`, :mod:`sim_stub.modes` and
:mod:`sim_stub.navigator`; :mod:`sim_stub.vehicle` only under ``TYPE_CHECKING``. Not the
flavours themselves (:mod:`sim_stub.flavour_px4`, :mod:`sim_stub.flavour_ardupilot`) nor
:mod:`sim_stub.flavours`: they import this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gfmav.mavlink.codec import PositionTarget
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import (
    MAV_MODE_FLAG_AUTO_ENABLED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_GUIDED_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_MODE_FLAG_STABILIZE_ENABLED,
    ModeTable,
)
from sim_stub.mission import PX4_MISSION_RULES, MissionRules
from sim_stub.modes import Behaviour
from sim_stub.navigator import Plan

if TYPE_CHECKING:
    from sim_stub.vehicle import StubVehicle

__all__ = [
    "ParamSpec", "PortLayout", "GpsReport", "Flavour", "PX4_PORTS", "ARDUPILOT_PORTS",
    "STREAMABLE", "PX4_ONLY_STREAMABLE",
]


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
