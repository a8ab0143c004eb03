"""MAVLink 2 as a codec with no socket: bytes in, messages out, and back.

pymavlink's generated dialect (``pymavlink.dialects.v20.ardupilotmega``, a superset of
``common``) is used directly, never ``mavutil`` and never a connection object: a packet is
data until a transport sends it. Importing this module switches no global dialect.

Besides the codec, this module holds the small bits of MAVLink semantics that both the
vehicle stub and the live runtime need: SET_POSITION_TARGET_LOCAL_NED ``type_mask`` bits,
SET_ATTITUDE_TARGET bits, quaternion <-> Euler <-> tilt conversion (``tilt_n = -pitch``,
``tilt_e = roll``, SPEC §4), and PARAM_VALUE encodings (PX4 bytewise, ArduPilot C cast).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntFlag

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gfmav.mavlink.signing import Signing

__all__ = [
    "mavlink2", "Codec", "Decoded", "PositionTargetMask", "AttitudeTargetMask",
    "PositionTarget", "position_target_fields", "position_target_type_mask",
    "copter_guided_target", "rover_guided_target",
    "quaternion_from_euler", "euler_from_quaternion", "tilt_from_quaternion",
    "quaternion_from_tilt", "param_to_wire", "param_from_wire", "PARAM_TYPE_INT",
    "MAV_COMP_ID_AUTOPILOT1", "message_target",
]

MAV_COMP_ID_AUTOPILOT1 = 1

_HEADER_LEN_V1 = 6


@dataclass
class Decoded:
    """What one call of :meth:`Codec.decode` found."""

    messages: list = field(default_factory=list)
    """Well-formed messages of the dialect, in arrival order."""
    bad_frames: int = 0
    """Garbage, bad CRC, bad length or bad flags (pymavlink's ``BAD_DATA``)."""
    unknown: list = field(default_factory=list)
    """Message ids that passed framing but are not in the dialect."""
    truncated: int = 0
    """Bytes of an unfinished frame left at the end of a datagram (then discarded)."""
    rejected: list = field(default_factory=list)
    """``(reason, message)`` of well-formed frames the codec's signing refused
    (:data:`gfmav.mavlink.signing.REJECTS`)."""


class Codec:
    """One MAVLink 2 endpoint's encoder and decoder (own sequence number and parse buffer).

    Parameters
    ----------
    system_id, component_id : int
        Source ids stamped on every encoded message.
    signing : gfmav.mavlink.signing.Signing, optional
        Sign every encoded frame and pass on only frames that :meth:`Signing.check` accepts
        (the others are in :attr:`Decoded.rejected`). Settable later (SETUP_SIGNING).
    """

    def __init__(self, system_id: int, component_id: int = MAV_COMP_ID_AUTOPILOT1,
                 signing: Signing | None = None):
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"system id must be 1..255 and component id 0..255, "
                             f"got {system_id}/{component_id}")
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # a parser of its own that never holds the key: pymavlink's signature check would
        # run before ours, in the wrong order (gfmav.mavlink.signing)
        self._rx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True
        self.signing = signing

    @property
    def signing(self) -> Signing | None:
        return self._signing

    @signing.setter
    def signing(self, signing: Signing | None) -> None:
        self._signing = signing
        s = self.mav.signing
        s.secret_key = None if signing is None else signing.key
        s.sign_outgoing = signing is not None
        s.link_id = 0 if signing is None else signing.link_id

    @property
    def system_id(self) -> int:
        return self.mav.srcSystem

    @property
    def component_id(self) -> int:
        return self.mav.srcComponent

    def encode(self, msg) -> bytes:
        """Pack one message as a MAVLink 2 frame (signed with :attr:`signing`) and advance the
        sequence number."""
        if self._signing is not None:
            self.mav.signing.timestamp = self._signing.next_timestamp()
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        return bytes(buf)

    def decode(self, data: bytes, datagram: bool = True) -> Decoded:
        """Parse bytes into messages, never raising on bad input.

        With ``datagram=True`` (UDP) a frame cannot continue in the next packet, so the
        bytes of an unfinished frame are counted as ``truncated`` and dropped; otherwise
        (a byte stream) they wait for more data.
        """
        out = Decoded()
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises assorted errors on hostile input
            out.bad_frames += 1
            self._reset()
            return out
        for m in msgs:
            mid = m.get_msgId()
            if mid == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
                out.bad_frames += 1
            elif mid == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
                out.unknown.append(_unknown_id(m))
            elif self._signing is not None and \
                    (reason := self._signing.check(bytes(m.get_msgbuf()), mid)) is not None:
                out.rejected.append((reason, m))
            else:
                out.messages.append(m)
        if datagram and self._rx.buf_len() > 0:
            out.truncated = self._rx.buf_len()
            self._reset()
        return out

    def _reset(self) -> None:
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = _HEADER_LEN_V1 + 2
        self._rx.have_prefix_error = False


def _unknown_id(m) -> int:
    try:
        return int(m.get_type().split("_", 1)[1])
    except (ValueError, IndexError):
        return -1


def message_target(msg) -> tuple[int | None, int | None]:
    """``(target_system, target_component)`` of a message, ``None`` where it has no such field."""
    return getattr(msg, "target_system", None), getattr(msg, "target_component", None)


class PositionTargetMask(IntFlag):
    """``POSITION_TARGET_TYPEMASK``: a set bit means the field is ignored."""

    X_IGNORE = 1
    Y_IGNORE = 2
    Z_IGNORE = 4
    VX_IGNORE = 8
    VY_IGNORE = 16
    VZ_IGNORE = 32
    AX_IGNORE = 64
    AY_IGNORE = 128
    AZ_IGNORE = 256
    FORCE_SET = 512
    YAW_IGNORE = 1024
    YAW_RATE_IGNORE = 2048


class AttitudeTargetMask(IntFlag):
    """``ATTITUDE_TARGET_TYPEMASK``: a set bit means the field is ignored."""

    BODY_ROLL_RATE_IGNORE = 1
    BODY_PITCH_RATE_IGNORE = 2
    BODY_YAW_RATE_IGNORE = 4
    THRUST_BODY_SET = 32
    THROTTLE_IGNORE = 64
    ATTITUDE_IGNORE = 128


@dataclass(frozen=True)
class PositionTarget:
    """The fields of a SET_POSITION_TARGET_LOCAL_NED that its ``type_mask`` says are used.

    A horizontal pair (north, east) counts as given only when neither of its two bits is
    set: the formation is planar, a half-given pair has no meaning for it.
    """

    pos_ne: tuple[float, float] | None = None
    """North, east position, m."""
    pos_d: float | None = None
    """Down position, m."""
    vel_ne: tuple[float, float] | None = None
    """North, east velocity, m/s."""
    vel_d: float | None = None
    """Down velocity, m/s."""
    acc_ne: tuple[float, float] | None = None
    """North, east acceleration, m/s²."""
    acc_d: float | None = None
    """Down acceleration, m/s²."""
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    force: bool = False
    """``FORCE_SET``: the acceleration fields are a force (not simulated by the stub)."""

    def used_values(self) -> list[float]:
        """Every number the setpoint asks for (to check for NaN/inf)."""
        vals: list[float] = []
        for pair in (self.pos_ne, self.vel_ne, self.acc_ne):
            if pair is not None:
                vals.extend(pair)
        for v in (self.pos_d, self.vel_d, self.acc_d, self.yaw_rad, self.yaw_rate_rad_s):
            if v is not None:
                vals.append(v)
        return vals

    @property
    def empty(self) -> bool:
        return not self.used_values()


def position_target_fields(msg) -> PositionTarget:
    """Decode the used fields of a SET_POSITION_TARGET_LOCAL_NED (or POSITION_TARGET_LOCAL_NED)."""
    m = int(msg.type_mask)
    M = PositionTargetMask

    def pair(bx, by, x, y):
        return None if (m & bx) or (m & by) else (float(x), float(y))

    def one(b, v):
        return None if m & b else float(v)

    return PositionTarget(
        pos_ne=pair(M.X_IGNORE, M.Y_IGNORE, msg.x, msg.y),
        pos_d=one(M.Z_IGNORE, msg.z),
        vel_ne=pair(M.VX_IGNORE, M.VY_IGNORE, msg.vx, msg.vy),
        vel_d=one(M.VZ_IGNORE, msg.vz),
        acc_ne=pair(M.AX_IGNORE, M.AY_IGNORE, msg.afx, msg.afy),
        acc_d=one(M.AZ_IGNORE, msg.afz),
        yaw_rad=one(M.YAW_IGNORE, msg.yaw),
        yaw_rate_rad_s=one(M.YAW_RATE_IGNORE, msg.yaw_rate),
        force=bool(m & M.FORCE_SET),
    )


def position_target_type_mask(*, pos_ne: bool = False, pos_d: bool = False,
                              vel_ne: bool = False, vel_d: bool = False,
                              acc_ne: bool = False, acc_d: bool = False,
                              yaw: bool = False, yaw_rate: bool = False) -> int:
    """A ``type_mask`` that uses exactly the named fields and ignores every other one."""
    M = PositionTargetMask
    mask = 0
    for used, bits in ((pos_ne, M.X_IGNORE | M.Y_IGNORE), (pos_d, M.Z_IGNORE),
                       (vel_ne, M.VX_IGNORE | M.VY_IGNORE), (vel_d, M.VZ_IGNORE),
                       (acc_ne, M.AX_IGNORE | M.AY_IGNORE), (acc_d, M.AZ_IGNORE),
                       (yaw, M.YAW_IGNORE), (yaw_rate, M.YAW_RATE_IGNORE)):
        if not used:
            mask |= int(bits)
    return mask


def _groups(pt: PositionTarget) -> tuple[bool, bool, bool]:
    """Whether position, velocity and acceleration are each given in all three axes."""
    return (pt.pos_ne is not None and pt.pos_d is not None,
            pt.vel_ne is not None and pt.vel_d is not None,
            pt.acc_ne is not None and pt.acc_d is not None)


def copter_guided_target(pt: PositionTarget) -> tuple[str | None, PositionTarget]:
    """What ArduCopter's GUIDED mode makes of a SET_POSITION_TARGET_LOCAL_NED.

    ``ArduCopter/GCS_MAVLink_Copter.cpp`` (``handle_message_set_position_target_local_ned``)
    treats position, velocity and acceleration each as one group of three axes, ignored as a
    whole as soon as any one of its bits is set; it then accepts exactly four combinations
    (position+velocity[+acceleration], velocity[+acceleration], acceleration, position) and
    answers anything else, or a force setpoint, with ``mode_guided.init(true)``: the copter
    stops and holds where it is. A velocity group with a NaN or a component above 1000 m/s
    (``sane_vel_or_acc_vector``) is refused the same way.

    Returns
    -------
    (submode, target)
        ``submode`` is ``"posvelaccel"``, ``"velaccel"``, ``"accel"``, ``"pos"`` or None (held);
        ``target`` keeps only the groups ArduCopter uses.
    """
    pos, vel, acc = _groups(pt)
    if pt.force and acc:
        return None, PositionTarget()
    if vel and not all(math.isfinite(x) and abs(x) <= 1000.0 for x in (*pt.vel_ne, pt.vel_d)):
        return None, PositionTarget()
    keep = dict(yaw_rad=pt.yaw_rad, yaw_rate_rad_s=pt.yaw_rate_rad_s)
    if pos:
        keep.update(pos_ne=pt.pos_ne, pos_d=pt.pos_d)
    if vel:
        keep.update(vel_ne=pt.vel_ne, vel_d=pt.vel_d)
    if acc and (vel or not pos):
        keep.update(acc_ne=pt.acc_ne, acc_d=pt.acc_d)
    if pos and vel:
        return "posvelaccel", PositionTarget(**keep)
    if vel:
        return "velaccel", PositionTarget(**keep)
    if acc and not pos:
        return "accel", PositionTarget(**keep)
    if pos and not acc:
        return "pos", PositionTarget(**keep)
    return None, PositionTarget()


def rover_guided_target(pt: PositionTarget) -> tuple[str | None, PositionTarget]:
    """What ArduRover's GUIDED mode makes of a SET_POSITION_TARGET_LOCAL_NED.

    ``Rover/GCS_MAVLink_Rover.cpp``: the groups are read as in Copter; a message whose
    acceleration is not ignored is dropped ("acceleration must be ignored"); a position is
    driven to; otherwise a velocity (all three axes given, as in Copter) becomes a speed and
    heading. Returns ``(submode, target)``
    with ``submode`` ``"pos"``, ``"vel"`` or None (dropped: the previous target stays).
    """
    pos, vel, acc = _groups(pt)
    if acc:
        return None, PositionTarget()
    if pos:
        return "pos", PositionTarget(pos_ne=pt.pos_ne, pos_d=pt.pos_d, yaw_rad=pt.yaw_rad)
    if vel:
        return "vel", PositionTarget(vel_ne=pt.vel_ne, yaw_rad=pt.yaw_rad)
    return None, PositionTarget()


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """``[w, x, y, z]`` of a ZYX (yaw, pitch, roll) rotation, MAVLink's attitude convention."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


def euler_from_quaternion(q) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` rad of a ``[w, x, y, z]`` quaternion (normalised first).

    Raises
    ------
    ValueError
        When the quaternion is not finite or has zero norm.
    """
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"not a rotation quaternion: {list(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def tilt_from_quaternion(q) -> tuple[float, float]:
    """``(tilt_n, tilt_e)`` rad of an attitude quaternion: ``tilt_n = -pitch``, ``tilt_e = roll``.

    With yaw 0, nose north, pitching down (negative pitch) accelerates north and rolling
    right (positive roll) accelerates east.
    """
    roll, pitch, _ = euler_from_quaternion(q)
    return -pitch, roll


def quaternion_from_tilt(tilt_n_rad: float, tilt_e_rad: float, yaw_rad: float = 0.0) -> list[float]:
    """The attitude quaternion of a tilt setpoint (inverse of :func:`tilt_from_quaternion`)."""
    return quaternion_from_euler(tilt_e_rad, -tilt_n_rad, yaw_rad)


PARAM_TYPE_INT = {
    1: ("<B", "<I"), 2: ("<b", "<i"), 3: ("<H", "<I"), 4: ("<h", "<i"),
    5: ("<I", "<I"), 6: ("<i", "<i"),
}
"""``MAV_PARAM_TYPE`` integer types (UINT8..INT32) and their struct formats."""
MAV_PARAM_TYPE_REAL32 = 9


def param_to_wire(value: float, param_type: int, bytewise: bool) -> float:
    """The float that PARAM_VALUE / PARAM_SET carries for a parameter value.

    PX4 copies an integer's bytes into the float (``bytewise``); ArduPilot casts it.
    """
    if param_type not in PARAM_TYPE_INT:
        return float(value)
    if not bytewise:
        return float(int(value))
    fmt, wide = PARAM_TYPE_INT[param_type]
    raw = struct.pack(fmt, int(value))
    raw = raw + bytes(4 - len(raw))
    return struct.unpack("<f", raw)[0]


def param_from_wire(wire: float, param_type: int, bytewise: bool) -> float | int:
    """The parameter value a PARAM_SET / PARAM_VALUE float stands for (inverse of
    :func:`param_to_wire`)."""
    if param_type not in PARAM_TYPE_INT:
        return float(wire)
    if not bytewise:
        if not math.isfinite(wire):
            raise ValueError(f"integer parameter sent as {wire!r}")
        return int(round(wire))
    fmt, _ = PARAM_TYPE_INT[param_type]
    raw = struct.pack("<f", wire)
    size = struct.calcsize(fmt)
    return struct.unpack(fmt, raw[:size])[0]
