"""The swarm port layout of PX4 and ArduPilot SITL, as the stub serves it: PX4's GCS link and
shared offboard port from instance 10, ArduPilot's SERIAL0 on TCP. Only free ports are bound."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from gfmav.mavlink.codec import mavlink2 as ml
from sim_stub.cli import add_vehicle
from sim_stub.ports import Px4SitlPorts, ardupilot_sitl_tcp_port, px4_sitl_ports
from sim_stub.server import StubServer

from .conftest import ROOT, Client, free_ports, udp_port_free, wait_for

pytestmark = pytest.mark.timeout(60)

ARM = ml.MAV_CMD_COMPONENT_ARM_DISARM


@pytest.mark.parametrize("instance, expected", [
    # ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink: offboard 14580+i -> 14540+i (14549
    # from instance 10 on), GCS link 18570+i -> 14550 (mavlink's DEFAULT_REMOTE_PORT_UDP)
    (0, Px4SitlPorts(14580, 14540, 18570, 14550)),
    (9, Px4SitlPorts(14589, 14549, 18579, 14550)),
    (10, Px4SitlPorts(14590, 14549, 18580, 14550)),
    (40, Px4SitlPorts(14620, 14549, 18610, 14550)),
])
def test_px4_port_rule_matches_px4_rc_mavlink(instance, expected):
    assert px4_sitl_ports(instance) == expected


@pytest.mark.parametrize("instance, port", [(0, 5760), (9, 5850), (10, 5860), (40, 6160)])
def test_ardupilot_serial0_tcp_port_is_5760_plus_10_per_instance(instance, port):
    assert ardupilot_sitl_tcp_port(instance) == port


def _tcp_port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_tcp_base(span: int) -> int:
    for _ in range(50):
        base = free_ports(1, span=span)
        if all(_tcp_port_free(base + k) for k in range(span)):
            return base
    raise RuntimeError("no free TCP port range")


def test_px4_instance_from_10_streams_to_the_shared_port(profile):
    base = free_ports(1, span=60)
    server = StubServer()
    for i in (9, 10, 12):
        add_vehicle(server, profile("multirotor_velocity"), i, base_port=base,
                    px4_shared_port=True)
    remotes = [ep.remote[1] - base for ep in server.endpoints]
    locals_ = [ep.local[1] - base for ep in server.endpoints]
    assert remotes == [9, 9, 9] and locals_ == [49, 50, 52]


def test_api_default_serves_no_extra_ports(profile):
    server = StubServer()
    add_vehicle(server, profile("multirotor_velocity"), 0, base_port=free_ports(1, span=41))
    add_vehicle(server, profile("arducopter_velocity"), 1, base_port=free_ports(1, span=20))
    assert all(ep.links == [] for ep in server.endpoints)


def test_px4_gcs_link_streams_to_the_gcs_port_and_takes_commands(profile, client, stub_thread):
    base = free_ports(1, span=41)
    gcs_local, gcs_port = free_ports(1), free_ports(1)
    server = StubServer()
    vehicle = add_vehicle(server, profile("multirotor_velocity"), 0, base_port=base,
                          boot_delay_s=0.0, gcs_port=gcs_port, gcs_local_base=gcs_local)
    stub = stub_thread(server)
    assert stub.infos[0].gcs == (("127.0.0.1", gcs_local), ("127.0.0.1", gcs_port))
    offboard, gcs = client(base), client(gcs_port)
    offboard.recv("HEARTBEAT")
    hb = gcs.recv("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.autopilot == ml.MAV_AUTOPILOT_PX4
    gcs.recv("LOCAL_POSITION_NED")  # the same streams as on the offboard link
    gcs.conn.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = gcs.recv("COMMAND_ACK", cond=lambda m: m.command == ARM)
    assert ack.result == ml.MAV_RESULT_ACCEPTED and stub.call(lambda: vehicle.armed)
    # what one link commands, the other one sees
    offboard.recv("HEARTBEAT", cond=lambda m: m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)


def test_ardupilot_stub_serves_pymavlink_over_tcp(profile, stub_thread):
    from pymavlink import mavutil

    base = free_ports(1, span=20)
    tcp_base = _free_tcp_base(1)
    server = StubServer()
    vehicle = add_vehicle(server, profile("arducopter_velocity"), 0, base_port=base,
                          boot_delay_s=0.0, tcp_base_port=tcp_base)
    stub = stub_thread(server)
    assert stub.infos[0].tcp == ("127.0.0.1", tcp_base)
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_base}", source_system=255,
                                      source_component=190)
    try:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA
        conn.mav.command_long_send(1, 1, ml.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED
        assert conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5) is not None
        wait_for(lambda: stub.call(lambda: len(server.endpoints[0].links[0].connections)) == 1,
                 what="one TCP client")
    finally:
        conn.close()
    wait_for(lambda: stub.call(lambda: server.endpoints[0].links[0].connections) == [],
             what="the TCP client gone")
    assert vehicle.counters.rx_bad_frames == 0


def test_cli_serves_the_ports_it_is_given_and_turns_them_off(tmp_path):
    base = free_ports(1, span=41)
    gcs_local, gcs_port = free_ports(1), free_ports(1)
    argv = [sys.executable, "-m", "sim_stub", "--profile", "multirotor_velocity",
            "--base-port", str(base), "--gcs-port", str(gcs_port),
            "--gcs-local-base", str(gcs_local), "--duration", "0.5"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert f"GCS link udp 127.0.0.1:{gcs_local} streaming to 127.0.0.1:{gcs_port}" in r.stdout
    r = subprocess.run(argv + ["--no-gcs-link"], capture_output=True, text=True, timeout=30,
                       cwd=ROOT)
    assert r.returncode == 0 and "GCS link" not in r.stdout, r.stdout
    assert udp_port_free(gcs_local)


def test_a_taken_tcp_port_is_a_one_line_error(tmp_path):
    base = free_ports(1, span=20)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "sim_stub", "--profile", "arducopter_velocity",
                            "--base-port", str(base), "--tcp-base-port", str(port),
                            "--duration", "0.5"],
                           capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"tcp 127.0.0.1:{port}" in lines[0], r.stderr


def test_mission_stubs_serve_gcs_links_and_tcp_but_keep_one_stream_port_each(stub_thread):
    from gfmav.mission import load_mission
    from sim_stub.cli import mission_server

    mission = load_mission(ROOT / "mission" / "atmospheric_monitoring.toml")
    n = len(mission.agents)
    base, gcs_local, gcs_port = free_ports(1, span=41 + n), free_ports(1, span=n), free_ports(1)
    server = mission_server(mission, base_port=base, gcs_port=gcs_port, gcs_local_base=gcs_local,
                            tcp_base_port=_free_tcp_base(1))
    px4 = [ep for ep in server.endpoints if ep.vehicle.flavour.name in ("px4", "stub")]
    assert len(px4) == n and len({ep.remote for ep in px4}) == n
    stub = stub_thread(server)
    assert [i.gcs[0][1] - gcs_local for i in stub.infos] == [a.instance for a in mission.agents]
    assert all(i.gcs[1] == ("127.0.0.1", gcs_port) for i in stub.infos)
    assert all(i.tcp is None for i in stub.infos)  # no ArduPilot vehicle in this mission
    c = Client(gcs_port)
    try:
        seen = set()
        wait_for(lambda: seen.add(c.recv("HEARTBEAT").get_srcSystem()) or len(seen) == n,
                 timeout=10, what="every vehicle's heartbeat on the one GCS port")
    finally:
        c.close()
