"""gfmav.mavlink: mode tables against pymavlink's, geodetic conversion, the sans-I/O codec."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink import mavutil

from gfmav.mavlink.codec import (
    Codec,
    mavlink2,
    param_from_wire,
    param_to_wire,
    position_target_fields,
    position_target_type_mask,
    quaternion_from_tilt,
    tilt_from_quaternion,
)
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.mavlink.modes import (
    ARDUCOPTER,
    ARDUROVER,
    PX4_MULTIROTOR,
    CopterMode,
    RoverMode,
    mode_table,
    px4_custom_mode,
    px4_split,
)


def test_px4_custom_mode_packs_main_and_sub_mode_like_pymavlink():
    for _, main, sub in mavutil.px4_map.values():
        assert px4_split(px4_custom_mode(main, sub)) == (main, sub)
    assert PX4_MULTIROTOR.custom_mode("OFFBOARD") == 6 << 16
    assert PX4_MULTIROTOR.custom_mode("HOLD") == (4 << 16) | (3 << 24)
    assert PX4_MULTIROTOR.custom_mode("AUTO.LAND") == (4 << 16) | (6 << 24)
    assert PX4_MULTIROTOR.custom_mode("posctl") == 3 << 16
    assert PX4_MULTIROTOR.command_params("OFFBOARD") == (1.0, 6.0, 0.0)


def test_ardupilot_mode_numbers_match_the_dialect_enums():
    copter = {e.name.removeprefix("COPTER_MODE_"): k
              for k, e in mavlink2.enums["COPTER_MODE"].items() if "ENUM_END" not in e.name}
    rover = {e.name.removeprefix("ROVER_MODE_"): k
             for k, e in mavlink2.enums["ROVER_MODE"].items() if "ENUM_END" not in e.name}
    assert {m.name: int(m) for m in CopterMode} == copter
    assert {m.name: int(m) for m in RoverMode} == rover
    assert ARDUCOPTER.custom_mode(ARDUCOPTER.external) == 4
    assert ARDUROVER.custom_mode(ARDUROVER.external) == 15
    assert ARDUCOPTER.command_params("BRAKE") == (1.0, 17.0, 0.0)
    assert mode_table("stub", "multirotor") is PX4_MULTIROTOR
    with pytest.raises(KeyError):
        ARDUCOPTER.custom_mode("OFFBOARD")


def test_geodetic_round_trip_and_scale():
    plane = LocalTangentPlane(GeoPoint(47.397742, 8.545594, 488.0))
    n, e, d = np.array([0.0, 123.4, -500.0]), np.array([0.0, -77.0, 250.0]), np.array([0, -5, 3.0])
    lat, lon, alt = plane.to_geodetic(n, e, d)
    n2, e2, d2 = plane.to_ned(lat, lon, alt)
    np.testing.assert_allclose([n2, e2, d2], [n, e, d], atol=1e-6)
    # one arc-minute of latitude is about one nautical mile
    north, _, _ = plane.to_ned(47.397742 + 1 / 60, 8.545594, 488.0)
    assert abs(north - 1853.0) < 5.0
    # 1e-7 deg (the wire's resolution) is about a centimetre
    lat1, lon1, _ = plane.to_geodetic(10.0, 10.0)
    n3, e3, _ = plane.to_ned(round(lat1 * 1e7) / 1e7, round(lon1 * 1e7) / 1e7)
    assert abs(n3 - 10.0) < 0.02 and abs(e3 - 10.0) < 0.02
    with pytest.raises(ValueError):
        GeoPoint(91.0, 0.0)


def test_codec_counts_garbage_bad_crc_truncated_and_unknown_ids():
    tx, rx = Codec(255, 190), Codec(1, 1)
    good = tx.encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(good)
    unknown[7:10] = (60000).to_bytes(3, "little")   # msgid no dialect has
    d = rx.decode(b"\x00garbage" + bytes(bad_crc) + good)
    assert len(d.messages) == 1 and d.bad_frames >= 2
    assert rx.decode(good[:7]).truncated == 7
    assert len(rx.decode(good).messages) == 1        # the truncated frame was dropped
    d = rx.decode(bytes(unknown))
    assert d.unknown == [60000] and not d.messages
    for junk in (bytes(range(256)), b"\xfd" * 300, b"\xfe\xff" * 100):
        rx.decode(junk)
    assert len(rx.decode(good).messages) == 1


def test_type_mask_helpers_round_trip():
    mask = position_target_type_mask(vel_ne=True, vel_d=True, yaw=True)
    assert mask == 0b1001_1100_0111      # x y z, ax ay az, yaw rate ignored
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, mask, 9, 9, 9, 1.0, 2.0, 0.5, 7, 7, 7, 0.3, 0)
    pt = position_target_fields(msg)
    assert pt.pos_ne is None and pt.acc_ne is None and pt.pos_d is None
    assert pt.vel_ne == (1.0, 2.0) and pt.vel_d == 0.5 and pt.yaw_rad == pytest.approx(0.3)
    half = position_target_type_mask(pos_ne=True) | 2      # east ignored: the pair is unused
    msg.type_mask = half
    assert position_target_fields(msg).pos_ne is None


def test_tilt_quaternion_convention():
    q = quaternion_from_tilt(0.2, -0.1)
    assert tilt_from_quaternion(q) == pytest.approx((0.2, -0.1))
    roll, pitch = -0.1, -0.2      # tilt_e = roll, tilt_n = -pitch
    w, x, y, z = q
    assert math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)) == pytest.approx(roll)
    assert math.asin(2 * (w * y - z * x)) == pytest.approx(pitch)


def test_param_encodings_px4_bytewise_and_ardupilot_cast():
    wire = param_to_wire(5, mavlink2.MAV_PARAM_TYPE_INT32, bytewise=True)
    assert struct.pack("<f", wire) == struct.pack("<i", 5)
    assert param_from_wire(wire, mavlink2.MAV_PARAM_TYPE_INT32, bytewise=True) == 5
    assert param_to_wire(10, mavlink2.MAV_PARAM_TYPE_INT8, bytewise=False) == 10.0
    assert param_from_wire(10.0, mavlink2.MAV_PARAM_TYPE_INT8, bytewise=False) == 10
    assert param_to_wire(1.5, mavlink2.MAV_PARAM_TYPE_REAL32, bytewise=True) == 1.5
