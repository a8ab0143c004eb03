"""``gfmav run``, secure by default: the default mission on lockstep stub vehicles with every
agent a mutual-TLS client of the run's router and its access control, a short horizon. The
keys are ``gfmav keys`` output where ``gfmav run`` looks for them without being told
(``./<mission>.keys`` for the embedded default mission)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log, wait_for_ports

pytestmark = [pytest.mark.timeout(120)]

T_END = 4.0


def test_default_mission_flies_over_tls_with_access_control(mission, tmp_path, monkeypatch):
    from gfmav.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["keys"]) == 0
    keys = tmp_path / f"{mission.name}.keys"
    assert (keys / "ca.crt").is_file()
    base = free_udp_base(len(mission.agents))
    stub = subprocess.Popen([sys.executable, "-m", "gfmav", "stub", "--base-port", str(base),
                             "--lockstep"], stdout=open(tmp_path / "stubs.log", "w"),
                            stderr=subprocess.STDOUT)
    out = tmp_path / "run"
    try:
        wait_for_ports([base + 40 + a.instance for a in mission.agents], 30.0)
        urls = [f"--mavlink={a.id}=udpin:127.0.0.1:{base + a.instance}" for a in mission.agents]
        run = subprocess.run(
            [sys.executable, "-m", "gfmav", "run", "--out", str(out), "--json", "--in-process",
             "--clock", "vehicle", "--t-end", repr(T_END),
             "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", *urls],
            capture_output=True, text=True, timeout=100, cwd=tmp_path)
    finally:
        stub.terminate()
        stub.wait(10)
    assert run.returncode == 0, (run.stdout[-2000:], run.stderr[-2000:])
    summary = json.loads(run.stdout)
    assert json.loads((out / "metrics.json").read_text()).keys() == summary.keys()
    for key in ("groups", "safety_violations", "loop", "counters", "final_tracking_error_max"):
        assert key in summary, key
    c = summary["counters"]
    assert c["agents_failed"] == [] and c["agents_without_summary"] == []
    assert c["neighbour_states_refused"] == 0 and c["neighbour_states_malformed"] == 0
    assert summary["safety_violations"] == 0
    assert c["degraded_ticks"] == 0
    received = 0
    for a in mission.agents:
        rows, final = read_tick_log(out / "agents" / f"{a.id}.jsonl")
        assert final is not None and rows, a.id
        assert max(r["t"] for r in rows if "t" in r) >= T_END - 2.0 / mission.rate_hz, a.id
        if not a.is_leader:  # every neighbour's state reached it through the router
            assert final["neighbours"], a.id
            assert all(n["received"] > 0 for n in final["neighbours"].values()), a.id
            received += sum(n["received"] for n in final["neighbours"].values())
    # the router's queue waits 10 ms before dropping (gfmav.bus.session): with Zenoh's 1 ms
    # this run lost 1-2 % of the states (120-290), measured
    assert c["neighbour_states_lost"] <= 0.002 * received, (c["neighbour_states_lost"], received)
