"""A stub vehicle power-cycled in flight (``StubServer.reboot``, ``gfmav stub --reboot``):
silent while off, then on the ground at home, disarmed, in its initial mode, its clock
(``time_boot_ms``) from 0 and its sequence numbers from 0, as a restarted autopilot; read by
a client on the vehicle's UDP port."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gfmav.mavlink.codec import Codec
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.vehicle import load_vehicle
from sim_stub.clock import ManualClock
from sim_stub.faults import RebootSchedule
from sim_stub.server import StubServer, StubThread
from sim_stub.vehicle import StubVehicle

ROOT = Path(__file__).resolve().parents[2]


def _drain(sock, codec) -> list:
    out = []
    while True:
        try:
            out.extend(codec.decode(sock.recv(4096)).messages)
        except BlockingIOError:
            return out


def test_a_rebooted_vehicle_is_silent_then_boots_on_the_ground_at_home_with_its_clock_from_0():
    prof = load_vehicle(ROOT / "vehicles" / "multirotor_velocity.toml")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.setblocking(False)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    server = StubServer(clock=ManualClock())
    v = StubVehicle(prof, system_id=3, telemetry_rate_hz=50.0, x0=[5.0, 0, -2.0, 0],
                    boot_delay_s=0)
    v.arm()
    v.alt_m = v.alt_target_m = 10.0
    v.set_mode("OFFBOARD")
    v.target = None
    ep = server.add(v, remote=client.getsockname())
    codec = Codec(200, 1)
    with StubThread(server, run=False) as stub:
        schedule = RebootSchedule([(v.name, 1.0, 0.3)])
        before = []
        for k in range(150):                       # 1.5 s flying: the reboot falls due at 1 s
            stub.step(1)
            stub.call(schedule.check, server)
            if k % 10 == 0:
                time.sleep(0.002)
                before += _drain(client, codec)
        assert ep.down_until is not None and not schedule.pending
        time.sleep(0.05)
        before += _drain(client, codec)
        stub.step(20)                              # off: nothing is sent
        time.sleep(0.05)
        assert _drain(client, codec) == []
        time.sleep(0.3)
        for _ in range(20):                        # booted again
            stub.step(1)
        time.sleep(0.05)
        after = _drain(client, codec)
    client.close()
    assert ep.reboots == 1
    lpn_before = [m for m in before if m.get_type() == "LOCAL_POSITION_NED"]
    lpn_after = [m for m in after if m.get_type() == "LOCAL_POSITION_NED"]
    assert lpn_before[-1].time_boot_ms >= 1000 and lpn_before[-1].z < -9.0
    assert lpn_after and lpn_after[0].time_boot_ms <= 20
    assert np.allclose([lpn_after[-1].x, lpn_after[-1].y, lpn_after[-1].z], 0.0, atol=1e-6)
    assert after[0].get_seq() == 0
    hb = [m for m in after if m.get_type() == "HEARTBEAT"]
    assert hb and not hb[-1].base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
    new = ep.vehicle
    assert new is not v and new.mode == new.flavour.initial_mode and new.system_id == 3
    assert np.allclose(new.position_ne_m, [5.0, -2.0])       # at its home, not where it flew


def test_reboot_names_a_known_agent():
    p = subprocess.run([sys.executable, "-m", "gfmav", "demo", "--reboot", "9@10:2"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "has no agent '9'" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_in_lockstep_a_rebooted_vehicle_reads_the_simulations_time():
    """Under a lockstep clock the vehicles share the simulation's time: the rebooted vehicle
    boots at it (booting for its boot delay from then), on the ground at home."""
    prof = load_vehicle(ROOT / "vehicles" / "multirotor_velocity.toml")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    server = StubServer(lockstep=True)
    v = StubVehicle(prof, system_id=2, telemetry_rate_hz=50.0, boot_delay_s=0.5)
    ep = server.add(v, remote=client.getsockname())
    with StubThread(server, run=False) as stub:
        stub.step(200)
        stub.call(server.reboot, ep, 0.0)
        stub.step(1)
        stub.step(1)
        new = stub.call(lambda: ep.vehicle)
        t, booting = stub.call(lambda: (new.t, new.booting))
    client.close()
    assert new is not v and abs(t - 2.02) < 1e-9 and booting
    assert new.boot_delay_s == pytest.approx(2.51)
