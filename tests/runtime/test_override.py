"""An operator's override on the live chain: a ground station (pymavlink, over each PX4-like
stub's GCS link, as QGroundControl reaches PX4 SITL on 18570+i) switches follower 3 to
AUTO.LOITER and disarms follower 6 in flight while every link is healthy. Their agents must
not take them back (no mode change, no arming: only a position target where the vehicle is,
which no other mode flies); follower 3, switched back to OFFBOARD by the operator, is handed
back and flies the formation again. A vehicle that left OFFBOARD because its link was lost
is still taken back (``tests/runtime/test_faults.py``). Lockstep on the stubs' clock."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from gfmav.mavlink.modes import mode_table
from gfmav.runtime.lifecycle import EXPLAINED_S
from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log, run_mission
from sim_stub.modes import FORCE_MAGIC

pytestmark = [pytest.mark.timeout(240)]

T_END = 14.0
LOITER_AT, BACK_AT, DISARM_AT = 4.0, 8.0, 5.0
ml = mavutil.mavlink


def _mission_time(logs: Path) -> float:
    rows = [r for r in read_tick_log(logs / "5.jsonl")[0] if "k" in r] if (logs / "5.jsonl").exists() else []
    return rows[-1]["t"] if rows else -1.0


FLIGHTS = 3
"""The override is flown again (at most this many flights) when its precondition failed: a
loaded host can starve the stub thread half a second, the agent counts its vehicle lost,
and an operator's change within EXPLAINED_S of that is rightly taken for the failsafe's."""


def _interrupted_before(lines_at, events_at, agent_id: str, event: str) -> str | None:
    """A line of ``agent_id`` saying its vehicle was lost within EXPLAINED_S before the
    operator's ``event`` (wall times), or None."""
    t = events_at.get(event)
    for at, line in lines_at:
        if t is not None and line.startswith(f"[{agent_id}]") and " lost (" in line \
                and t - EXPLAINED_S <= at <= t:
            return line
    return None


@pytest.fixture(scope="module")
def overridden(mission, paper_design, tmp_path_factory):
    for k in range(FLIGHTS):
        flown, lines_at, events_at = _fly_overridden(mission, paper_design, tmp_path_factory)
        why = (_interrupted_before(lines_at, events_at, "3", "loiter")
               or _interrupted_before(lines_at, events_at, "6", "disarm"))
        if why is None:
            return flown
        print(f"flight {k + 1}: the link was not healthy before the override ({why}); again")
    pytest.fail(f"{FLIGHTS} flights, each with a vehicle lost just before the override")


def _fly_overridden(mission, paper_design, tmp_path_factory):
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    n = len(mission.agents)
    base, gcs_base = free_udp_base(n), free_udp_base(n)
    server = mission_server(mission, base_port=base, lockstep=True, speedup=2.0,
                            gcs_port=free_udp_base(1), gcs_local_base=gcs_base)
    vehicles = {v.name: v for v in server.vehicles}
    out = tmp_path_factory.mktemp("override")
    logs = out / "agents"
    events: dict[str, float] = {}
    events_at: dict[str, float] = {}
    lines_at: list[tuple[float, str]] = []
    table = mode_table("px4", "multirotor")

    def gcs(agent_id: str):
        a = mission.agent(agent_id)
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_base + a.instance}",
                                       source_system=255, source_component=190)
        return c, a.instance + 1

    def set_mode(agent_id: str, name: str) -> None:
        c, sysid = gcs(agent_id)
        c.mav.command_long_send(sysid, 1, ml.MAV_CMD_DO_SET_MODE, 0,
                                *table.command_params(name), 0, 0, 0, 0)

    def force_disarm(agent_id: str) -> None:
        c, sysid = gcs(agent_id)
        c.mav.command_long_send(sysid, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE_MAGIC,
                                0, 0, 0, 0, 0)

    async def operator():
        while True:
            t = _mission_time(logs)
            if "loiter" not in events and t >= LOITER_AT:
                set_mode("3", "AUTO.LOITER")
                events["loiter"], events_at["loiter"] = t, time.monotonic()
            if "disarm" not in events and t >= DISARM_AT:
                force_disarm("6")
                events["disarm"], events_at["disarm"] = t, time.monotonic()
            if "back" not in events and t >= BACK_AT:
                set_mode("3", "OFFBOARD")
                events["back"], events_at["back"] = t, time.monotonic()
            if len(events) == 3 or t >= T_END:
                return
            await asyncio.sleep(0.02)

    async def main():
        task = asyncio.create_task(operator())
        result = await run_mission(mission, paper_design, out, t_end=T_END,
                                   zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                   mavlink_urls={a.id: f"udpin:127.0.0.1:{base + a.instance}"
                                                 for a in mission.agents},
                                   log=log, clock="vehicle")
        await task
        return result

    lines: list[str] = []

    def log(line: str) -> None:
        lines.append(line)
        lines_at.append((time.monotonic(), line))

    with StubThread(server) as stub:
        result = asyncio.run(main())
        final = stub.call(lambda: {k: (v.mode, v.armed) for k, v in vehicles.items()})
    return (result, lines, events, logs, final), lines_at, events_at


def test_a_mode_changed_by_an_operator_is_not_taken_back_until_handed_back(overridden):
    result, lines, events, logs, final = overridden
    assert set(events) == {"loiter", "disarm", "back"}, events
    said = [s for s in lines if s.startswith("[3]")]
    override = [s for s in said if "operator override" in s]
    assert len(override) == 1 and "switched to AUTO.LOITER by somebody else" in override[0], said[-10:]
    assert not any("re-engaging" in s for s in said), said
    assert any("handed back (OFFBOARD)" in s for s in said), said[-10:]
    ticks = [r for r in read_tick_log(logs / "3.jsonl")[0] if "k" in r]
    # while overridden it ticked on (its state published for its neighbours), and after the
    # hand-back it flew the formation again, to the end, where it released its vehicle
    assert ticks[-1]["t"] >= T_END - 0.1
    assert any("released in AUTO.LOITER" in s for s in said) and final["3"][1] is True, final
    _, summary = read_tick_log(logs / "3.jsonl")
    assert summary["override"] is None
    assert result.exit_codes["3"] == 0


def test_a_vehicle_disarmed_in_flight_by_an_operator_is_not_armed_again(overridden):
    result, lines, events, logs, final = overridden
    said = [s for s in lines if s.startswith("[6]")]
    assert any("disarmed by somebody else" in s and "operator override" in s for s in said), said[-10:]
    assert not any("preparing it again" in s for s in said), said
    assert final["6"][1] is False, final                    # never armed again
    _, summary = read_tick_log(logs / "6.jsonl")
    assert summary["override"] == "disarmed"
    assert any("left to its operator (disarmed" in s for s in said), said[-5:]
    assert result.exit_codes["6"] == 0


def test_the_others_fly_on(overridden):
    result, lines, events, logs, final = overridden
    for a in ("1", "2", "4", "5", "7", "L1", "L2"):
        assert result.exit_codes[a] == 0, (a, lines[-20:])
        assert not any(s.startswith(f"[{a}]") and "operator override" in s for s in lines)
