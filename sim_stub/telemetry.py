"""The stub's telemetry a ground station expects beside position and attitude.

Each function builds one message from a :class:`sim_stub.vehicle.StubVehicle`'s state, as
the vehicle's ``_BUILDERS`` table builds the others; streams, rates and SET_MESSAGE_INTERVAL
are the vehicle's and its flavour's (see ``streams_at_start`` and ``stream_groups`` in
:mod:`sim_stub.flavours`). Field meanings follow PX4's ``src/modules/mavlink/streams/*.hpp``
(ATTITUDE_QUATERNION.hpp, ALTITUDE.hpp, VFR_HUD.hpp, BATTERY_STATUS.hpp, SYSTEM_TIME.hpp,
ODOMETRY.hpp) and ArduPilot's ``GCS_Common.cpp`` senders of the same messages.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.codec import quaternion_from_euler
from sim_stub.flavours import Behaviour

if TYPE_CHECKING:
    from sim_stub.vehicle import StubVehicle

__all__ = ["attitude_quaternion", "altitude", "vfr_hud", "battery_status", "system_time",
           "odometry", "mission_current", "BATTERY_CELLS", "CELL_FULL_MV"]

BATTERY_CELLS = 4
CELL_FULL_MV = 4200
"""A full 4S battery that never drains (PX4 SITL's simulated battery is a 4S pack)."""
_HOVER_THROTTLE_PCT = 50


def _euler(v: StubVehicle) -> tuple[float, float, float]:
    tilt_n, tilt_e = v._tilt()
    return float(tilt_e), float(-tilt_n), float(v.yaw_rad)


def attitude_quaternion(v: StubVehicle):
    """The attitude of ATTITUDE as a quaternion ``[w, x, y, z]``; no body rates (the stub's
    attitude follows the model without rate states)."""
    q = quaternion_from_euler(*_euler(v))
    return ml.MAVLink_attitude_quaternion_message(v._time_boot_ms(), *q, 0.0, 0.0, 0.0,
                                                  [0.0, 0.0, 0.0, 0.0])


def altitude(v: StubVehicle):
    """ALTITUDE over flat ground at home's altitude: monotonic = AMSL = home + relative;
    local (up) = relative = terrain = bottom clearance."""
    amsl = v.plane.origin.alt_m + v.alt_m
    return ml.MAVLink_altitude_message(int(round(v.t * 1e6)), amsl, amsl, v.alt_m, v.alt_m,
                                       v.alt_m, v.alt_m)


def vfr_hud(v: StubVehicle):
    """No wind: airspeed = ground speed; heading in whole degrees 0..359; throttle 0 when
    disarmed, else a hover throttle (the stub has no thrust model); alt AMSL; climb m/s."""
    speed = float(np.hypot(*v.velocity_ne_m_s))
    heading = int(round(math.degrees(v.yaw_rad))) % 360
    throttle = _HOVER_THROTTLE_PCT if v.armed else 0
    return ml.MAVLink_vfr_hud_message(speed, speed, heading, throttle,
                                      v.plane.origin.alt_m + v.alt_m, v.alt_rate_m_s)


def battery_status(v: StubVehicle):
    """One full LiPo, cell voltages in mV (unused cells UINT16_MAX), current and consumption
    unknown (-1), 100 % remaining, charge state OK."""
    cells = [CELL_FULL_MV] * BATTERY_CELLS + [65535] * (10 - BATTERY_CELLS)
    return ml.MAVLink_battery_status_message(
        0, ml.MAV_BATTERY_FUNCTION_ALL, ml.MAV_BATTERY_TYPE_LIPO, 32767, cells, -1, -1, -1,
        100, 0, ml.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0)


def system_time(v: StubVehicle):
    """UNIX time of the vehicle's clock: the wall time it was created plus simulated time."""
    return ml.MAVLink_system_time_message(int(round((v.unix_boot_s + v.t) * 1e6)),
                                          v._time_boot_ms())


def odometry(v: StubVehicle):
    """PX4's ODOMETRY.hpp: pose in MAV_FRAME_LOCAL_NED (relative to home), velocity in the
    body frame (MAV_FRAME_BODY_FRD), covariances unknown (NaN first element)."""
    roll, pitch, yaw = _euler(v)
    q = quaternion_from_euler(roll, pitch, yaw)
    p = v.local_position_ne_m
    vel_ned = np.array([*v.velocity_ne_m_s, -v.alt_rate_m_s])
    vel_body = _rotation(roll, pitch, yaw).T @ vel_ned
    nan21 = [math.nan] + [0.0] * 20
    return ml.MAVLink_odometry_message(
        int(round(v.t * 1e6)), ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_BODY_FRD, float(p[0]),
        float(p[1]), -v.alt_m, q, *(float(c) for c in vel_body), 0.0, 0.0, 0.0, nan21, nan21,
        0, ml.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def mission_current(v: StubVehicle):
    """MISSION_CURRENT with the MAVLink 2 extensions MAVSDK's mission plugin reads:
    ``total``, ``mission_state`` (PX4 ``MavlinkMissionManager::get_mission_state``: no
    mission, not started, active in the mission mode, paused outside it, complete) and
    ``mission_mode`` (1: in the mission mode, 2: suspended)."""
    total = v.missions.count(0)
    in_mission = v.behaviour is Behaviour.AUTO and v.mode != v.flavour.rtl_mode
    empty = total <= (1 if v.missions.rules.home_at_zero else 0)
    if empty:
        state = ml.MISSION_STATE_NO_MISSION
    elif v.mission_complete:
        state = ml.MISSION_STATE_COMPLETE
    elif in_mission:
        state = ml.MISSION_STATE_ACTIVE
    elif v.mission_reached:
        state = ml.MISSION_STATE_PAUSED
    else:
        state = ml.MISSION_STATE_NOT_STARTED
    return ml.MAVLink_mission_current_message(v.mission_seq, total, state,
                                              1 if in_mission else 2)


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-NED rotation of ZYX Euler angles."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp]])
