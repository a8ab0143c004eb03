"""Injected time: speedup, lockstep ticking, and running a mission's stubs for a while."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import numpy as np
import pytest

from sim_stub.cli import add_vehicle, run_mission_stubs
from sim_stub.clock import ManualClock, RealTimeClock
from sim_stub.server import StubServer

from .conftest import free_ports

pytestmark = pytest.mark.timeout(30)


def test_real_time_clock_runs_speedup_times_faster():
    now = [100.0]
    clock = RealTimeClock(speedup=5.0, time_fn=lambda: now[0])
    now[0] += 2.0
    assert clock.now() == pytest.approx(10.0)
    clock.slip(1.0)
    assert clock.now() == pytest.approx(9.0)
    with pytest.raises(ValueError):
        ManualClock().advance(-1.0)


def test_lockstep_run_advances_exactly_one_tick_of_simulated_time_per_tick(profile):
    server = StubServer(lockstep=True, speedup=3.0, tick_s=0.01)
    add_vehicle(server, profile("multirotor_velocity"), 0, base_port=free_ports(1, span=41))

    async def go():
        await server.start()
        try:
            task = asyncio.ensure_future(server.run())
            while server.clock.now() < 1.5:
                await asyncio.sleep(0.01)
            server.stop()
            await task
        finally:
            await server.close()

    asyncio.run(go())
    v = server.vehicles[0]
    assert v.t == pytest.approx(server.clock.now(), abs=v.dt)
    assert v.steps == round(v.t / v.dt)
    # every tick moves the ManualClock by tick_s * speedup (a whole number of physics steps)
    assert (server.clock.now() / 0.03) == pytest.approx(round(server.clock.now() / 0.03))


def test_run_mission_stubs_prints_one_line_per_vehicle_and_a_summary(profile):
    pa = profile("paper_follower_a")
    agents = [SimpleNamespace(id=f"a{i}", vehicle=pa, x0=np.zeros(4), instance=i) for i in range(3)]
    lines = []
    run_mission_stubs(SimpleNamespace(origin=(47.0, 8.0, 400.0), agents=agents),
                      base_port=free_ports(3, span=1), duration_s=0.3, out=lines.append,
                      speedup=4.0)
    assert sum("listening on udp" in s for s in lines) == 3
    assert sum("messages in" in s for s in lines) == 3


def test_a_vehicle_started_late_has_the_time_and_schedule_of_one_that_stepped_there(profile):
    """``start_at`` (a vehicle powered on in a running lockstep simulation) lands on the
    physics grid where every step since 0 would have brought it, bit for bit, and is
    armable and streaming from then on."""
    from sim_stub.vehicle import StubVehicle

    p = profile("paper_follower_b")
    for t in (0.0, 0.004, 7.3, 61.0 + 1e-9):
        stepped, started = StubVehicle(p), StubVehicle(p)
        stepped.advance(t)
        started.start_at(t)
        assert (started.steps, started.t) == (stepped.steps, stepped.t), t
        assert started.t == started.steps * started.dt
        assert started.boot_delay_s == pytest.approx(p.stub.boot_delay_s + started.t)
        assert min(started._next_due.values()) == started.t
    late = StubVehicle(p)
    late.start_at(3600.0)
    late.advance(1.0)                        # steps on from there, on the same grid
    assert late.t == late.steps * late.dt == pytest.approx(3601.0)
    with pytest.raises(RuntimeError, match="already run"):
        late.start_at(7200.0)
