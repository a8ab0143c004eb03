"""Lockstep with the controllers, over real UDP with pymavlink: a setpoint stamped with the
vehicle's ``time_boot_ms`` holds the stub's clock until the next one, so a controller slower
than its period still gets exactly the zero-order hold it computed; one that falls silent is
released after ``gate_timeout_s``; unstamped setpoints never hold the clock."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from gfmav.core.dynamics import zoh
from gfmav.errors import ConfigError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.codec import position_target_type_mask
from gfmav.runtime.priority import raised_priority
from sim_stub.cli import add_vehicle
from sim_stub.server import StubServer

from .conftest import free_ports, wait_for

pytestmark = pytest.mark.timeout(60)

HOLD = 0.02
ACC = position_target_type_mask(acc_ne=True)


@pytest.fixture(autouse=True)
def _at_the_stubs_priority():
    """The stub's thread (and its client) at the priority ``gfmav stub`` takes, as the agents
    do (SCHED_RR as root): these tests time the stub's clock against real time, and at normal
    priority, next to the other worker's lockstep runs, a stub's free-running clock ran 0.74 s
    in 1.21 s of wall time (a CI run)."""
    with raised_priority():
        yield


def _accel(c, a, stamp_ms: int = 0) -> None:
    c.mav.set_position_target_local_ned_send(stamp_ms, 1, 1, ml.MAV_FRAME_LOCAL_NED, ACC,
                                             0, 0, 0, 0, 0, 0, float(a[0]), float(a[1]), 0, 0, 0)


def _lockstep_in_the_air(profile, client, stub_thread, interval_us: int, gate_timeout_s: float,
                         lean: bool = False, others: int = 0):
    """A lockstep stub server with one vehicle over real UDP, streaming LOCAL_POSITION_NED
    every ``interval_us``, armed and hovering after its takeoff: (profile, server, vehicle,
    its StubThread, its pymavlink client). ``others``: that many more vehicles, on the
    ground with no client (``server.vehicles[1:]``); ``lean``: the server's repeats for many
    controllers."""
    base = free_ports(1, span=41 + others)
    prof = profile("paper_follower_b")
    server = StubServer(lockstep=True, tick_s=0.01, hold_s=HOLD, gate_timeout_s=gate_timeout_s,
                        lean_repeats=lean)
    vehicle = add_vehicle(server, prof, 0, base_port=base)
    for k in range(others):
        add_vehicle(server, prof, 1 + k, base_port=base, telemetry_rate_hz=1e6 / interval_us)
    stub = stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    c.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us)
    assert c.command(400, 1).result == 0
    assert c.command(ml.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7).result == 0
    wait_for(lambda: stub.call(lambda: vehicle.mode) == "AUTO.LOITER", timeout=15,
             what="takeoff done")
    return prof, server, vehicle, stub, c


def _engaged_stamping(c) -> int:
    """Stream unstamped setpoints for 1.2 s, switch to OFFBOARD, then send the first stamped
    setpoint, for a 20 ms gate ahead of the clock: that gate's time (ms)."""
    for _ in range(60):
        _accel(c, (0.0, 0.0))
        time.sleep(0.02)
        c.drain()
    assert c.command(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
    c.drain()
    first = c.recv("LOCAL_POSITION_NED").time_boot_ms
    t0_ms = first + 100 - first % 20
    _accel(c, (0.0, 0.0), t0_ms)
    return t0_ms


def test_a_slow_controller_gets_exactly_the_hold_it_computed(profile, client, stub_thread):
    # a short release (the default waits 5 s for a stalled controller)
    prof, server, vehicle, stub, c = _lockstep_in_the_air(profile, client, stub_thread, 10_000,
                                                          0.25)

    # unstamped setpoints: the clock runs in real time
    t_sim0, t_wall0 = stub.call(lambda: vehicle.t), time.monotonic()
    while time.monotonic() - t_wall0 < 1.2:
        _accel(c, (0.0, 0.0))
        time.sleep(0.02)
        c.drain()  # 100 Hz telemetry fills a UDP receive buffer in about a second
    assert c.command(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
    ran = stub.call(lambda: vehicle.t) - t_sim0
    assert ran == pytest.approx(time.monotonic() - t_wall0, abs=0.15)
    assert stub.call(lambda: vehicle.mode) == "OFFBOARD"

    # a controller that needs 3 periods per tick: every interval is still the exact hold
    Ad, Bd = zoh(prof.model.A, prof.model.B, HOLD)
    c.drain()
    first = c.recv("LOCAL_POSITION_NED").time_boot_ms
    t0_ms = first + 100 - first % 20   # ahead: the clock free-runs to it, then holds
    _accel(c, (0.0, 0.0), t0_ms)
    states, commands = [], []
    wall = time.monotonic()
    for k in range(1, 26):
        t_ms = t0_ms + 20 * k
        c.recv("LOCAL_POSITION_NED", cond=lambda m, t_ms=t_ms: m.time_boot_ms >= t_ms)
        t, x = stub.call(lambda: (vehicle.t, vehicle.x.copy()))
        states.append((t, x))
        time.sleep(3 * HOLD)
        u = np.array([2.0 * math.sin(0.7 * k), 1.5 * math.cos(0.4 * k)], np.float32).astype(float)
        commands.append(u)
        _accel(c, u, t_ms)
    wall = time.monotonic() - wall
    for k in range(24):
        t, x = states[k]
        t_next, x_next = states[k + 1]
        assert t == pytest.approx((t0_ms + 20 * (k + 1)) * 1e-3, abs=1e-9)
        assert t_next - t == pytest.approx(HOLD, abs=1e-9)
        np.testing.assert_allclose(x_next, Ad @ x + Bd @ commands[k], rtol=0, atol=1e-12)
    assert wall > 25 * 3 * HOLD  # the clock waited: 0.5 s simulated took > 1.5 s
    assert server.gate_waits >= 20

    # silence: the clock stays at the last stamp + hold for gate_timeout_s, then runs on
    held = (t0_ms + 20 * 26) * 1e-3
    wait_for(lambda: stub.call(lambda: vehicle.t) >= held - 1e-9, timeout=1.0, what="last hold")
    time.sleep(0.1)
    assert stub.call(lambda: vehicle.t) == pytest.approx(held, abs=1e-9)
    assert vehicle.counters.lockstep_releases == 0
    wait_for(lambda: vehicle.counters.lockstep_releases == 1, timeout=2.0, what="release")
    wait_for(lambda: stub.call(lambda: vehicle.t) > held + 0.2, timeout=2.0, what="clock runs")


def test_a_controller_ticking_on_the_sample_at_its_gate_gets_it_from_any_stream(
        profile, client, stub_thread):
    """A 40 Hz stream is 25 ms, not a whole number of 10 ms physics steps (ArduPilot's
    SET_MESSAGE_INTERVAL takes whole milliseconds): its samples fall on a 20 ms gate only
    now and then. A controller that ticks on the sample at its tick time gets one at every
    gate, the stream's or one sent there, and the clock never waits for a release."""
    _, _, vehicle, stub, c = _lockstep_in_the_air(profile, client, stub_thread, 25_000, 1.0)
    t0_ms = _engaged_stamping(c)
    seen = []
    for k in range(1, 41):
        t_ms = t0_ms + 20 * k
        m = c.recv("LOCAL_POSITION_NED", timeout=3.0,
                   cond=lambda m, t_ms=t_ms: m.time_boot_ms >= t_ms)
        seen.append(m.time_boot_ms - t_ms)
        _accel(c, (0.1, 0.0), t_ms)
    print(f"40 ticks on a 25 ms stream: sample - tick time {sorted(set(seen))} ms, "
          f"releases {vehicle.counters.lockstep_releases}")
    assert vehicle.counters.lockstep_releases == 0
    assert seen == [0] * 40


def test_with_many_controllers_a_vehicle_not_waited_for_repeats_only_a_stale_sample(
        profile, client, stub_thread):
    """Lockstep for a host of many agents (``lean_repeats``): while the clock waits for one
    controller, every other vehicle repeats its latest sample only once it has sent no new
    one for ``LEAN_ALIVE_S``, then every ``ALIVE_REPEAT_S`` (its controller must not take it
    for lost), not every 50 ms of every wait (at about 90 ms a step, a 100-agent host read
    0.7 repeated samples per tick) nor once every step of a slow host (130-150 ms a step:
    1.6-1.9 samples per tick)."""
    from sim_stub.server import ALIVE_REPEAT_S, LEAN_ALIVE_S

    _, server, vehicle, stub, c = _lockstep_in_the_air(profile, client, stub_thread, 20_000,
                                                       2.0, lean=True, others=1)
    other = server.vehicles[1]
    t_ms = _engaged_stamping(c)
    repeats = {}
    for answer_s in (0.06, 0.15, 0.35):
        before = other.counters.lockstep_repeats
        for _ in range(8):
            t_ms += 20
            c.recv("LOCAL_POSITION_NED", timeout=3.0, cond=lambda m, t=t_ms: m.time_boot_ms >= t)
            time.sleep(answer_s)
            _accel(c, (0.0, 0.0), t_ms)
        repeats[answer_s] = other.counters.lockstep_repeats - before
    print(f"repeats of the vehicle not waited for in 8 steps: {repeats}")
    assert vehicle.counters.lockstep_releases == 0
    # every step sends it a fresh sample
    assert repeats[0.06] <= 1 and repeats[0.15] <= 1
    # a standing clock: from LEAN_ALIVE_S on, one every ALIVE_REPEAT_S (the wait checks every
    # 50 ms), until the step's new sample
    per_step = int((0.35 - LEAN_ALIVE_S) / ALIVE_REPEAT_S + 1e-9) + 1
    assert 8 * (per_step - 1) - 2 <= repeats[0.35] <= 8 * per_step + 2


def test_a_hold_that_is_not_a_whole_number_of_physics_steps_is_refused(profile):
    server = StubServer(lockstep=True, hold_s=0.015)
    with pytest.raises(ConfigError, match="whole number of physics steps"):
        add_vehicle(server, profile("paper_follower_a"), 0, base_port=free_ports(1, span=41))
    with pytest.raises(ValueError, match="needs lockstep"):
        StubServer(hold_s=0.02)


# --- the gate logic without sockets: an instant controller against StubServer's lockstep tick

def _stamped(ms: int, a=(0.0, 0.0)):
    return ml.MAVLink_set_position_target_local_ned_message(
        ms, 1, 1, ml.MAV_FRAME_LOCAL_NED, ACC, 0, 0, 0, 0, 0, 0, float(a[0]), float(a[1]), 0, 0, 0)


def _offboard_at(profile, feeder, t0: float, speedup: float = 1.0):
    """A lockstep server with one PX4-stub vehicle in OFFBOARD, its clock at ``t0``."""
    from gfmav.mavlink.modes import PX4_MULTIROTOR
    from sim_stub.clock import ManualClock

    server = StubServer(ManualClock(), lockstep=True, tick_s=0.01, speedup=speedup, hold_s=HOLD,
                        gate_timeout_s=0.05)
    v = add_vehicle(server, profile("paper_follower_b"), 0, base_port=free_ports(1, span=41))
    v.start_at(t0 - 3.0)   # powered on late in a lockstep simulation: its time is the simulation's
    f = feeder(v)
    f.send(ml.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    f.send(ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_NAV_TAKEOFF, 0, *[math.nan] * 7))
    v.advance(t0 - 1.5 - v.t)
    for _ in range(60):   # >= 1 s of setpoints, then OFFBOARD
        f.send(_stamped(0))
        v.advance(0.02)
    f.send(ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_DO_SET_MODE, 0,
                                           *PX4_MULTIROTOR.command_params("OFFBOARD"), 0, 0, 0, 0))
    assert v.mode == "OFFBOARD" and v.armed
    server.clock.advance_to(v.t)
    server._t_ns = round(v.t * 1e9)
    return server, v, f


@pytest.mark.parametrize("t0, speedup", [(3.0, 1.0), (171.0, 1.0), (3600.0, 1.0), (3.0, 3.0),
                                         (3.0, 1.5)])
def test_an_instant_controller_is_never_released(profile, feeder, t0, speedup):
    """Hours into a run (no drift of the clock against the physics grid) and with ticks
    longer than the hold (``--speedup``), every tick's sample comes and is answered."""
    import asyncio

    server, v, f = _offboard_at(profile, feeder, t0, speedup)
    step_ns = round(server.tick_s * speedup * 1e9)
    stamps = []

    async def go():
        for _ in range(300):
            if v.gate_t() <= v.t + 1e-9 or v.stamp_t is None:   # the clock waits for us
                ms = round(v.t * 1e3)
                assert ms % 20 == round(t0 * 1e3) % 20 or not stamps  # on the tick grid
                f.send(_stamped(ms))
                stamps.append(ms)
            await server._lockstep_tick(step_ns)
            server.advance_to(server.clock.now())

    t_start = v.t
    asyncio.run(go())
    elapsed = v.t - t_start
    assert v.counters.lockstep_releases == 0
    assert elapsed >= 300 * min(server.tick_s * speedup, HOLD) / 2   # it did run
    assert np.all(np.diff(stamps) == 20)                             # every tick, once
    assert abs((stamps[-1] - stamps[0]) * 1e-3 - elapsed) <= HOLD + 1e-9


def test_reordered_and_stale_stamps_neither_hold_nor_move_the_gate_back(profile, feeder):
    server, v, f = _offboard_at(profile, feeder, 3.0)
    ms = round(v.t * 1e3)
    f.send(_stamped(ms, (1.0, 0.0)))
    f.send(_stamped(ms - 20, (9.0, 9.0)))        # arrives late: older than the one in force
    assert v.stamp_t == pytest.approx(ms * 1e-3)
    assert v.counters.setpoints_stale == 1
    np.testing.assert_allclose(v.target.u, [1.0, 0.0])
    v.advance(0.1)
    f.send(_stamped(ms + 20, (2.0, 0.0)))        # its interval is over: applied, holds nothing
    assert v.stamp_t == pytest.approx(ms * 1e-3) and v.gate_t() < v.t
    np.testing.assert_allclose(v.target.u, [2.0, 0.0])


def test_a_new_engagement_does_not_wait_for_the_old_stamps(profile, feeder):
    from gfmav.mavlink.modes import PX4_MULTIROTOR

    server, v, f = _offboard_at(profile, feeder, 3.0)
    f.send(_stamped(round(v.t * 1e3)))
    assert v.gate_t() < math.inf
    old = v.stamp_t
    v.set_mode("AUTO.LOITER")
    assert v.gate_t() == math.inf
    for _ in range(60):   # a controller streaming before it asks for OFFBOARD again
        v.advance(0.02)
        f.send(_stamped(round(v.t * 1e3)))
    assert v.stamp_t == old  # not taken outside the external mode
    v.advance(0.01)
    f.send(ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_DO_SET_MODE, 0,
                                           *PX4_MULTIROTOR.command_params("OFFBOARD"), 0, 0, 0, 0))
    assert v.mode == "OFFBOARD" and v.stamp_t is None and v.gate_t() == math.inf
