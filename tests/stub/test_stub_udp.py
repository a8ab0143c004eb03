"""The stub over real loopback UDP with pymavlink as the client."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

from gfmav.core.dynamics import zoh
from gfmav.mavlink.codec import Codec, position_target_type_mask
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.mavlink.modes import PX4_MULTIROTOR
from sim_stub.cli import add_vehicle, mission_server
from sim_stub.clock import ManualClock
from sim_stub.server import StubServer

from .conftest import ROOT, free_ports, udp_port_free, wait_for

pytestmark = pytest.mark.timeout(60)

VEL = position_target_type_mask(vel_ne=True, vel_d=True)


def one_stub(profile, base, clock=None, **kw):
    server = StubServer(clock)
    vehicle = add_vehicle(server, profile, 0, base_port=base, **kw)
    return server, vehicle


def test_px4_stub_streams_answers_and_honours_message_intervals(profile, client, stub_thread):
    base = free_ports(1, span=41)
    server, vehicle = one_stub(profile("multirotor_velocity"), base)
    stub = stub_thread(server)
    assert stub.infos[0].remote == ("127.0.0.1", base)
    c = client(base)
    hb = c.recv("HEARTBEAT")
    assert hb.autopilot == ml.MAV_AUTOPILOT_PX4 and hb.type == ml.MAV_TYPE_QUADROTOR
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.custom_mode == PX4_MULTIROTOR.custom_mode("POSCTL")
    for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED",
                 "GLOBAL_POSITION_INT", "ATTITUDE"):
        c.recv(kind)
    ack = c.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
    assert ack.result == ml.MAV_RESULT_ACCEPTED
    c.recv("LOCAL_POSITION_NED")
    # the rate on the vehicle's clock (its time stamps): a client that a loaded machine
    # descheduled reads a backlog at thousands per second of its own time
    first = c.recv("LOCAL_POSITION_NED").time_boot_ms
    n, last = 50, first
    for _ in range(n):
        last = c.recv("LOCAL_POSITION_NED").time_boot_ms
    rate = n / ((last - first) * 1e-3)
    assert 45 < rate < 55, rate
    ack = c.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == 0
    ver = c.recv("AUTOPILOT_VERSION")
    assert ver.capabilities & ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(42424).result == ml.MAV_RESULT_UNSUPPORTED
    c.mav.timesync_send(0, 123456)
    assert c.recv("TIMESYNC", cond=lambda m: m.ts1 == 123456).tc1 > 0
    c.mav.param_request_list_send(1, 1)
    names = {c.recv("PARAM_VALUE").param_id for _ in range(len(vehicle.params))}
    assert "COM_OF_LOSS_T" in names
    c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert c.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 1.0


def test_lockstep_flight_over_udp_arm_takeoff_offboard_failsafe(profile, client, stub_thread):
    base = free_ports(1, span=41)
    prof = profile("paper_follower_b")
    # Low telemetry rates: the client reads only between bursts of simulated time, and a
    # UDP receive buffer holds a few hundred datagrams.
    server, vehicle = one_stub(prof, base, clock=ManualClock(), telemetry_rate_hz=2)
    stub = stub_thread(server)
    c = client(base)
    stub.step(1)
    c.recv("HEARTBEAT")
    assert c.command(400, 1).result == 0
    assert c.command(ml.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7).result == 0
    for _ in range(8):
        stub.step(100)
        c.drain()
    assert stub.call(lambda: vehicle.mode) == "AUTO.LOITER"
    mask = position_target_type_mask(acc_ne=True)

    def send_setpoint(a):
        n = vehicle.counters.setpoints
        c.mav.set_position_target_local_ned_send(0, 1, 1, ml.MAV_FRAME_LOCAL_NED, mask,
                                                 0, 0, 0, 0, 0, 0, a[0], a[1], 0, 0, 0)
        wait_for(lambda: vehicle.counters.setpoints > n, what="setpoint handled")

    for _ in range(25):
        send_setpoint((0.4, -0.2))
        stub.step(5)
    assert c.command(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
    x0 = stub.call(lambda: vehicle.x.copy())
    for _ in range(40):
        send_setpoint((0.4, -0.2))
        stub.step(5)
    Ad, Bd = zoh(prof.model.A, prof.model.B, 0.01)
    x = x0
    for _ in range(200):
        x = Ad @ x + Bd @ np.array([0.4, -0.2])
    np.testing.assert_allclose(stub.call(lambda: vehicle.x.copy()), x, atol=1e-9)
    lp = c.recv("LOCAL_POSITION_NED", cond=lambda m: m.time_boot_ms >= 0)
    assert np.isfinite(lp.x)
    stub.step(101)                                    # COM_OF_LOSS_T = 1 s without setpoints
    st = c.recv("STATUSTEXT", cond=lambda m: "offboard lost" in m.text)
    assert st.severity == ml.MAV_SEVERITY_WARNING
    stub.step(100)
    hb = c.recv("HEARTBEAT", cond=lambda m: m.custom_mode != PX4_MULTIROTOR.custom_mode("OFFBOARD"))
    assert hb.custom_mode == PX4_MULTIROTOR.custom_mode("AUTO.LOITER")


def test_ardupilot_rover_is_silent_until_streams_are_requested(profile, client, stub_thread):
    base = free_ports(1, span=6)
    server, vehicle = one_stub(profile("rover_velocity"), base)
    stub_thread(server)
    c = client(base)
    hb = c.recv("HEARTBEAT")
    assert hb.autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == ml.MAV_TYPE_GROUND_ROVER
    c.recv("HEARTBEAT")
    assert {m.get_type() for m in c.seen} == {"HEARTBEAT"}
    c.mav.request_data_stream_send(1, 1, ml.MAV_DATA_STREAM_POSITION, 10, 1)
    c.recv("GLOBAL_POSITION_INT")
    c.conn.set_mode("GUIDED")
    c.recv("HEARTBEAT", cond=lambda m: m.custom_mode == 15)
    assert c.command(400, 1).result == 0
    for _ in range(15):
        c.mav.set_position_target_local_ned_send(0, 1, 1, ml.MAV_FRAME_LOCAL_NED, VEL,
                                                 0, 0, 0, 1.0, 0.5, 0, 0, 0, 0, 0, 0)
        c.recv("LOCAL_POSITION_NED")
    lp = c.recv("LOCAL_POSITION_NED")
    assert lp.vx > 0.5 and lp.vy > 0.2 and lp.z == 0.0
    assert c.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5).result == ml.MAV_RESULT_DENIED


def test_bad_input_over_udp_is_counted_and_the_vehicle_still_answers(profile, client, stub_thread):
    base = free_ports(1, span=41)
    server, vehicle = one_stub(profile("multirotor_velocity"), base)
    stub = stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    local = stub.infos[0].local
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs = Codec(255, 190)
    good = gcs.encode(ml.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 0x55
    unknown = bytearray(gcs.encode(ml.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
    unknown[7:10] = (60001).to_bytes(3, "little")
    other_sys = gcs.encode(ml.MAVLink_command_long_message(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    nan_sp = gcs.encode(ml.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, VEL, 0, 0, 0, math.nan, 0, 0, 0, 0, 0, 0, 0))
    try:
        for payload in (b"\x00" * 40, bytes(range(256)), good[:9], bytes(bad_crc),
                        bytes(unknown), other_sys, nan_sp, b"\xfd\x09" + b"\xff" * 200, b""):
            raw.sendto(payload, local)
        wait_for(lambda: vehicle.counters.rx_invalid >= 1 and vehicle.counters.rx_other_target
                 >= 1, what="bad input counted")
    finally:
        raw.close()
    counters = vehicle.counters
    assert counters.rx_bad_frames >= 3
    assert counters.rx_truncated >= 1
    assert counters.rx_unknown_id == 1
    assert counters.setpoints_rejected == 1
    assert not vehicle.armed
    assert c.command(400, 1).result == 0                  # still answering
    assert np.all(np.isfinite(vehicle.x))


def test_many_vehicles_share_one_loop_each_with_its_port_and_system_id(profile, client,
                                                                        stub_thread):
    base = free_ports(5, span=1)
    while not all(udp_port_free(base + 40 + i) for i in range(5)):
        base = free_ports(5, span=1)
    server = StubServer()
    prof = profile("multirotor_velocity")
    for i in range(5):
        add_vehicle(server, prof, i, base_port=base)
    stub_thread(server)
    for i in range(5):
        c = client(base + i)
        hb = c.recv("HEARTBEAT")
        assert hb.get_srcSystem() == i + 1
        assert c.command(400, 1, target=i + 1).result == 0


def test_mission_places_each_vehicle_at_origin_plus_its_initial_output(profile, client,
                                                                       stub_thread):
    base = free_ports(3, span=1)
    pa, pb = profile("paper_follower_a"), profile("paper_follower_b")
    agents = [SimpleNamespace(id="leader1", vehicle=pa, x0=np.array([50.0, -1, 1, 50]),
                              instance=0, role="leader", altitude_m=20.0),
              SimpleNamespace(id="f1", vehicle=pa, x0=np.array([-16.053, 0.14, -1.637, -0.129]),
                              instance=1, role="follower", altitude_m=30.0),
              SimpleNamespace(id="f3", vehicle=pb, x0=np.array([7.639, -0.202, 23.348, 0.42]),
                              instance=2, role="follower", altitude_m=30.0)]
    origin = (47.0, 8.0, 400.0)
    mission = SimpleNamespace(origin=origin, agents=agents)
    server = mission_server(mission, base_port=base)
    stub_thread(server)
    plane = LocalTangentPlane(GeoPoint(*origin))
    for agent in agents:
        c = client(base + agent.instance)
        gp = c.recv("GLOBAL_POSITION_INT")
        assert gp.get_srcSystem() == agent.instance + 1
        n, e, _ = plane.to_ned(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1e3)
        expect = agent.vehicle.model.C @ agent.x0
        assert abs(n - expect[0]) < 0.02 and abs(e - expect[1]) < 0.02
        lp = c.recv("LOCAL_POSITION_NED")
        assert (lp.x, lp.y) == (0.0, 0.0)


def test_default_mission_builds_one_stub_per_agent(mission):
    server = mission_server(mission, base_port=free_ports(len(mission.agents)))
    assert [v.name for v in server.vehicles] == [str(a.id) for a in mission.agents]
    assert [v.system_id for v in server.vehicles] == list(range(1, len(mission.agents) + 1))


def _cli(*args, timeout=20):
    return subprocess.run([sys.executable, "-m", "sim_stub", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_reports_a_port_in_use_and_a_bad_profile_in_one_line(tmp_path):
    base = free_ports(1, span=41)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", base + 40))
    try:
        r = _cli("--profile", "vehicles/multirotor_velocity.toml", "--base-port", str(base),
                 "--duration", "1")
    finally:
        blocker.close()
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert f"{base + 40}" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\ninput = "velocity"\n[model]\nA = [[0, 1]]\n')
    r = _cli("--profile", str(bad))
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "bad.toml" in r.stderr


def test_cli_prints_where_it_listens_and_serves(client):
    base = free_ports(1, span=41)
    c = client(base)
    p = subprocess.Popen([sys.executable, "-m", "sim_stub", "--profile",
                          "vehicles/multirotor_velocity.toml", "--instance", "0", "--base-port",
                          str(base), "--sysid", "7", "--speedup", "2", "--duration", "4"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert f"streaming to 127.0.0.1:{base}" in line and "sysid 7" in line
        hb = c.recv("HEARTBEAT", timeout=10)
        assert hb.get_srcSystem() == 7
        assert c.command(400, 1, target=7).result == 0
        assert p.wait(timeout=15) == 0
    finally:
        p.kill()
        p.wait()
        p.stdout.close()
        p.stderr.close()


@pytest.mark.parametrize("command", [["-m", "sim_stub", "--profile", "vehicles/multirotor_velocity.toml"],
                                     ["-m", "gfmav", "stub", "mission/sitl_quad.toml"]])
def test_both_stub_commands_raise_their_priority_as_the_agents_do(command):
    """A stub at normal priority beside agents at SCHED_RR (or nice -10) is starved and stalls
    a lockstep clock: ``python -m sim_stub`` raises its priority as ``gfmav stub`` does."""
    import os

    base = free_ports(4, span=41)
    p = subprocess.Popen([sys.executable, *command, "--base-port", str(base), "--duration", "4"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={k: v for k, v in os.environ.items() if k != "GFMAV_PRIORITY"})
    try:
        # asked once it listens (its priority is raised before): a fixed wait raced its start,
        # which took more than 2 s on a slow machine
        seen = []
        while not any("listening on" in line for line in seen):
            line = p.stdout.readline()
            assert line, "".join(seen)  # it exited without listening
            seen.append(line)
        assert p.poll() is None, "".join(seen) + p.stdout.read()
        policy, nice = os.sched_getscheduler(p.pid), os.getpriority(os.PRIO_PROCESS, p.pid)
        out, _ = p.communicate(timeout=30)
        out = "".join(seen) + out
    finally:
        p.kill()
    if "normal priority (no permission" in out:
        assert policy == os.SCHED_OTHER
        pytest.skip("no permission to raise the priority here")
    assert policy == os.SCHED_RR or nice <= -10, (policy, nice, out)


def test_count_starts_n_vehicles_of_one_profile_on_their_own_ports_3_m_apart():
    """``python -m sim_stub --count 3``: instances 0..2 with system ids 1..3, each streaming to
    its own port of the layout, vehicle k starting 3 m east of vehicle k-1 (GLOBAL_POSITION_INT
    read by a pymavlink client on each port)."""
    from pymavlink import mavutil

    base = free_ports(3, span=41)
    conns = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + k}") for k in range(3)]
    p = subprocess.Popen([sys.executable, "-m", "sim_stub", "--profile",
                          "vehicles/multirotor_velocity.toml", "--count", "3", "--base-port",
                          str(base), "--duration", "6"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        fixes = []
        for k, c in enumerate(conns):
            # the first waits for the process to start (imports take seconds on a busy machine)
            m = c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5 if k else 30)
            assert m is not None and m.get_srcSystem() == k + 1, (k, m)
            fixes.append((m.lat * 1e-7, m.lon * 1e-7))
        plane = LocalTangentPlane(GeoPoint(*fixes[0], 0.0))
        east = [float(plane.to_ned(lat, lon, 0.0)[1]) for lat, lon in fixes]
        north = [float(plane.to_ned(lat, lon, 0.0)[0]) for lat, lon in fixes]
        assert east == pytest.approx([0.0, 3.0, 6.0], abs=0.05) and max(map(abs, north)) < 0.05
        out, _ = p.communicate(timeout=20)
    finally:
        p.kill()
        for c in conns:
            c.close()
    assert p.returncode == 0 and out.count("listening on udp") == 3, out


def test_a_large_private_fleet_listens_after_its_stream_ports_and_runs_as_array_rows():
    """``--count 60 --base-port B``: more vehicles than the 40 ports between PX4's stream and
    listening ports, so the listening ports follow the block of stream ports (B+60+k) and no
    vehicle streams into another's port; the vehicles run as one fleet, whose summary line
    says how much of it ran as array rows (all of it is idle on the ground here)."""
    import re

    from pymavlink import mavutil

    n = 60
    base = free_ports(1, span=2 * n + 1)
    last = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + n - 1}")
    p = subprocess.Popen([sys.executable, "-m", "sim_stub", "--profile",
                          "vehicles/multirotor_velocity.toml", "--count", str(n), "--base-port",
                          str(base), "--duration", "4"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        m = last.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert m is not None and m.get_srcSystem() == n, m
        out, _ = p.communicate(timeout=30)
    finally:
        p.kill()
        last.close()
    assert p.returncode == 0, out
    ports = [(int(a), int(b)) for a, b in
             re.findall(r"listening on udp 127\.0\.0\.1:(\d+), streaming to 127\.0\.0\.1:(\d+)", out)]
    assert ports == [(base + n + k, base + k) for k in range(n)], ports[:3]
    rows = re.search(r"fleet of 60 'multirotor_velocity': ([\d.]+) % of vehicle-steps as array", out)
    assert rows is not None and float(rows.group(1)) > 95.0, out[-400:]


def test_stubs_started_with_exit_with_parent_stop_when_their_parent_is_killed():
    """``gfmav demo`` starts ``gfmav stub --exit-with-parent`` in a session of its own; if
    the demo is killed (SIGKILL: it cannot stop them), the stubs notice their parent is gone,
    stop and free their ports instead of flying on as orphans."""
    base = free_ports(9, span=41)
    parent = subprocess.Popen(
        ["sh", "-c", f'"{sys.executable}" -m gfmav stub --exit-with-parent --base-port {base} '
                     '& echo $!; wait'],
        cwd=ROOT, stdout=subprocess.PIPE, text=True, start_new_session=True)
    stub_pid = int(parent.stdout.readline())
    try:
        deadline = time.monotonic() + 20
        while udp_port_free(base + 40):          # the first vehicle listens
            assert time.monotonic() < deadline, "the stubs did not start"
            time.sleep(0.1)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        t0 = time.monotonic()
        while _alive(stub_pid):
            assert time.monotonic() - t0 < 5.0, "the orphaned stubs kept running"
            time.sleep(0.1)
        assert udp_port_free(base + 40)
    finally:
        if _alive(stub_pid):
            os.kill(stub_pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False



@pytest.mark.parametrize("count, profile, listen", [(45, "paper_follower_a", "after"),
                                                   (12, "paper_follower_a", "gap"),
                                                   (45, "arducopter_velocity", "gap")])
def test_a_mission_stub_of_more_vehicles_than_the_gap_listens_after_its_stream_ports(
        count, profile, listen):
    """``gfmav stub MISSION --base-port B`` of more PX4-layout vehicles than the 40 ports
    between stream and listening port: vehicle k listens on B+N+k (no vehicle streams into
    another's port); fewer keep SITL's +40, and ArduPilot's +5 never collides."""
    from gfmav.vehicle import load_vehicle

    prof = load_vehicle(profile)
    agents = [SimpleNamespace(id=f"a{k}", instance=k, vehicle=prof, x0=np.zeros(prof.model.n))
              for k in range(count)]
    mission = SimpleNamespace(agents=agents, origin=GeoPoint(47.0, 8.0, 400.0))
    base = 30000
    server = mission_server(mission, base_port=base)
    stride, gap = (10, 5) if prof.autopilot == "ardupilot" else (1, 40)
    offset = count * stride if listen == "after" else gap
    for k, ep in enumerate(server.endpoints):
        assert ep.remote[1] == base + stride * k
        assert ep.local[1] == base + stride * k + offset
