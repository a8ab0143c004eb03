"""Stopping a run: SIGTERM to ``gfmav run`` leaves every vehicle holding within about a
second, stops every agent, writes the recording and metrics of what was flown and exits
130; the next run takes the hovering vehicles where they are, and flies to its end when its
supervisor is killed (the run rebuilt by ``gfmav report``). ArduPilot stubs (the hold is
a GUIDED position target), one process per agent, the wall clock."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gfmav.mission import load_mission
from gfmav.runtime.priority import raised_priority
from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log

pytestmark = [pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[2]
MISSION = ROOT / "mission" / "sitl_quad.toml"


def _run(m, base, out: Path, *extra: str) -> subprocess.Popen:
    urls = [f"--mavlink={a.id}=udpin:127.0.0.1:{base + 10 * a.instance}" for a in m.agents]
    return subprocess.Popen(
        [sys.executable, "-m", "gfmav", "run", str(MISSION), "--out", str(out), "--json",
         "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--insecure", *urls, *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _mission_time(out: Path, m) -> float:
    """How far the slowest agent has flown (-1 before every agent ticks)."""
    last = []
    for a in m.agents:
        ts = [r["t"] for r in read_tick_log(out / "agents" / f"{a.id}.jsonl")[0] if "t" in r]
        last.append(max(ts) if ts else -1.0)
    return min(last)


def _agents_alive(out: Path) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if b"agent" in cmd and str(out).encode() in cmd:
                pids.append(int(d.name))
    return pids


def test_sigterm_holds_every_vehicle_writes_the_run_and_the_next_run_works(tmp_path):
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    m = load_mission(MISSION)
    base = free_udp_base(10 * len(m.agents), listen_offset=5)
    server = mission_server(m, base_port=base)

    def holding():
        return all(v.mode == "GUIDED" and v.target is not None and v.target.pos_ne is not None
                   and not v.target.times_out and v.in_air for v in server.vehicles)

    # the vehicles at the agents' priority, as ``gfmav run`` flies (run_mission): at normal
    # priority the agents (SCHED_RR) starve a stub hosted here on a slow machine
    with raised_priority(), StubThread(server) as stub:
        first = tmp_path / "first"
        proc = _run(m, base, first)
        deadline = time.monotonic() + 90
        while _mission_time(first, m) < 3.0:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        assert not stub.call(holding)  # flying the formation: velocity setpoints
        t_sig = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        while not stub.call(holding):
            assert time.monotonic() - t_sig < 5.0, "the vehicles were not left holding"
            time.sleep(0.02)
        held_after = time.monotonic() - t_sig
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, err[-2000:]
        assert err.startswith("warning: --insecure: the agents' Zenoh bus is plain TCP"), err[:300]
        assert not _agents_alive(first)
        summary = json.loads((first / "metrics.json").read_text())
        assert summary["interrupted"]["flown_s"] >= 3.0
        assert (first / "run.mcap").stat().st_size > 0
        assert summary["final_tracking_error_max"] is not None
        print(f"every vehicle holding {held_after:.2f} s after SIGTERM")
        assert held_after < 1.5

        # the next run takes the hovering vehicles where they are; its supervisor is killed
        # (SIGKILL: nothing of it runs) 2 s into the mission. The agents fly on to the end,
        # write their summaries, leave their vehicles holding, and gfmav report rebuilds the
        # run (once, the leaders died of the broken pipe 12 s on and no run.mcap was written)
        second = tmp_path / "second"
        proc = _run(m, base, second, "--t-end", "6", "--verbose")
        deadline = time.monotonic() + 90
        while _mission_time(second, m) < 2.0:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        proc.kill()
        _, err = proc.communicate(timeout=10)
        assert err.count("already flying") == len(m.agents), err[-2000:]
        while _agents_alive(second):
            assert time.monotonic() < deadline, "agents still running"
            time.sleep(0.2)
        assert stub.call(holding)
        for a in m.agents:
            _, end = read_tick_log(second / "agents" / f"{a.id}.jsonl")
            assert end is not None and end["summary"]["ticks"] >= 6 * m.rate_hz, a.id
            said = (second / "agents" / f"{a.id}.out").read_text()
            assert "stdout gone" in said and "released in" in said, (a.id, said[-500:])
        assert not (second / "run.mcap").exists()
        rep = subprocess.run([sys.executable, "-m", "gfmav", "report", str(second)],
                             capture_output=True, text=True, timeout=120)
        assert rep.returncode == 0, rep.stderr[-2000:]
        assert "rebuilt 6 s from agents/*.jsonl" in rep.stderr, rep.stderr
        summary = json.loads((second / "metrics.json").read_text())
        assert summary["rebuilt"]["agents_without_summary"] == []
        assert summary["rebuilt"]["flown_s"] == pytest.approx(6.0)
        assert summary["safety_violations"] == 0 and summary["final_tracking_error_max"] is not None
    assert os.path.exists(second / "run.mcap")
