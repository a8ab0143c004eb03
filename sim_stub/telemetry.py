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
from gfmav.vehicle import GRAVITY_M_S2
from sim_stub.modes import Behaviour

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


class TelemetryStreams:
    """The streams of :class:`sim_stub.vehicle.StubVehicle` (a mixin): each message due at a
    physics step is built from the vehicle's state and queued on its ``outbox``."""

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
        return mission_current(self)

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
        ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
        ml.MAVLINK_MSG_ID_ALTITUDE: altitude,
        ml.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
        ml.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
        ml.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
        ml.MAVLINK_MSG_ID_ODOMETRY: odometry,
        ml.MAVLINK_MSG_ID_MISSION_CURRENT: mission_current,
    }


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
