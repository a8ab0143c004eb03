"""A vehicle power-cycled in flight (``StubServer.reboot``): it comes back on the ground at
home, disarmed, its clock from 0. Its agent must notice (the clock went back), prepare it
again (streams, arm, climb, the external mode) and bring it back into its formation, while
its neighbours, which leave it out meanwhile, keep theirs. Real UDP, real Zenoh, one process
per agent, on the wall clock."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log, run_mission
from tests.runtime.machine import FLOWN, skipped_fraction

pytestmark = [pytest.mark.timeout(240)]

T_END = 30.0
"""Long enough after the latest return the test allows (REJOINED_BY_S) for the returning
vehicle to converge from its home as the others do from the start (about 14 s): until it has,
the potential fields rightly pull its neighbours too (a CI run whose agent came back late saw
agent 5 0.99 m off its slot 2 s before a 22 s end)."""
REJOINED_BY_S = 14.0
REBOOT_AFTER_S, DOWN_S = 4.0, 2.0
AGENT = "7"
UNDISTURBED = ("1", "2", "3", "4")
"""The other group's followers: they neither hear agent 7 (the mission's graph) nor feel its
field (pairs within groups)."""


def _ticks(path: Path) -> list[dict]:
    return [r for r in read_tick_log(path)[0] if "k" in r]


def _tracking_error(r: dict) -> float:
    """|y - (C0 x0 + h)|: the follower's distance from its slot around its leader's state."""
    x0, h = np.array(r["x0_leader"]), np.array(r["h"])
    return float(np.linalg.norm(np.array(r["y"]) - (x0[[0, 2]] + h[[0, 2]])))


@pytest.fixture(scope="module")
def rebooted(mission, paper_design, tmp_path_factory):
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    base = free_udp_base(len(mission.agents))
    server = mission_server(mission, base_port=base)
    target = next(ep for ep in server.endpoints if ep.vehicle.name == AGENT)
    out = tmp_path_factory.mktemp("restart")
    lines: list[str] = []
    server.log = lines.append

    async def main(stub):
        async def inject():
            while not any(f"[{AGENT}] OFFBOARD confirmed" in s for s in lines):
                await asyncio.sleep(0.02)
            await asyncio.sleep(REBOOT_AFTER_S)
            stub.call(server.reboot, target, DOWN_S)

        task = asyncio.create_task(inject())
        urls = {a.id: f"udpin:127.0.0.1:{base + a.instance}" for a in mission.agents}
        try:
            return await run_mission(mission, paper_design, out, t_end=T_END,
                                     zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                     mavlink_urls=urls, log=lines.append, clock="wall")
        finally:
            task.cancel()

    with StubThread(server) as stub:
        result = asyncio.run(main(stub))
    return result, lines, target.reboots, out / "agents"


def test_the_agent_prepares_its_restarted_vehicle_again_and_it_rejoins(rebooted):
    result, lines, reboots, logs = rebooted
    assert reboots == 1
    assert any(f"[{AGENT}] vehicle 9 is back disarmed (restarted 1x); preparing it again" in s
               for s in lines), [s for s in lines if s.startswith(f"[{AGENT}]")]
    assert any(f"[{AGENT}] vehicle 9 prepared again; OFFBOARD confirmed" in s for s in lines)
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    ticks = _ticks(logs / f"{AGENT}.jsonl")
    degraded = [r["t"] for r in ticks if r.get("degraded")]
    # down for 2 s, then booting, arming and climbing 10 m: degraded for a few seconds
    assert 3.0 < len(degraded) / 50.0 < 12.0, len(degraded)
    flying = [r for r in ticks if not r.get("degraded") and r["t"] > degraded[-1]]
    assert flying and flying[0]["t"] < REJOINED_BY_S
    # it comes back from its home, tens of metres from its slot, and converges again
    assert _tracking_error(flying[0]) > 5.0
    assert _tracking_error(ticks[-1]) < 1.0, _tracking_error(ticks[-1])


def _worst_late(logs: Path, agent: str) -> float:
    """The agent's largest distance from its slot over the last 2 s of the run."""
    late = [r for r in _ticks(logs / f"{agent}.jsonl") if r["t"] > T_END - 2.0]
    assert late, agent
    lost = [r["t"] for r in late if r.get("degraded")]
    assert not lost, f"agent {agent}: its vehicle lost at t = {lost[0]:.2f} s"
    return max(_tracking_error(r) for r in late)


def test_its_neighbours_keep_their_formation_meanwhile(rebooted):
    """They leave the lost agent out, and it comes back with a current estimate of its leader
    (its distributed observer ran on while its vehicle was down), so it does not pull theirs:
    at the end they are within 0.3 m of their slots, or no farther than the other group's
    followers, on which agent 7 has no effect. (On a machine too slow for nine agents at 50 Hz
    on the wall clock every follower drifts, whatever happened to agent 7: runs with the
    followers of group 1 0.5-0.9 m off their slots had agents 5 and 6 0.2-0.38 m off. A slow day's
    CI run, its agents skipping 14-21 % of their ticks: group 1 up to 1.95 m off, agents 5
    and 6 0.47 m. A run that skipped a quarter of its ticks fails: tests/runtime/machine.py.)"""
    result, _, _, logs = rebooted
    for a in UNDISTURBED:
        assert AGENT not in read_tick_log(logs / f"{a}.jsonl")[1]["neighbours"], a
    skipped = skipped_fraction(result.loop)
    assert skipped < FLOWN, f"{skipped:.1%} of the ticks skipped: not flown at 50 Hz"
    others = max(_worst_late(logs, a) for a in UNDISTURBED)
    for agent in ("5", "6"):
        worst = _worst_late(logs, agent)
        assert worst < max(0.3, others), (agent, worst, others)
