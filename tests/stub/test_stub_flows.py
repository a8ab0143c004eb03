"""The ecosystem's own flows against the stub, as against PX4 and ArduPilot SITL (issue 10):
missions, geofences and rally points over the MISSION_*_INT protocol, AUTO flights, return to
launch, goto/reposition and speed changes, and the telemetry a ground station expects.

Each behaviour follows the autopilot source named in ``sim_stub.mission``,
``sim_stub.navigator``, ``sim_stub.flavours`` and ``sim_stub.telemetry``. The numbers the
tests compare with are their own: the waypoints are chosen in metres and converted with
:func:`gfmav.mavlink.geo.ned_to_geodetic`, the rates are the ones requested.
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import math
import time

import numpy as np
import pytest

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import ned_to_geodetic
from gfmav.mavlink.modes import ARDUCOPTER
from sim_stub.cli import add_vehicle
from sim_stub.clock import ManualClock
from sim_stub.server import StubServer
from sim_stub.vehicle import DEFAULT_ORIGIN

from .conftest import free_ports, until, wait_for

pytestmark = pytest.mark.timeout(60)

MISSION, FENCE, RALLY = (ml.MAV_MISSION_TYPE_MISSION, ml.MAV_MISSION_TYPE_FENCE,
                         ml.MAV_MISSION_TYPE_RALLY)
REL_INT = ml.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
HOME_AMSL = DEFAULT_ORIGIN.alt_m


def geo(north_m: float, east_m: float) -> tuple[int, int]:
    lat, lon, _ = ned_to_geodetic(north_m, east_m, 0.0, DEFAULT_ORIGIN)
    return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))


def stub(profile, autopilot="px4", speedup=8.0, clock=None):
    prof = dataclasses.replace(profile("multirotor_velocity"), autopilot=autopilot)
    base = free_ports(1, span=41 if autopilot != "ardupilot" else 6)
    server = StubServer(clock=clock, speedup=speedup)
    vehicle = add_vehicle(server, prof, 0, base_port=base, boot_delay_s=0.0)
    return server, vehicle, base


def mavlink2_client(client, port: int):
    """The conftest's pymavlink client speaking MAVLink 2: ``mission_type`` is a MAVLink 2
    extension (ArduPilot refuses fence and rally transfers over MAVLink 1, "Need mavlink2 for
    item transfer"), as QGroundControl and MAVSDK speak it."""
    from pymavlink.dialects.v20 import ardupilotmega as v20

    c = client(port)
    c.conn.mav = v20.MAVLink(c.conn, srcSystem=255, srcComponent=190)
    return c


def items_for(mission_type: int, target=(1, 1)) -> list:
    """A small plan of each type: three waypoints, a 4-vertex inclusion polygon, two rally
    points."""
    if mission_type == MISSION:
        pts = [(0, ml.MAV_CMD_NAV_WAYPOINT, (10, 0)), (1, ml.MAV_CMD_NAV_WAYPOINT, (10, 10)),
               (2, ml.MAV_CMD_NAV_WAYPOINT, (0, 10))]
        p1 = 0.0
    elif mission_type == FENCE:
        pts = [(i, ml.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, ne)
               for i, ne in enumerate([(-50, -50), (-50, 50), (50, 50), (50, -50)])]
        p1 = 4.0
    else:
        pts = [(i, ml.MAV_CMD_NAV_RALLY_POINT, ne) for i, ne in enumerate([(20, 0), (0, 20)])]
        p1 = 0.0
    return [ml.MAVLink_mission_item_int_message(*target, seq, REL_INT, cmd, 0, 1, p1, 1.0, 0, 0,
                                                *geo(*ne), 10.0, mission_type)
            for seq, cmd, ne in pts]


def with_home(items: list) -> list:
    """``items`` after an item 0 at home, renumbered (ArduPilot's mission layout)."""
    home = ml.MAVLink_mission_item_int_message(1, 1, 0, ml.MAV_FRAME_GLOBAL_INT,
                                               ml.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                               *geo(0, 0), HOME_AMSL)
    out = [home] + [copy.copy(it) for it in items]
    for i, it in enumerate(out):
        it.seq = i
    return out


def upload(c, items, mission_type, target=1):
    """MISSION_COUNT, then every MISSION_REQUEST_INT answered; the MISSION_ACK."""
    c.mav.mission_count_send(target, 1, len(items), mission_type)
    while True:
        m = c.recv(["MISSION_REQUEST_INT", "MISSION_ACK"], 5,
                   cond=lambda m: m.mission_type == mission_type)
        if m.get_type() == "MISSION_ACK":
            return m
        c.mav.send(items[m.seq])


def download(c, mission_type, target=1) -> list:
    c.mav.mission_request_list_send(target, 1, mission_type)
    n = c.recv("MISSION_COUNT", 5, cond=lambda m: m.mission_type == mission_type).count
    out = []
    for seq in range(n):
        c.mav.mission_request_int_send(target, 1, seq, mission_type)
        out.append(c.recv("MISSION_ITEM_INT", 5, cond=lambda m, s=seq: m.seq == s))
    c.mav.mission_ack_send(target, 1, ml.MAV_MISSION_ACCEPTED, mission_type)
    return out


# --- 1. the mission protocol with pymavlink, both flavours ------------------------------------

@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_pymavlink_uploads_downloads_and_clears_mission_fence_and_rally(profile, client,
                                                                        stub_thread, autopilot):
    server, vehicle, base = stub(profile, autopilot)
    stub_thread(server)
    c = mavlink2_client(client, base)
    c.recv("HEARTBEAT")
    home = 1 if autopilot == "ardupilot" else 0    # AP_Mission's item 0 is home
    for mtype in (MISSION, FENCE, RALLY):
        sent = items_for(mtype)
        if mtype == MISSION and home:    # a GCS sends ArduPilot a home item first
            sent = with_home(sent)
        assert upload(c, sent, mtype).type == ml.MAV_MISSION_ACCEPTED, mtype
        got = download(c, mtype)
        if mtype == MISSION and home:
            lat, lon = geo(0.0, 0.0)
            assert (got[0].x, got[0].y) == (lat, lon) and got[0].z == pytest.approx(HOME_AMSL)
        if mtype == MISSION:
            got, sent = got[home:], sent[home:]
        assert [(m.command, m.frame, m.x, m.y, m.z, m.param1) for m in got] == \
            [(m.command, m.frame, m.x, m.y, m.z, m.param1) for m in sent], mtype
    c.mav.mission_clear_all_send(1, 1, FENCE)
    assert c.recv("MISSION_ACK", cond=lambda m: m.mission_type == FENCE).type == 0
    assert len(download(c, FENCE)) == 0
    assert len(download(c, RALLY)) == 2 and len(download(c, MISSION)) == 3 + home
    c.mav.mission_clear_all_send(1, 1, ml.MAV_MISSION_TYPE_ALL)
    assert c.recv("MISSION_ACK").type == ml.MAV_MISSION_ACCEPTED
    assert [len(download(c, t)) for t in (MISSION, FENCE, RALLY)] == [home, 0, 0]


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_broken_uploads_get_the_autopilots_mission_ack_codes(profile, client, stub_thread,
                                                             autopilot):
    server, vehicle, base = stub(profile, autopilot)
    stub_thread(server)
    c = mavlink2_client(client, base)
    c.recv("HEARTBEAT")
    items = items_for(MISSION)
    # too many items: NO_SPACE, nothing requested
    c.mav.mission_count_send(1, 1, vehicle.missions.rules.max_items[MISSION] + 1, MISSION)
    assert c.recv("MISSION_ACK").type == ml.MAV_MISSION_NO_SPACE
    # out of sequence: PX4 ignores it (and asks again), ArduPilot says INVALID_SEQUENCE
    c.mav.mission_count_send(1, 1, 3, MISSION)
    assert c.recv("MISSION_REQUEST_INT").seq == 0
    c.mav.send(items[2])
    if autopilot == "ardupilot":
        assert c.recv("MISSION_ACK").type == ml.MAV_MISSION_INVALID_SEQUENCE
    else:
        assert c.recv("MISSION_REQUEST_INT", 2).seq == 0      # the 250 ms retry
    c.mav.send(items[0])
    assert c.recv("MISSION_REQUEST_INT", cond=lambda m: m.seq == 1).seq == 1
    # an unsupported frame ends the upload with UNSUPPORTED_FRAME, an unknown command with
    # UNSUPPORTED; a fence vertex in a mission is ERROR; the stored mission is unchanged
    broken = [copy.copy(items[1]) for _ in range(3)]
    broken[0].frame = ml.MAV_FRAME_LOCAL_NED
    broken[1].command = 31337
    broken[2].command = ml.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    expected = [ml.MAV_MISSION_UNSUPPORTED_FRAME, ml.MAV_MISSION_UNSUPPORTED,
                ml.MAV_MISSION_ERROR]
    c.mav.send(broken[0])
    assert c.recv("MISSION_ACK").type == expected[0]
    for bad, code in zip(broken[1:], expected[1:], strict=True):
        c.mav.mission_count_send(1, 1, 3, MISSION)
        c.recv("MISSION_REQUEST_INT", cond=lambda m: m.seq == 0)
        c.mav.send(items[0])
        c.recv("MISSION_REQUEST_INT", cond=lambda m: m.seq == 1)
        c.mav.send(bad)
        assert c.recv("MISSION_ACK").type == code
    assert vehicle.missions.count(MISSION) == (1 if autopilot == "ardupilot" else 0)
    assert any(m.get_type() == "STATUSTEXT" for m in c.seen)


@pytest.mark.parametrize("autopilot,retry_s,timeout_s,ack", [
    ("px4", 0.25, 5.0, None), ("ardupilot", 1.0, 8.0, ml.MAV_MISSION_OPERATION_CANCELLED)])
def test_a_stalled_upload_is_retried_then_abandoned_as_the_autopilot_does(
        profile, client, stub_thread, autopilot, retry_s, timeout_s, ack):
    server, vehicle, base = stub(profile, autopilot, clock=ManualClock())
    st = stub_thread(server, run=False)
    c = mavlink2_client(client, base)
    st.step(1)
    c.recv("HEARTBEAT")
    c.mav.mission_count_send(1, 1, 2, MISSION)
    c.recv("MISSION_REQUEST_INT")
    t0 = st.call(lambda: vehicle.t)
    requests, end = [], None
    for _ in range(int((timeout_s + 1.0) / 0.01)):
        st.step(1)
        while (m := c.conn.recv_match(blocking=False)) is not None:
            if m.get_type() == "MISSION_REQUEST_INT":
                requests.append(vehicle.t - t0)
            elif m.get_type() in ("MISSION_ACK", "STATUSTEXT") and end is None \
                    and (m.get_type() == "MISSION_ACK" or "timeout" in m.text):
                end = (m, vehicle.t - t0)
        if end is not None:
            break
    wait_for(lambda: end is not None, 2, what="the end of the upload")
    assert requests and requests[0] == pytest.approx(retry_s, abs=0.05)
    assert end[1] == pytest.approx(timeout_s, abs=0.05)
    if ack is None:
        assert end[0].get_type() == "STATUSTEXT" and "Operation timeout" in end[0].text
    else:
        assert end[0].get_type() == "MISSION_ACK" and end[0].type == ack
    assert vehicle.missions.upload is None


def test_return_altitudes_follow_the_px4_cone_and_the_arducopter_slope():
    from sim_stub.navigator import copter_return_alt, px4_return_alt

    px4 = dict(return_alt_m=60.0, cone_deg=45.0, min_dist_m=10.0, acc_rad_m=2.0)
    assert px4_return_alt(100.0, 5.0, **px4) == 60.0           # outside RTL_MIN_DIST
    assert px4_return_alt(100.0, 70.0, **px4) == 70.0          # never descends to return
    assert px4_return_alt(6.0, 3.0, **px4) == pytest.approx(6.0)   # 6 m / tan 45 deg
    assert px4_return_alt(3.0, 1.0, **px4) == 4.0              # at least 2 NAV_ACC_RAD
    assert px4_return_alt(1.0, 1.5, **px4) == 2.0              # within NAV_ACC_RAD: 2 d
    assert px4_return_alt(1.0, 2.5, **px4) == 2.5              # ... or the current altitude
    assert px4_return_alt(6.0, 3.0, **{**px4, "cone_deg": 0.0}) == 60.0
    assert copter_return_alt(100.0, 5.0, 15.0, 3.0) == 15.0
    assert copter_return_alt(2.0, 5.0, 15.0, 3.0) == 7.5       # cone: current + 2.5 m
    assert copter_return_alt(2.0, 5.0, 15.0, 0.0) == 15.0      # slope < 0.5: no cone
    assert copter_return_alt(2.0, 20.0, 15.0, 3.0) == 20.0


# --- 2. telemetry a ground station expects -----------------------------------------------------

NEW_STREAMS = [ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, ml.MAVLINK_MSG_ID_ALTITUDE,
               ml.MAVLINK_MSG_ID_VFR_HUD, ml.MAVLINK_MSG_ID_BATTERY_STATUS,
               ml.MAVLINK_MSG_ID_SYSTEM_TIME, ml.MAVLINK_MSG_ID_ODOMETRY,
               ml.MAVLINK_MSG_ID_MISSION_CURRENT]


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_set_message_interval_gives_each_new_message_at_the_requested_rate(
        profile, client, stub_thread, autopilot):
    server, vehicle, base = stub(profile, autopilot, clock=ManualClock())
    st = stub_thread(server, run=False)
    c = mavlink2_client(client, base)
    st.step(1)
    c.recv("HEARTBEAT")
    names = {mid: ml.mavlink_map[mid].msgname for mid in NEW_STREAMS}
    rates = dict(zip(NEW_STREAMS, (20.0, 4.0, 5.0, 2.0, 1.0, 25.0, 10.0), strict=True))
    for mid, hz in rates.items():
        ack = c.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz)
        odometry_missing = autopilot == "ardupilot" and mid == ml.MAVLINK_MSG_ID_ODOMETRY
        assert ack.result == (ml.MAV_RESULT_FAILED if odometry_missing else 0), names[mid]
    seconds = 3.0
    st.step(1)
    c.drain()
    c.seen.clear()
    for _ in range(int(seconds * 10)):   # a tenth of a second at a time: no burst to drop
        st.step(10)
        c.drain()
    # a reply sent after the window arrives after everything sent in it (one socket, loopback)
    marker = c.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert marker.result == 0
    window = c.seen[:c.seen.index(marker)]
    for mid, hz in rates.items():
        n = sum(m.get_type() == names[mid] for m in window)
        if autopilot == "ardupilot" and mid == ml.MAVLINK_MSG_ID_ODOMETRY:
            assert n == 0
        else:
            assert abs(n - hz * seconds) <= 1, (names[mid], n, hz * seconds)
    vfr = next(m for m in window if m.get_type() == "VFR_HUD")
    alt = next(m for m in window if m.get_type() == "ALTITUDE")
    assert vfr.alt == pytest.approx(HOME_AMSL) and alt.altitude_amsl == pytest.approx(HOME_AMSL)
    bat = next(m for m in window if m.get_type() == "BATTERY_STATUS")
    assert bat.battery_remaining == 100 and bat.voltages[0] == 4200


# --- 3. commands of the automatic modes: accepted and refused as the autopilot does ------------

@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_rtl_reposition_speed_and_mission_mode_commands_are_answered_as_upstream(
        profile, client, stub_thread, autopilot):
    server, vehicle, base = stub(profile, autopilot, clock=ManualClock())
    st = stub_thread(server, run=False)
    c = mavlink2_client(client, base)
    st.step(1)
    c.recv("HEARTBEAT")
    lat, lon = geo(10.0, 0.0)

    def reposition(flags):
        c.mav.command_int_send(1, 1, ml.MAV_FRAME_GLOBAL_INT, ml.MAV_CMD_DO_REPOSITION, 0, 0,
                               -1, flags, 0, math.nan, lat, lon, HOME_AMSL + 5)
        return c.recv("COMMAND_ACK", cond=lambda m: m.command == ml.MAV_CMD_DO_REPOSITION).result

    def said(words):
        """A STATUSTEXT with ``words`` arrives (it follows its COMMAND_ACK)."""
        def seen():
            c.drain()
            return any(words in m.text for m in c.seen if m.get_type() == "STATUSTEXT")
        return wait_for(seen, 2, what=f"STATUSTEXT {words!r}")

    mission_mode = "AUTO.MISSION" if autopilot == "px4" else "AUTO"
    modes = vehicle.flavour.modes
    ack = c.command(ml.MAV_CMD_DO_SET_MODE, *modes.command_params(mission_mode))
    assert ack.result != ml.MAV_RESULT_ACCEPTED and vehicle.mode != mission_mode
    assert said("no mission" if autopilot == "ardupilot" else "no valid mission")
    if autopilot == "px4":
        # Commander: without MAV_DO_REPOSITION_FLAGS_CHANGE_MODE it is UNSUPPORTED
        assert reposition(0) == ml.MAV_RESULT_UNSUPPORTED
        assert c.command(ml.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1, 0).result == 0
    else:
        # outside GUIDED: DENIED without the flag; the speed is FAILED (no set_speed_xy)
        assert reposition(0) == ml.MAV_RESULT_DENIED
        assert c.command(ml.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1, 0).result == \
            ml.MAV_RESULT_FAILED
        assert c.command(ml.MAV_CMD_DO_CHANGE_SPEED, 1, -1.0, -1, 0).result == \
            ml.MAV_RESULT_FAILED
        assert said("not in GUIDED")
    assert c.command(ml.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == ml.MAV_RESULT_ACCEPTED
    st.step(100)
    rtl = modes.custom_mode(vehicle.flavour.rtl_mode)
    assert c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == rtl).custom_mode == rtl
    assert vehicle.counters.internal_errors == 0


# --- 4. ArduCopter: GUIDED reposition, AUTO, RTL with pymavlink -------------------------------

def set_mode(c, name):
    c.mav.command_long_send(1, 1, ml.MAV_CMD_DO_SET_MODE, 0, 1, ARDUCOPTER.custom_mode(name),
                            0, 0, 0, 0, 0)
    return c.recv("COMMAND_ACK", cond=lambda m: m.command == ml.MAV_CMD_DO_SET_MODE).result


def test_arducopter_reposition_auto_mission_and_rtl_with_pymavlink(profile, client, stub_thread):
    server, vehicle, base = stub(profile, "ardupilot", speedup=10.0)
    stub_thread(server)
    c = mavlink2_client(client, base)
    c.recv("HEARTBEAT")
    items = with_home(items_for(MISSION))
    assert upload(c, items, MISSION).type == 0
    # the parameter tables have the return altitude and waypoint radius (cm)
    c.mav.param_set_send(1, 1, b"RTL_ALT", 1200, ml.MAV_PARAM_TYPE_INT32)
    assert c.recv("PARAM_VALUE", cond=lambda m: m.param_id == "RTL_ALT").param_value == 1200
    c.mav.param_set_send(1, 1, b"RTL_LOIT_TIME", 1000, ml.MAV_PARAM_TYPE_INT32)
    c.recv("PARAM_VALUE", cond=lambda m: m.param_id == "RTL_LOIT_TIME")
    assert set_mode(c, "GUIDED") == 0
    assert c.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    assert c.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5).result == 0
    wait_for(lambda: vehicle.alt_m > 4.5, 10, what="takeoff")
    # DO_REPOSITION as MAVSDK's goto_location sends it (COMMAND_INT, GLOBAL_INT, AMSL)
    lat, lon = geo(-15.0, 0.0)
    c.mav.command_int_send(1, 1, ml.MAV_FRAME_GLOBAL_INT, ml.MAV_CMD_DO_REPOSITION, 0, 0, -1,
                           ml.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan, lat, lon,
                           HOME_AMSL + 6.0)
    assert c.recv("COMMAND_ACK", cond=lambda m: m.command == ml.MAV_CMD_DO_REPOSITION).result == 0
    wait_for(lambda: np.hypot(*(vehicle.position_ne_m - (-15, 0))) < 0.3
             and abs(vehicle.alt_m - 6) < 0.3, 10, what="reposition target")
    # SET_POSITION_TARGET_GLOBAL_INT, position only, altitude above home
    lat, lon = geo(-15.0, 8.0)
    c.mav.set_position_target_global_int_send(0, 1, 1, REL_INT, 0b110111111000, lat, lon, 4.0,
                                              0, 0, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: np.hypot(*(vehicle.position_ne_m - (-15, 8))) < 0.3
             and abs(vehicle.alt_m - 4) < 0.3, 10, what="global position target")
    assert set_mode(c, "AUTO") == 0
    reached = [c.recv("MISSION_ITEM_REACHED", 15).seq for _ in range(3)]
    assert reached == [1, 2, 3]                         # item 0 (home) is not flown
    for t, seq in vehicle.mission_reached:
        assert seq in (1, 2, 3) and t > 0
    radius = vehicle.param("WPNAV_RADIUS") / 100
    assert np.hypot(*(vehicle.position_ne_m - (0, 10))) < radius + 0.5
    assert set_mode(c, "RTL") == 0
    peak = 0.0
    deadline = time.monotonic() + 20
    while vehicle.armed:
        peak = max(peak, vehicle.alt_m)
        assert time.monotonic() < deadline, "RTL did not end disarmed"
        time.sleep(0.01)
    assert peak == pytest.approx(12.0, abs=0.3)       # RTL_ALT 1200 cm
    assert np.hypot(*vehicle.local_position_ne_m) < 0.3 and vehicle.alt_m == 0.0
    assert vehicle.counters.internal_errors == 0


# --- 5. MAVSDK: missions, goto, speed, RTL as a PX4 user flies them -------------------------

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import (  # noqa: E402
    MissionAsync,
    MissionItem,
    MissionPlan,
)
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402


async def state(fn, cond, timeout: float, what: str):
    """Wait (real seconds) until ``cond(fn())`` on the stub's state."""
    async def read():
        return fn()
    return await until(read, cond, timeout, what)


async def session(port):
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    m = Mavsdk(cfg)
    await m.__aenter__()
    await m.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await m.first_autopilot(timeout_s=10.0)
    assert system is not None
    return m, system


def waypoint(north_m, east_m, alt_m, acceptance_m=1.0):
    lat, lon, _ = ned_to_geodetic(north_m, east_m, 0.0, DEFAULT_ORIGIN)
    return MissionItem(float(lat), float(lon), alt_m, math.nan, False, math.nan, math.nan,
                       MissionItem.CameraAction.NONE, math.nan, math.nan, acceptance_m, math.nan,
                       math.nan, MissionItem.VehicleAction.NONE)


class Trace:
    """The stub's true position, sampled on the server's loop while a coroutine runs."""

    def __init__(self, vehicle):
        self.vehicle = vehicle
        self.samples: list[tuple] = []

    async def run(self):
        v = self.vehicle
        while True:
            self.samples.append((v.t, *v.position_ne_m, v.alt_m, v.mode, v.armed))
            await asyncio.sleep(0.005)


def test_mavsdk_mission_upload_download_clear_and_auto_flight_through_the_waypoints(
        profile, stub_thread):
    server, vehicle, base = stub(profile, "px4", speedup=8.0)
    stub_thread(server)
    wps = [(15.0, 0.0), (15.0, 15.0), (0.0, 15.0)]
    alt = 8.0

    async def run():
        m, system = await session(base)
        trace = Trace(vehicle)
        task = asyncio.create_task(trace.run())
        try:
            mission, action, tel = MissionAsync(system), ActionAsync(system), TelemetryAsync(system)
            plan = MissionPlan([waypoint(n, e, alt) for n, e in wps])
            await mission.upload_mission(plan)
            got = await mission.download_mission()
            assert [(round(i.latitude_deg, 6), round(i.longitude_deg, 6))
                    for i in got.mission_items] == \
                [(round(i.latitude_deg, 6), round(i.longitude_deg, 6)) for i in plan.mission_items]
            await mission.clear_mission()
            assert (await mission.download_mission()).mission_items == []
            await mission.upload_mission(plan)
            progress = []

            async def watch():
                async for p in mission.subscribe_mission_progress():
                    progress.append((p.current, p.total))
            watcher = asyncio.create_task(watch())
            await until(tel.health_all_ok, bool, 10, "health")
            await action.arm()
            await mission.start_mission()
            await until(mission.is_mission_finished, bool, 20, "mission finished")
            await asyncio.sleep(0.1)
            watcher.cancel()
            return progress, trace.samples
        finally:
            task.cancel()
            await m.__aexit__(None, None, None)

    progress, samples = asyncio.run(run())
    pos = np.array([[s[1], s[2]] for s in samples])
    for i, wp in enumerate(wps):
        d = np.hypot(*(pos - wp).T)
        assert d.min() <= 1.0, (i, d.min())                  # within the acceptance radius
    # MISSION_ITEM_REACHED for 0, 1, 2 in order, each while within 1 m of its waypoint
    assert [seq for _, seq in vehicle.mission_reached] == [0, 1, 2]
    for (t, seq) in vehicle.mission_reached:
        k = min(range(len(samples)), key=lambda j: abs(samples[j][0] - t))
        assert np.hypot(*(pos[k] - wps[seq])) <= 1.0 + 0.05 * 8, (seq, pos[k])
        assert abs(samples[k][3] - alt) < 1.0
    assert {1, 2} <= {cur for cur, _ in progress} and progress[-1][1] == 3
    assert vehicle.mode == "AUTO.MISSION" and vehicle.mission_complete


def test_mavsdk_goto_set_current_speed_rtl_and_arm_again(profile, stub_thread):
    server, vehicle, base = stub(profile, "px4", speedup=8.0)
    stub_thread(server)
    target = (40.0, 0.0)
    rtl_alt = 12.0

    async def run():
        m, system = await session(base)
        trace = Trace(vehicle)
        task = asyncio.create_task(trace.run())
        try:
            action, tel = ActionAsync(system), TelemetryAsync(system)
            await action.set_return_to_launch_altitude(rtl_alt)
            assert vehicle.param("RTL_RETURN_ALT") == rtl_alt
            await until(tel.health_all_ok, bool, 10, "health")
            await action.arm()
            await action.takeoff()
            await state(lambda: vehicle.mode, lambda mo: mo == "AUTO.LOITER", 10,
                        "hold after takeoff")
            lat, lon, _ = ned_to_geodetic(*target, 0.0, DEFAULT_ORIGIN)
            await action.goto_location(float(lat), float(lon), HOME_AMSL + 5.0, 0.0)
            await state(lambda: vehicle.position_ne_m[0], lambda n: n > 15, 10, "halfway")
            t_change = vehicle.t
            await action.set_current_speed(2.0)
            await state(lambda: vehicle.position_ne_m,
                        lambda p: np.hypot(*(p - target)) < 0.2, 30, "goto target")
            t_arrived = vehicle.t
            await action.return_to_launch()
            await until(tel.armed, lambda a: not a, 40, "disarmed after RTL")
            await action.arm()                 # PX4 is back in an armable mode
            armed_again = await until(tel.armed, bool, 5, "armed again")
            return t_change, t_arrived, armed_again, trace.samples
        finally:
            task.cancel()
            await m.__aexit__(None, None, None)

    t_change, t_arrived, armed_again, samples = asyncio.run(run())
    s = np.array([[x[0], x[1], x[2], x[3]] for x in samples])       # t, n, e, alt

    def speed(t0, t1):
        sel = (s[:, 0] >= t0) & (s[:, 0] <= t1)
        seg = s[sel]
        return np.hypot(*(seg[-1, 1:3] - seg[0, 1:3])) / (seg[-1, 0] - seg[0, 0])
    north = s[:, 1]
    t_at = lambda n: s[np.argmax(north > n), 0]  # noqa: E731
    assert speed(t_at(5.0), t_at(14.0)) == pytest.approx(5.0, rel=0.05)   # MPC_XY_CRUISE
    assert speed(t_change + 2.0, t_change + 5.0) == pytest.approx(2.0, rel=0.05)
    assert armed_again
    rtl = s[s[:, 0] > t_arrived]
    assert rtl[:, 3].max() == pytest.approx(rtl_alt, abs=0.3)       # climbed to RTL_RETURN_ALT
    assert np.hypot(*vehicle.local_position_ne_m) < 0.3
    assert vehicle.counters.internal_errors == 0


def test_mavsdk_goto_speed_and_rtl_on_the_arducopter_flavour(profile, stub_thread):
    """MAVSDK's ArduPilot paths: ``takeoff`` and ``goto_location`` switch to GUIDED first
    (``action_impl.cpp``), ``return_to_launch`` sets RTL, which lands and disarms."""
    server, vehicle, base = stub(profile, "ardupilot", speedup=10.0)
    stub_thread(server)
    target = (0.0, 30.0)

    async def run():
        m, system = await session(base)
        trace = Trace(vehicle)
        task = asyncio.create_task(trace.run())
        try:
            action, tel = ActionAsync(system), TelemetryAsync(system)
            await tel.set_rate_position_velocity_ned(10.0)     # ArduPilot streams on request
            await action.set_takeoff_altitude(5.0)
            await action.arm()
            await action.takeoff()
            await state(lambda: vehicle.alt_m, lambda a: a > 4.5, 10, "takeoff")
            lat, lon, _ = ned_to_geodetic(*target, 0.0, DEFAULT_ORIGIN)
            await action.goto_location(float(lat), float(lon), HOME_AMSL + 5.0, 0.0)
            await action.set_current_speed(3.0)
            await state(lambda: vehicle.position_ne_m,
                        lambda p: np.hypot(*(p - target)) < 0.3, 20, "goto target")
            await action.return_to_launch()
            await until(tel.armed, lambda a: not a, 40, "disarmed after RTL")
            return trace.samples
        finally:
            task.cancel()
            await m.__aexit__(None, None, None)

    samples = asyncio.run(run())
    s = np.array([[x[0], x[1], x[2], x[3]] for x in samples])
    east = s[:, 2]
    i0, i1 = np.argmax(east > 8.0), np.argmax(east > 20.0)
    assert (s[i1, 2] - s[i0, 2]) / (s[i1, 0] - s[i0, 0]) == pytest.approx(3.0, rel=0.05)
    assert s[:, 3].max() == pytest.approx(15.0, abs=0.3)              # RTL_ALT 1500 cm
    assert {x[4] for x in samples} >= {"GUIDED", "RTL"}
    assert np.hypot(*vehicle.local_position_ne_m) < 0.3 and not vehicle.armed
