"""``gfmav sitl``: the launch plan, its one-line errors, and a real launch of one instance.

The real launch runs ``gfmav sitl`` inside a private network namespace (``unshare -n``), so
the mission's fixed instance numbers and ports (14550+10 I, 5501+10 I, 5760+10 I...) cannot
collide with anything else on the machine."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gfmav.errors import ConfigError
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.mission import load_mission
from gfmav.sitl import plan_fleet, run_command

from .conftest import HERE, ROOT, SPEEDUP, _sitl_binary

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(120)]

MISSION = HERE / "sitl_pair.toml"


def gfmav(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gfmav", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=60, **kw)


def test_plan_puts_each_copter_at_origin_plus_its_initial_output_on_its_own_port(tmp_path):
    m = load_mission(MISSION)
    plan = plan_fleet(m, tmp_path)
    plane = LocalTangentPlane(GeoPoint(m.origin.lat_deg, m.origin.lon_deg, m.origin.alt_m))
    assert [p.agent_id for p in plan] == ["L", "F"]
    for p, a in zip(plan, m.agents, strict=True):
        assert (p.instance, p.system_id, p.url) == (a.instance, a.instance + 1,
                                                    f"udpin:127.0.0.1:{14550 + 10 * a.instance}")
        north, east, _ = plane.to_ned(p.home.lat_deg, p.home.lon_deg, p.home.alt_m)
        np.testing.assert_allclose([north, east], a.vehicle.model.C @ a.x0, atol=1e-6)
        assert p.home.alt_m == m.origin.alt_m and p.workdir == tmp_path / f"inst-{a.id}"
        argv = p.argv(Path("/bin/arducopter"), None, 5)
        assert argv[argv.index("-I") + 1] == str(a.instance)
        assert argv[argv.index("--serial0") + 1] == f"udpclient:127.0.0.1:{14550 + 10 * a.instance}"
    moved = plan_fleet(m, tmp_path, base_port=30000, agents=["F"])
    assert [(p.agent_id, p.serial0_port) for p in moved] == [("F", 30010)]
    assert run_command("m.toml", moved, 30000, 5.0) == \
        "gfmav run m.toml --mavlink F=udpin:127.0.0.1:30010 --clock vehicle"
    assert run_command(None, plan, None, 1.0) == "gfmav run"


@pytest.mark.parametrize("args,env,message", [
    (("--agents", "1"), {}, "flies 'paper_follower_a' (autopilot stub), not an ArduPilot or PX4 profile"),
    ((str(MISSION), "--binary", "/nonexistent/arducopter"), {}, "/nonexistent/arducopter (--binary) not found"),
    ((str(MISSION),), {"GFMAV_SITL": str(MISSION)}, "($GFMAV_SITL) is not executable"),
    ((str(MISSION), "--agents", "F,nobody"), {}, "no agent 'nobody'"),
    ((str(MISSION), "--boot-speedup", "0.5"), {}, "--boot-speedup must be at least --speedup (1), got 0.5"),
    ((str(MISSION), "--boot-speedup", "5", "--no-wait"), {}, "--boot-speedup needs --wait"),
])
def test_errors_are_one_line(args, env, message):
    r = gfmav("sitl", *args, env={**os.environ, **env})
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gfmav: error: ") and message in lines[0], r.stderr


def test_a_taken_port_is_a_one_line_error_and_nothing_starts(tmp_path):
    from tests.stub.conftest import free_ports

    base = free_ports(2, stride=10)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", base + 10))     # F is instance 1
        r = gfmav("sitl", str(MISSION), "--agents", "F", "--binary", "/bin/true", "--defaults",
                  str(MISSION), "--base-port", str(base), "--workdir", str(tmp_path))
    assert r.returncode == 2
    assert r.stderr.strip() == (f"gfmav: error: SITL F (instance 1): udp port {base + 10} is in use "
                                "(another SITL or controller?)")
    assert not (tmp_path / "pids.json").exists()


def _unshare_works() -> bool:
    try:
        return subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True,
                              timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


CLOCK_PROBE = """
import time
from pymavlink import mavutil
c = mavutil.mavlink_connection("udpin:127.0.0.1:14560", source_system=255)
c.wait_heartbeat(timeout=10)
def boot_s():
    for _ in range(5):
        c.mav.command_long_send(2, 1, 512, 0, 2, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE SYSTEM_TIME
        m = c.recv_match(type="SYSTEM_TIME", blocking=True, timeout=1)
        if m is not None:
            return m.time_boot_ms / 1000.0, time.monotonic()
    raise SystemExit("no SYSTEM_TIME")
t0, w0 = boot_s()
time.sleep(3)
t1, w1 = boot_s()
print((t1 - t0) / (w1 - w0))
"""
"""Vehicle seconds per wall second of instance 1 (system 2), from two SYSTEM_TIME replies."""


def test_gfmav_sitl_launches_waits_armable_releases_the_port_and_stops_on_sigterm(tmp_path):
    binary = _sitl_binary()
    if not _unshare_works():
        pytest.skip("no private network namespace here (unshare -n needs root or user namespaces)")
    workdir = tmp_path / "fleet"
    cmd = (f'ip link set lo up && exec "{sys.executable}" -m gfmav sitl "{MISSION}" --agents F '
           f'--boot-speedup {SPEEDUP:g} --binary "{binary}" --workdir "{workdir}" --json --timeout 90')
    p = subprocess.Popen(["unshare", "-n", "sh", "-c", cmd], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    pids: list[int] = []
    try:
        line = p.stdout.readline()           # one JSON object once every vehicle is armable
        assert line, p.stderr.read() if p.poll() is not None else "no output"
        doc = json.loads(line)
        # no gfmav keys output beside the mission: throw-away keys in the fleet's folder
        # (at --speedup 1, on the wall clock)
        assert doc["ready"] and doc["run"] == f"gfmav run {MISSION} --secure {workdir / 'keys'}"
        assert (workdir / "keys" / "ca.crt").is_file()
        (v,) = doc["vehicles"]
        assert (v["agent"], v["instance"], v["sysid"], v["url"]) == ("F", 1, 2, "udpin:127.0.0.1:14560")
        pids = [v["pid"]]
        recorded = json.loads((workdir / "pids.json").read_text())
        assert [i["pid"] for i in recorded["instances"]] == pids
        assert Path(f"/proc/{pids[0]}/cmdline").read_bytes().split(b"\0")[0].decode() == str(binary)
        # the port is free again, and the vehicle sends there: heartbeats only (1 Hz: 4 s
        # of them, at --speedup 1)
        probe = ("from pymavlink import mavutil; import collections, json, time; "
                 "c = mavutil.mavlink_connection('udpin:127.0.0.1:14560'); n = collections.Counter(); "
                 "t = time.monotonic() + 4\n"
                 "while time.monotonic() < t:\n"
                 "    m = c.recv_match(blocking=True, timeout=0.2)\n"
                 "    n.update([m.get_type()] if m else [])\n"
                 "print(json.dumps(n))")
        seen = subprocess.run(["nsenter", "-t", str(p.pid), "-n", sys.executable, "-c", probe],
                              capture_output=True, text=True, timeout=30)
        kinds = json.loads(seen.stdout.strip() or "{}")
        assert kinds.get("HEARTBEAT", 0) >= 3, seen
        assert set(kinds) <= {"HEARTBEAT", "TIMESYNC", "STATUSTEXT"}, kinds
        # booted at --boot-speedup, it flies at --speedup 1: its clock (SYSTEM_TIME, asked
        # for twice) keeps the wall clock's pace
        rate = subprocess.run(["nsenter", "-t", str(p.pid), "-n", sys.executable, "-c", CLOCK_PROBE],
                              capture_output=True, text=True, timeout=30)
        assert rate.returncode == 0, rate.stderr
        assert 0.8 < float(rate.stdout) < 1.25, rate.stdout
        assert recorded["boot_speedup"] == SPEEDUP and recorded["speedup"] == 1.0
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 0, p.stderr.read()
        deadline = time.monotonic() + 10
        while _alive(pids[0]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pids[0])
        assert not (workdir / "pids.json").exists()
        assert "armable after" in p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for pid in pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_mixed_mission_plans_arducopter_and_px4_each_from_its_profile(tmp_path):
    from gfmav.sitl import SitlInstance, px4_ports

    m = load_mission(Path(__file__).parent / "sitl_mixed.toml")
    plan = {p.agent_id: p for p in plan_fleet(m, tmp_path, base_port=30000)}
    L, F = plan["L"], plan["F"]
    assert (L.autopilot, L.kind, L.serial0_port) == ("ardupilot", "ArduCopter", 30000)
    # PX4's API link is 14540+I whatever --base-port says; it sets MAV_SYS_ID = I + 1 itself
    assert (F.autopilot, F.kind, F.instance, F.system_id) == ("px4", "PX4", 1, 2)
    assert F.url == "udpin:127.0.0.1:14541" and F.ports() == [("udp", 14541)] + px4_ports(1)
    env = F.env(1.0)
    plane = LocalTangentPlane(GeoPoint(m.origin.lat_deg, m.origin.lon_deg, m.origin.alt_m))
    north, east, _ = plane.to_ned(float(env["PX4_HOME_LAT"]), float(env["PX4_HOME_LON"]),
                                  float(env["PX4_HOME_ALT"]))
    a = m.agent("F")
    assert np.allclose([north, east], (a.vehicle.model.C @ a.x0)[:2], atol=0.01)
    assert env["PX4_PARAM_SDLOG_MODE"] == "-1" and "PX4_SIM_SPEED_FACTOR" not in env
    assert F.env(4.0)["PX4_SIM_SPEED_FACTOR"] == "4" and L.env(4.0) == {}
    argv = F.argv(tmp_path / "bin", tmp_path / "px4", 1.0)
    assert argv == [str(tmp_path / "bin" / "px4"), "-d", "-i", "1", str(tmp_path / "px4" / "etc")]
    assert isinstance(F, SitlInstance)


def test_a_px4_agent_above_instance_9_is_one_line(tmp_path):
    text = (Path(__file__).parent / "sitl_mixed.toml").read_text()
    path = tmp_path / "m.toml"
    # ten more PX4 followers push F's instance past 9
    extra = "".join(f'\n[[followers]]\nid = "G{k}"\ngroup = "g"\nvehicle = "multirotor_velocity"\n'
                    f'x0 = [{3.0 * k}, 0.0, -8.0, 0.0]\n' for k in range(10))
    path.write_text(text.replace("[topology]", extra + "\n[topology]"))
    (tmp_path / "vehicles").mkdir()
    (tmp_path / "vehicles" / "ardupilot_copter.toml").write_text(
        (Path(__file__).parent / "vehicles" / "ardupilot_copter.toml").read_text())
    with pytest.raises(ConfigError, match=r"PX4 SITL takes instances 0\.\.9"):
        plan_fleet(load_mission(path), tmp_path)
