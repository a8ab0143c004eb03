"""The stub as the MAVLink ecosystem meets PX4 and ArduPilot: MAVSDK's shipped offboard example,
a second sortie after auto-disarm, message intervals, PROTOCOL_VERSION, GPS_RAW_INT, MAVLink FTP
and the SYS_STATUS geofence bits. Each behaviour follows the autopilot source named in
``sim_stub.flavours`` / ``sim_stub.vehicle`` / ``sim_stub.mavlink_extras``."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct
import time

import pytest
from pymavlink.generator.mavcrc import x25crc

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import ARDUCOPTER, PX4_MULTIROTOR
from sim_stub.cli import add_vehicle
from sim_stub.flavours import ArduCopterFlavour, ArduRoverFlavour
from sim_stub.mavlink_extras import FTP_ACK, FTP_NAK
from sim_stub.server import StubServer
from sim_stub.vehicle import DEFAULT_ORIGIN, StubVehicle

from .conftest import free_ports

pytestmark = pytest.mark.timeout(90)

PROTOCOL_VERSION = 300
SET_INTERVAL = ml.MAV_CMD_SET_MESSAGE_INTERVAL
GPS = ml.MAVLINK_MSG_ID_GPS_RAW_INT
SYS = ml.MAVLINK_MSG_ID_SYS_STATUS
ATT = ml.MAVLINK_MSG_ID_ATTITUDE


def cmd(command, *p):
    return ml.MAVLink_command_long_message(1, 1, command, 0, *(list(p) + [0.0] * (7 - len(p))))


def acks(out, command):
    return [m.result for m in out if m.get_type() == "COMMAND_ACK" and m.command == command]


def count(f, msg_type: str, seconds: float) -> int:
    """How many ``msg_type`` the vehicle sends in the next ``seconds`` of simulated time."""
    f.drain()
    f.vehicle.advance(seconds)
    return sum(m.get_type() == msg_type for m in f.drain())


def sends(f, msg_type: str, hz: float, seconds: float = 2.0) -> bool:
    """``msg_type`` comes at ``hz`` (to one message: a stream (re)started in the window sends
    its first message at once, as PX4 and ArduPilot do)."""
    n = count(f, msg_type, seconds)
    return abs(n - hz * seconds) <= 1 if hz > 0 else n == 0


def udp_stub(profile, name="multirotor_velocity", speedup=1.0, autopilot=None):
    prof = profile(name)
    if autopilot is not None:
        prof = dataclasses.replace(prof, autopilot=autopilot)
    span = 41 if prof.autopilot != "ardupilot" else 6
    base = free_ports(1, span=span)
    server = StubServer(speedup=speedup)
    vehicle = add_vehicle(server, prof, 0, base_port=base)
    return server, vehicle, base


# --- 1. MAVSDK's offboard example: one setpoint, then start() ---------------------------------

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FixType, FlightMode, TelemetryAsync
except ImportError:          # the MAVSDK tests are skipped, the others still run
    Mavsdk = None

needs_mavsdk = pytest.mark.skipif(Mavsdk is None, reason="mavsdk (>= 4) is not installed")
SPEEDUP = 2.0


async def first(gen_fn, cond, timeout: float, what: str):
    """The first value of the subscription ``gen_fn()`` satisfying ``cond`` (real seconds)."""
    async def scan():
        async for value in gen_fn():
            if cond(value):
                return value
    try:
        return await asyncio.wait_for(scan(), timeout)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


async def connect(port: int):
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    m = Mavsdk(cfg)
    await m.__aenter__()
    await m.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await m.first_autopilot(timeout_s=10.0)
    assert system is not None
    return m, system


@needs_mavsdk
def test_mavsdk_offboard_velocity_example_as_shipped_is_accepted_and_flies(profile, stub_thread):
    """MAVSDK-Python's ``examples/offboard_velocity_ned.py`` step by step: arm on the ground,
    send ONE setpoint, ``offboard.start()`` at once, then its first legs, "go up 2 m/s" and
    "go North 2 m/s, turn to face East", 4 s each, and ``offboard.stop()``. The example's
    ``asyncio.sleep(4)`` waits 4 s of the stub's simulated time here, whatever the load.
    (Its further legs only repeat these.)"""
    server, vehicle, base = udp_stub(profile, speedup=SPEEDUP)
    stub = stub_thread(server)
    trace = []

    def sample(label):
        trace.append((label, *stub.call(lambda: (vehicle.mode, vehicle.alt_m,
                                                 *vehicle.local_position_ne_m))))

    async def run():
        m, system = await connect(base)
        try:
            action, off, tel = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
            await first(tel.subscribe_health,
                        lambda h: h.is_global_position_ok and h.is_home_position_ok, 20,
                        "global position estimate OK")
            await action.arm()                                     # "-- Arming"
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))  # initial setpoint
            await off.start()                                      # must not raise OffboardError
            sample("started")
            legs = [((0.0, 0.0, -2.0, 0.0), 4), ((2.0, 0.0, 0.0, 90.0), 4)]
            for (n, e, d, yaw), seconds in legs:
                await off.set_velocity_ned(VelocityNedYaw(n, e, d, yaw))
                t0 = vehicle.t
                while vehicle.t - t0 < seconds:
                    await asyncio.sleep(0.02)
                sample((n, e, d))
            await off.stop()                                       # "-- Stopping offboard"
            await first(tel.subscribe_flight_mode, lambda f: f == FlightMode.HOLD, 5, "hold")
        finally:
            await m.__aexit__(None, None, None)

    asyncio.run(run())
    assert [t[1] for t in trace] == ["OFFBOARD"] * 3, trace
    _, up, north = trace                                      # (label, mode, alt, n, e)
    assert up[2] > 3.0, trace                                 # climbed at 2 m/s for 4 s
    assert north[3] - up[3] > 4.0 and abs(north[4] - up[4]) < 0.5, trace  # then went north
    assert vehicle.yaw_rad == pytest.approx(math.pi / 2)      # facing east
    assert vehicle.counters.failsafes == 0 and vehicle.counters.internal_errors == 0


@needs_mavsdk
def test_mavsdk_gps_info_and_raw_gps_update_from_gps_raw_int(profile, stub_thread):
    server, vehicle, base = udp_stub(profile, speedup=2.0)
    stub_thread(server)

    async def run():
        m, system = await connect(base)
        try:
            tel = TelemetryAsync(system)
            info = await first(tel.subscribe_gps_info, lambda g: g.num_satellites > 0, 10,
                               "gps_info")
            assert (info.num_satellites, info.fix_type) == (10, FixType.FIX_3D)
            stamps = set()
            async for raw in tel.subscribe_raw_gps():
                stamps.add(raw.timestamp_us)
                if len(stamps) >= 3:
                    break
            return raw
        finally:
            await m.__aexit__(None, None, None)

    raw = asyncio.run(run())
    lat, lon = vehicle._geodetic(*vehicle.position_ne_m)
    assert (raw.latitude_deg, raw.longitude_deg) == (pytest.approx(lat, abs=1e-6),
                                                     pytest.approx(lon, abs=1e-6))
    assert raw.hdop == pytest.approx(0.7) and raw.vdop == pytest.approx(1.1)


# --- 2. a second sortie: arm -> takeoff -> land -> auto-disarm -> arm again --------------------

def test_px4_second_sortie_arms_again_after_landing_and_auto_disarm(profile, client, stub_thread):
    server, vehicle, base = udp_stub(profile, speedup=8.0)
    stub_thread(server)
    c = client(base)
    armed = ml.MAV_MODE_FLAG_SAFETY_ARMED
    loiter = PX4_MULTIROTOR.custom_mode("AUTO.LOITER")
    c.recv("HEARTBEAT")
    for sortie in range(2):
        assert c.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ml.MAV_RESULT_ACCEPTED, sortie
        c.recv("HEARTBEAT", cond=lambda m: m.base_mode & armed)
        assert c.command(ml.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7).result == 0
        c.recv("HEARTBEAT", 10, cond=lambda m: m.custom_mode == loiter)
        assert c.command(ml.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan).result == 0
        hb = c.recv("HEARTBEAT", 10, cond=lambda m: not m.base_mode & armed)
        # PX4 UserModeIntention::onDisarm: back to the last armable mode asked for
        assert hb.custom_mode == loiter
    assert vehicle.counters.commands_denied == 0


def test_px4_disarm_returns_to_the_last_armable_user_mode_not_a_failsafe_one(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    vel = ml.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ml.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    f.send(vel)
    assert acks(f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *PX4_MULTIROTOR.command_params("OFFBOARD"))),
                176) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
    v.advance(2.0)                                  # no more setpoints: failsafe to AUTO.LOITER
    assert v.mode == "AUTO.LOITER" and v.counters.failsafes == 1
    v.advance(9.0)                                  # COM_DISARM_PRFLT: disarms on the ground
    assert not v.armed and v.mode == "OFFBOARD"     # the user's mode, not the failsafe's
    # AUTO.LAND prevents arming; a disarm in it goes back to the last armable mode asked for
    assert acks(f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *PX4_MULTIROTOR.command_params("POSCTL"))),
                176) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan)), 21) == [0]
    assert v.mode == "AUTO.LAND"
    v.advance(10.5)                                 # not taken off: COM_DISARM_PRFLT again
    assert not v.armed and v.mode == "POSCTL"
    assert acks(f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *PX4_MULTIROTOR.command_params("AUTO.LAND"))),
                176) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [ml.MAV_RESULT_DENIED]


# --- 3. SET_MESSAGE_INTERVAL: 0 restores the default, -1 stops ---------------------------------

def test_px4_message_interval_zero_restores_the_default_and_minus_one_stops(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"), telemetry_rate_hz=10)
    f = feeder(v)
    assert sends(f, "ATTITUDE", 10) and sends(f, "GPS_RAW_INT", 8)   # 10 / 8 Hz
    assert acks(f.send(cmd(SET_INTERVAL, ATT, 20000)), 511) == [0]
    assert sends(f, "ATTITUDE", 50)
    assert acks(f.send(cmd(SET_INTERVAL, ATT, 0)), 511) == [0]
    assert sends(f, "ATTITUDE", 10)
    assert acks(f.send(cmd(SET_INTERVAL, ATT, -1)), 511) == [0]
    assert sends(f, "ATTITUDE", 0)
    assert acks(f.send(cmd(SET_INTERVAL, GPS, -1)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 0)
    assert acks(f.send(cmd(SET_INTERVAL, GPS, 0)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 8)
    # mavlink_receiver.cpp: HEARTBEAT cannot be configured, unknown streams FAILED
    assert acks(f.send(cmd(SET_INTERVAL, ml.MAVLINK_MSG_ID_HEARTBEAT, -1)), 511) == [4]
    assert sends(f, "HEARTBEAT", 1)


@pytest.mark.parametrize("flavour", [ArduCopterFlavour("multirotor"), ArduRoverFlavour("rover")],
                         ids=["copter", "rover"])
def test_ardupilot_message_interval_zero_restores_the_stream_group_rate(profile, feeder,
                                                                        flavour):
    prof = profile("rover_velocity" if flavour.frame == "rover" else "multirotor_velocity")
    v = StubVehicle(prof, flavour=flavour)
    f = feeder(v)
    # SRn_EXT_STAT defaults to 0: the default of GPS_RAW_INT is "not streamed"
    assert acks(f.send(cmd(SET_INTERVAL, GPS, 200000)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 5)
    assert acks(f.send(cmd(SET_INTERVAL, GPS, 0)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 0)
    # REQUEST_DATA_STREAM sets the group's rate (what MAVProxy does at 4 Hz) ...
    f.send(ml.MAVLink_request_data_stream_message(1, 1, ml.MAV_DATA_STREAM_EXTENDED_STATUS, 4, 1))
    assert sends(f, "GPS_RAW_INT", 4) and sends(f, "SYS_STATUS", 4)
    assert acks(f.send(cmd(SET_INTERVAL, GPS, 50000)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 20)
    # ... which interval 0 restores, and -1 stops
    assert acks(f.send(cmd(SET_INTERVAL, GPS, 0)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 4)
    assert acks(f.send(cmd(SET_INTERVAL, GPS, -1)), 511) == [0]
    assert sends(f, "GPS_RAW_INT", 0) and sends(f, "SYS_STATUS", 4)
    # HEARTBEAT's default is 1 Hz; HOME_POSITION is in no group: no default, FAILED
    assert acks(f.send(cmd(SET_INTERVAL, ml.MAVLINK_MSG_ID_HEARTBEAT, 100000)), 511) == [0]
    assert sends(f, "HEARTBEAT", 10, 1)
    assert acks(f.send(cmd(SET_INTERVAL, ml.MAVLINK_MSG_ID_HEARTBEAT, 0)), 511) == [0]
    assert sends(f, "HEARTBEAT", 1)
    assert acks(f.send(cmd(SET_INTERVAL, ml.MAVLINK_MSG_ID_HOME_POSITION, 0)), 511) == [4]


# --- 4. PROTOCOL_VERSION ------------------------------------------------------------------------

def _protocol_version(m):
    """Check the raw frame of an ``UNKNOWN_300`` (pymavlink has no PROTOCOL_VERSION) against the
    message's CRC extra and decode it."""
    frame = bytes(m.data)
    assert frame[0] == 0xFD                                          # MAVLink 2
    crc = x25crc(frame[1:-2])
    crc.accumulate([217])
    assert struct.unpack("<H", frame[-2:])[0] == crc.crc
    payload = frame[10:-2].ljust(22, b"\0")
    version, lo, hi = struct.unpack_from("<HHH", payload)
    return version, lo, hi


def test_px4_answers_protocol_version_requests_with_mavlink2(profile, client, stub_thread):
    server, vehicle, base = udp_stub(profile)
    stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    assert c.command(ml.MAV_CMD_REQUEST_MESSAGE, PROTOCOL_VERSION).result == ml.MAV_RESULT_ACCEPTED
    assert _protocol_version(c.recv("UNKNOWN_300")) == (200, 100, 200)
    assert c.command(ml.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1).result == ml.MAV_RESULT_ACCEPTED
    assert _protocol_version(c.recv("UNKNOWN_300")) == (200, 100, 200)


def test_px4_qgroundcontrol_handshake_capabilities_version_parameters_plans_and_home(
        profile, client, stub_thread):
    """QGroundControl's first requests to a PX4 vehicle (the ArduPilot flavour's are in
    ``tests/sitl/test_sitl_clients.py``, run against real ArduCopter SITL as well):
    AUTOPILOT_VERSION with MAVLink 2, MISSION_INT, COMMAND_INT, fence and rally (PX4
    ``mavlink_main.cpp`` ``get_capabilities``), PROTOCOL_VERSION 2.0, every parameter, an
    empty plan of each type (PX4 keeps home out of the mission) and HOME_POSITION."""
    server, vehicle, base = udp_stub(profile)
    stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    assert c.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result \
        == ml.MAV_RESULT_ACCEPTED
    caps = c.recv("AUTOPILOT_VERSION").capabilities
    need = (ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | ml.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | ml.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | ml.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
    assert caps & need == need, hex(caps)
    assert c.command(ml.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1).result == ml.MAV_RESULT_ACCEPTED
    assert _protocol_version(c.recv("UNKNOWN_300"))[0] == 200
    c.mav.param_request_list_send(1, 1)
    first = c.recv("PARAM_VALUE")
    seen = {first.param_index}
    while len(seen) < first.param_count:
        m = c.recv("PARAM_VALUE")
        assert m.param_count == first.param_count
        seen.add(m.param_index)
    assert seen == set(range(first.param_count)) and first.param_count >= 10
    for kind in (ml.MAV_MISSION_TYPE_MISSION, ml.MAV_MISSION_TYPE_FENCE, ml.MAV_MISSION_TYPE_RALLY):
        c.mav.mission_request_list_send(1, 1, kind)
        assert c.recv("MISSION_COUNT", cond=lambda m, kind=kind: m.mission_type == kind).count == 0
    assert c.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION).result \
        == ml.MAV_RESULT_ACCEPTED
    home = c.recv("HOME_POSITION")
    assert abs(home.latitude * 1e-7 - DEFAULT_ORIGIN.lat_deg) < 1e-4


def test_ardupilot_has_no_protocol_version_and_fails_the_request(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"), flavour=ArduCopterFlavour("multirotor"))
    out = feeder(v).send(cmd(ml.MAV_CMD_REQUEST_MESSAGE, PROTOCOL_VERSION))
    assert acks(out, ml.MAV_CMD_REQUEST_MESSAGE) == [ml.MAV_RESULT_FAILED]


# --- 5. GPS_RAW_INT -----------------------------------------------------------------------------

def test_gps_raw_int_is_a_3d_fix_at_the_vehicle_position(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"), x0=[30.0, 0, -40.0, 0])
    f = feeder(v)
    v.advance(0.5)
    gps = [m for m in f.drain() if m.get_type() == "GPS_RAW_INT"][-1]
    gp = [m for m in f.sent if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    assert (gps.fix_type, gps.satellites_visible, gps.eph, gps.epv) == (3, 10, 70, 110)
    assert (gps.lat, gps.lon, gps.alt) == (gp.lat, gp.lon, gp.alt)
    assert (gps.h_acc, gps.v_acc) == (900, 1780)
    out = f.send(cmd(ml.MAV_CMD_REQUEST_MESSAGE, GPS))
    assert acks(out, ml.MAV_CMD_REQUEST_MESSAGE) == [0] and any(
        m.get_type() == "GPS_RAW_INT" for m in out)


# --- 6. SYS_STATUS geofence bits ----------------------------------------------------------------

def test_sys_status_geofence_bits_as_each_autopilot_reports_them(profile, feeder):
    fence = ml.MAV_SYS_STATUS_GEOFENCE
    ap = StubVehicle(profile("multirotor_velocity"), flavour=ArduCopterFlavour("multirotor"))
    out = feeder(ap).send(cmd(ml.MAV_CMD_REQUEST_MESSAGE, SYS))
    s = [m for m in out if m.get_type() == "SYS_STATUS"][0]
    # AC_Fence with FENCE_ENABLE = 0: present, not enabled, healthy (no "fence breach")
    assert (s.onboard_control_sensors_present & fence, s.onboard_control_sensors_enabled & fence,
            s.onboard_control_sensors_health & fence) == (fence, 0, fence)
    px4 = StubVehicle(profile("multirotor_velocity"))
    out = feeder(px4).send(cmd(ml.MAV_CMD_REQUEST_MESSAGE, SYS))
    s = [m for m in out if m.get_type() == "SYS_STATUS"][0]
    # PX4's SYS_STATUS.hpp fills no geofence bit
    assert (s.onboard_control_sensors_present | s.onboard_control_sensors_enabled
            | s.onboard_control_sensors_health) & fence == 0


# --- 7. MAVLink FTP -----------------------------------------------------------------------------

def ftp_request(seq: int, opcode: int, data: bytes = b"") -> list[int]:
    head = struct.pack("<HBBBBBBI", seq, 0, opcode, len(data), 0, 0, 0, 0)
    return list((head + data).ljust(251, b"\0"))


def ftp_header(m):
    return struct.unpack_from("<HBBBBBBI", bytes(m.payload)) + (m.payload[12],)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_ftp_open_of_the_parameter_file_is_nakked_within_half_a_second(profile, client,
                                                                       stub_thread, autopilot):
    server, vehicle, base = udp_stub(profile, autopilot=autopilot)
    stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    c.drain()
    t0 = time.monotonic()
    c.mav.file_transfer_protocol_send(0, 1, 1, ftp_request(41, 4, b"@PARAM/param.pck?withdefaults=1"))
    reply = c.recv("FILE_TRANSFER_PROTOCOL", 0.5)
    assert time.monotonic() - t0 < 0.5
    seq, session, opcode, size, req_opcode, _burst, _pad, _offset, error = ftp_header(reply)
    assert (seq, opcode, size, req_opcode, error) == (42, FTP_NAK, 1, 4, 10)      # FileNotFound
    assert (reply.target_system, reply.target_component) == (255, 190)


def test_ftp_answers_every_opcode_as_the_spec_says(profile, feeder):
    f = feeder(StubVehicle(profile("multirotor_velocity")))

    def answer(opcode):
        out = f.send(ml.MAVLink_file_transfer_protocol_message(0, 1, 1, ftp_request(7, opcode)))
        (m,) = [m for m in out if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
        seq, _s, op, size, req, *_rest, error = ftp_header(m)
        assert (seq, req) == (8, opcode)
        return (op, error) if op == FTP_NAK else (op, size)

    assert answer(0) == (FTP_ACK, 0) and answer(2) == (FTP_ACK, 0)    # None, ResetSessions
    assert answer(3) == (FTP_NAK, 10) and answer(4) == (FTP_NAK, 10)  # List, OpenFileRO
    assert answer(5) == (FTP_NAK, 4) and answer(1) == (FTP_NAK, 4)    # Read, Terminate
    assert answer(99) == (FTP_NAK, 7)                                 # UnknownCommand


def test_arducopter_stays_in_land_after_disarm_and_refuses_arming_there(profile, feeder):
    """ArduPilot has no PX4-like return on disarm: Copter's LAND refuses arming."""
    v = StubVehicle(profile("multirotor_velocity"), flavour=ArduCopterFlavour("multirotor"))
    f = feeder(v)
    f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *ARDUCOPTER.command_params("LAND")))
    assert v.mode == "LAND"
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [ml.MAV_RESULT_DENIED]


def test_arducopter_guided_entry_forgets_the_last_target_px4_offboard_keeps_it(profile, feeder):
    """ArduCopter ``ModeGuided::init`` restarts guided control with zero targets: a position
    target sent in an earlier GUIDED engagement is not flown on re-entry, the copter holds.
    PX4's OFFBOARD flies the latest setpoint it received (the MAVSDK example relies on it)."""
    v = StubVehicle(profile("multirotor_velocity"), flavour=ArduCopterFlavour("multirotor"),
                    boot_delay_s=0.0)
    f = feeder(v)
    f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *ARDUCOPTER.command_params("GUIDED")))
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [ml.MAV_RESULT_ACCEPTED]
    f.send(cmd(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10))
    v.advance(15.0)
    assert v.alt_m > 9.0
    from gfmav.mavlink.codec import position_target_type_mask

    pos_mask = position_target_type_mask(pos_ne=True, pos_d=True)
    target = ml.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ml.MAV_FRAME_LOCAL_NED, pos_mask, 30.0, 0.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0)
    f.send(target)
    v.advance(0.5)
    f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *ARDUCOPTER.command_params("BRAKE")))
    v.advance(3.0)
    held = v.local_position_ne_m.copy()
    f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *ARDUCOPTER.command_params("GUIDED")))
    assert v.mode == "GUIDED"
    v.advance(10.0)
    assert float(math.hypot(*(v.local_position_ne_m - held))) < 0.5   # not on to 30 m north
    # PX4: OFFBOARD entered after one setpoint flies it
    px4 = StubVehicle(profile("multirotor_velocity"), boot_delay_s=0.0)
    g = feeder(px4)
    assert acks(g.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [ml.MAV_RESULT_ACCEPTED]
    g.send(cmd(ml.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7))
    px4.advance(15.0)
    g.send(ml.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, ml.MAV_FRAME_LOCAL_NED, pos_mask, 30.0, 0.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0))
    g.send(cmd(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0))   # OFFBOARD
    assert px4.mode == "OFFBOARD"
    start = px4.local_position_ne_m[0]
    px4.advance(0.9)   # within COM_OF_LOSS_T: it flies the one setpoint it has
    assert px4.local_position_ne_m[0] - start > 0.3
