"""The SITL mission (``mission/sitl_quad.toml``: ArduCopter profiles, GUIDED velocity
setpoints) flown by every agent against ArduPilot-flavoured stub vehicles, which parse
setpoints as ArduCopter does: the formation must fly, match its offline twin, keep the band
and leave every copter hovering where it ended. The same mission flies on real SITL in
``tests/sitl``."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from gfmav.core.design import design
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.runtime.cli import initial_states
from gfmav.runtime.supervisor import free_port, free_udp_base, read_tick_log, run_mission
from gfmav.sampled_sim import simulate_sampled

pytestmark = [pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[2]
T_END = 30.0


@pytest.fixture(scope="module", params=["sitl_quad",
                                        pytest.param("sitl_quad_attitude", marks=pytest.mark.full)])
def flown(request, tmp_path_factory):
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    m = load_mission(ROOT / "mission" / f"{request.param}.toml")
    d = design(m.problem())
    n = len(m.agents)
    base = free_udp_base(10 * n, listen_offset=5)
    # lockstep: up to four times real time (six agents keep up with about 2.5 here; the
    # clock waits when they do not)
    server = mission_server(m, base_port=base, lockstep=True, speedup=4.0)
    out = tmp_path_factory.mktemp(request.param)
    urls = {a.id: f"udpin:127.0.0.1:{base + 10 * a.instance}" for a in m.agents}
    lines: list[str] = []
    with StubThread(server):
        result = asyncio.run(run_mission(m, d, out, t_end=T_END, zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                         mavlink_urls=urls, log=lines.append, clock="vehicle"))
        modes = {v.name: (v.mode, v.armed, v.alt_m, v.target) for v in server.vehicles}
        speeds = {v.name: float(np.linalg.norm(v.velocity_ne_m_s)) for v in server.vehicles}
    # the stub flies the profile's inner loop (delay, acceleration bound) as the twin does
    twin = simulate_sampled(m, d, t_end=T_END, initial_states=initial_states(m, result.run))
    return m, result, metrics(result.run), metrics(twin), lines, modes, speeds


def test_the_sitl_mission_flies_on_arducopter_stubs_like_its_twin(flown):
    m, result, live, twin, lines, _, _ = flown
    assert all(c == 0 for c in result.exit_codes.values()), result.exit_codes
    assert live["safety_violations"] == 0
    s = m.safety.params
    for g in live["groups"].values():
        assert s.D_CA_min < g["min_distance"] and g["max_distance"] < s.D_CM_max
    te, te_twin = live["final_tracking_error_max"], twin["final_tracking_error_max"]
    assert te < 0.5 and te <= 3 * te_twin + 0.02, (te, te_twin)
    assert not any("does not follow" in ln for ln in lines)


def test_every_copter_is_left_hovering_in_guided_where_it_ended(flown):
    m, _, _, _, lines, modes, speeds = flown
    for a in m.agents:
        mode, armed, alt, target = modes[a.id]
        assert mode == "GUIDED" and armed, (a.id, mode, armed)
        assert alt == pytest.approx(a.altitude_m, abs=0.5)
        assert target is not None and target.pos_ne is not None and not target.times_out
        assert any(f"[{a.id}] released in GUIDED holding" in ln for ln in lines)


def _one_vehicle(profile: str, **params):
    """A stub server with one vehicle of ``vehicles/<profile>`` (its parameters changed by
    ``params``), and where a client reaches it: ``(server, base port, origin)``."""
    from gfmav.mavlink.geo import GeoPoint
    from gfmav.vehicle import load_vehicle
    from sim_stub.cli import add_vehicle
    from sim_stub.server import StubServer

    base = free_udp_base(10, listen_offset=5)
    server = StubServer(None)
    origin = GeoPoint(-35.363261, 149.165230, 584.0)
    add_vehicle(server, load_vehicle(ROOT / "vehicles" / profile), 0, origin=origin,
                x0=np.zeros(4), name="c", base_port=base)
    server.vehicles[0].params.update(params)
    return server, base, origin


def _prepare(base: int, origin, ap, alt: float):
    """``ap.prepare`` of the stub's vehicle to ``alt`` from a client of its own: the
    vehicle's mode, whether it is armed, and its altitude after."""
    from gfmav.runtime.vehicle import VehicleClient

    async def run():
        v = VehicleClient(f"udpin:127.0.0.1:{base}", origin, 1)
        await v.open()
        try:
            await v.wait_heartbeat(10)
            for mid, hz in ((32, 20), (33, 5), (245, 2), (242, 1)):
                await v.set_message_interval(mid, hz)
            await ap.prepare(v, alt)
            return ap.mode_name(v), v.armed, v.sample.alt_m
        finally:
            v.close()
    return asyncio.run(run())


def test_a_copter_left_hovering_is_taken_where_it_is_by_the_next_run():
    from gfmav.runtime.autopilot import strategy_for
    from sim_stub.server import StubThread

    server, base, origin = _one_vehicle("arducopter_velocity.toml")
    said: list[str] = []
    with StubThread(server):
        first = _prepare(base, origin, strategy_for("ardupilot", "multirotor", said.append), 8.0)
        second = _prepare(base, origin, strategy_for("ardupilot", "multirotor", said.append),
                          12.0)
    assert first[0] == "GUIDED" and first[2] == pytest.approx(8.0, abs=0.5)
    assert second[0] == "GUIDED" and second[2] == pytest.approx(12.0, abs=0.5)
    assert any("already flying" in s for s in said)


@pytest.mark.parametrize("autopilot, profile, delay_param", [
    ("ardupilot", "arducopter_velocity.toml", "DISARM_DELAY"),
    ("px4", "multirotor_velocity.toml", "COM_DISARM_PRFLT")])
def test_a_vehicle_that_disarmed_before_its_takeoff_is_armed_again(autopilot, profile,
                                                                    delay_param):
    """Armed and idle on the ground, an autopilot disarms itself after its delay (10 s by
    default); a takeoff that reaches it later (a lossy link's retries, a busy machine) is
    refused. ``prepare`` arms it again and takes off. Here the delay is 3 s and the first
    takeoff waits until the vehicle has disarmed."""
    from gfmav.runtime.autopilot import strategy_for
    from sim_stub.server import StubThread

    server, base, origin = _one_vehicle(profile, **{delay_param: 3.0})
    said: list[str] = []
    ap = strategy_for(autopilot, "multirotor", said.append)
    takeoff, calls = ap.takeoff, []

    async def late_takeoff(v, alt_m):
        calls.append(alt_m)
        if len(calls) == 1:
            await v.wait_for(lambda: not v.armed, 10.0, "the vehicle disarmed")
        await takeoff(v, alt_m)
    ap.takeoff = late_takeoff
    with StubThread(server):
        _, armed, alt = _prepare(base, origin, ap, 6.0)
    assert armed and alt == pytest.approx(6.0, abs=0.5)
    assert len(calls) == 2, calls
    assert any("disarmed before its takeoff: arming again" in s for s in said), said


def test_a_px4_follower_with_a_disturbance_estimate_flies_the_mixed_mission_like_its_twin(tmp_path):
    """The mixed SITL mission (tests/sitl/sitl_mixed.toml: an ArduCopter leader, a PX4
    follower on ``px4_velocity``) on the stubs, lockstep: the follower's agent runs the
    observer with the input-disturbance estimate, logs it, and flies as its twin does. The
    stub flies the profile exactly, so the estimate stays near zero."""
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    m = load_mission(ROOT / "tests" / "sitl" / "sitl_mixed.toml")
    assert {a.id: a.vehicle.disturbance for a in m.agents} == {"L": "none", "F": "input"}
    d = design(m.problem())
    base = free_udp_base(10 * len(m.agents), listen_offset=5)
    server = mission_server(m, base_port=base, lockstep=True, speedup=4.0)
    # each flavour at its autopilot's port layout: where each vehicle streams to
    urls = {ep.vehicle.name: f"udpin:127.0.0.1:{ep.remote[1]}" for ep in server.endpoints}
    assert sorted(urls) == ["F", "L"]
    lines: list[str] = []
    with StubThread(server):
        result = asyncio.run(run_mission(m, d, tmp_path, t_end=20.0,
                                         zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                         mavlink_urls=urls, log=lines.append, clock="vehicle"))
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-10:])
    ticks, _ = read_tick_log(tmp_path / "agents" / "F.jsonl")
    dhat = np.array([r["dhat"] for r in ticks if "dhat" in r])
    assert len(dhat) > 0.9 * len(ticks) and np.all(np.isfinite(dhat))
    assert np.abs(dhat[len(dhat) // 2:]).max() < 0.1, np.abs(dhat).max(axis=0)
    live = metrics(result.run)
    twin = metrics(simulate_sampled(m, d, t_end=20.0, initial_states=initial_states(m, result.run)))
    te, te_twin = live["final_tracking_error_max"], twin["final_tracking_error_max"]
    print(f"mixed on stubs: final {te:.4f} m, twin {te_twin:.4f} m, "
          f"|d̂| late max {np.abs(dhat[len(dhat) // 2:]).max():.4f}")
    assert live["safety_violations"] == 0
    assert te < 0.1 and abs(te - te_twin) < 0.05, (te, te_twin)
