"""Faults at run time on the live chain: a vehicle that stops answering and comes back, and
a neighbour's process that dies. Real UDP, real Zenoh, one process per agent; free-running
on the wall clock, and in lockstep on the stubs' clock (where a silent controller must not
stop the others' clock for more than the stub's gate timeout)."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

import pytest

from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log, run_mission

pytestmark = [pytest.mark.timeout(240)]

T_END = 14.0
SILENT_FROM, SILENT_FOR = 4.0, 3.0
KILL_AT = 6.0


def _ticks(path: Path) -> list[dict]:
    return [r for r in read_tick_log(path)[0] if "k" in r]


def _pid_of(agent_id: str, log: Path) -> int | None:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in cmd and agent_id.encode() in cmd and str(log).encode() in cmd:
            return int(d.name)
    return None


@pytest.fixture(scope="module", params=["wall", pytest.param("vehicle", marks=pytest.mark.full)])
def faulty(request, mission, paper_design, tmp_path_factory):
    from sim_stub.cli import mission_server
    from sim_stub.faults import LossyLink
    from sim_stub.server import StubThread

    clock = request.param
    base = free_udp_base(len(mission.agents))
    # lockstep: twice real time at most (the clock waits for agents that do not keep up)
    server = mission_server(mission, base_port=base, lockstep=clock == "vehicle",
                            speedup=2.0 if clock == "vehicle" else 1.0)
    link = LossyLink(seed=1)
    target = next(ep for ep in server.endpoints if ep.vehicle.name == "7")
    server._wrappers[id(target)] = link.wrap
    out = tmp_path_factory.mktemp(f"faults-{clock}")
    logs = out / "agents"
    events: dict[str, float] = {}

    async def inject():
        # follow the mission time in agent 5's log, then act
        while True:
            ticks = _ticks(logs / "5.jsonl")
            t = ticks[-1]["t"] if ticks else -1.0
            if "silenced" not in events and t >= SILENT_FROM:
                link.loss_in = link.loss_out = 1.0
                events["silenced"] = t
            if "restored" not in events and t >= SILENT_FROM + SILENT_FOR:
                link.loss_in = link.loss_out = 0.0
                events["restored"] = t
            if "killed" not in events and t >= KILL_AT:
                pid = _pid_of("6", logs / "6.jsonl")
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    events["killed"] = t
            if len(events) == 3 or t >= T_END:
                return
            await asyncio.sleep(0.05)

    async def main():
        urls = {a.id: f"udpin:127.0.0.1:{base + a.instance}" for a in mission.agents}
        task = asyncio.create_task(inject())
        result = await run_mission(mission, paper_design, out, t_end=T_END,
                                   zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                   mavlink_urls=urls, log=lines.append, clock=clock)
        await task
        return result

    lines: list[str] = []
    with StubThread(server):
        result = asyncio.run(main())
    result.clock = clock
    result.releases = {v.name: v.counters.lockstep_releases for v in server.vehicles}
    return result, lines, events, logs


def test_a_silent_vehicle_is_detected_within_2_s_and_its_agent_resumes(faulty):
    result, lines, events, logs = faulty
    assert "silenced" in events and "restored" in events
    ticks = _ticks(logs / "7.jsonl")
    degraded = [r["t"] for r in ticks if r.get("degraded")]
    assert degraded, "agent 7 never reported its vehicle lost"
    said = [s for s in lines if s.startswith("[7]") and ("lost" in s or "back" in s
                                                          or "degraded" in s)]
    after = [t for t in degraded if t >= events["silenced"]]
    assert after and after[0] <= events["silenced"] + 2.0, (degraded[:3], said)
    # a short gap before the silence is reported too: in 2 of about 10 wall-clock runs the
    # stub (in the test's process) sent nothing for 0.5 s just after the start, cause not
    # known. The agent must have had its vehicle back before the silence
    early = [t for t in degraded if t < events["silenced"]]
    assert not early or any(not r.get("degraded") for r in ticks
                            if max(early) < r["t"] < events["silenced"]), (early[-3:], said)
    # back after the link returns (a stalled machine may flag a tick later on; the end is clean)
    assert any(not r.get("degraded") for r in ticks if r["t"] > events["restored"] + 1.5)
    assert not any(r.get("degraded") for r in ticks if r["t"] > T_END - 2.0)
    assert any("[7] vehicle 9 lost" in s for s in lines)
    assert any("[7] vehicle 9 back" in s for s in lines)
    # the offboard-loss failsafe put the vehicle in HOLD; the agent took it back
    assert any(s.startswith("[7] vehicle in") and "re-engaging" in s for s in lines)
    assert result.exit_codes["7"] == 0


def test_a_dead_neighbour_does_not_stop_the_others(faulty):
    result, lines, events, logs = faulty
    assert "killed" in events
    assert result.exit_codes["6"] != 0
    for agent in ("5", "7", "1", "L2"):
        assert result.exit_codes[agent] == 0, agent
        ticks = _ticks(logs / f"{agent}.jsonl")
        assert ticks[-1]["t"] >= T_END - 0.1
    # agent 5 saw its neighbour 6 go missing and carried on without it
    # (a tick whose own vehicle was late, on a loaded host, reads no neighbours: degraded)
    late = [r for r in _ticks(logs / "5.jsonl") if r["t"] > events["killed"] + 1.0]
    flown = [r for r in late if not r.get("degraded")]
    assert len(flown) > 0.8 * len(late) and all("6" in r["missing"] for r in flown)
    # in lockstep the stub stopped waiting for the dead agent's (and the silent vehicle's)
    # setpoints; nobody else's
    if result.clock == "vehicle":
        assert result.releases["6"] >= 1 and result.releases["7"] >= 1
        assert all(n <= 2 for name, n in result.releases.items() if name not in ("6", "7")), \
            result.releases


def test_degraded_state_reaches_the_neighbours_and_they_leave_it_out(faulty):
    _, _, events, logs = faulty
    # while its vehicle was silent, agent 7 still published that it is degraded: agent 5
    # heard it (never missing) and kept its frozen estimate out of its observer and fields
    during = [r for r in _ticks(logs / "5.jsonl")
              if events["silenced"] + 1.0 < r["t"] < events["restored"] - 0.2]
    assert during and not any("7" in r.get("missing", []) for r in during)
    assert all("7" in r.get("degraded_peers", []) for r in during)
    late = [r for r in _ticks(logs / "5.jsonl") if r["t"] > events["restored"] + 2.0]
    assert late and not any("7" in r.get("degraded_peers", []) for r in late)
