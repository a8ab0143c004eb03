"""The crossing matrix (tests/crossing.py) flown by every agent against ArduPilot-flavoured
stub vehicles in lockstep; the stubs fly the profiles' inner-loop delay and acceleration
bound (gfmav.core.plant) as ArduCopter does, so that a barrier that fails on SITL fails here.
With the braking barrier no follower comes within D_CA,min; law (21) alone does."""

from __future__ import annotations

import asyncio
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gfmav.core.design import design
from gfmav.errors import GfmavError
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.runtime.cli import initial_states
from gfmav.runtime.run_files import counters
from gfmav.runtime.supervisor import free_port, free_udp_base, run_mission
from gfmav.sampled_sim import simulate_sampled
from tests.crossing import (
    CASES,
    RANDOM_STARTS,
    closest_by_group,
    fleet_mission,
    group_of_copy,
    mission_with_starts,
    starts,
)

pytestmark = [pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[2]
T_END = 20.0


def _fly(name, case, tmp_path, barrier="braking", seed=0, preflight=True, vertical=None):
    shipped = ROOT / "mission" / f"{name}.toml"
    m0 = load_mission(shipped)
    # the agents read the mission from its file
    m = load_mission(mission_with_starts(shipped, m0, starts(m0, case, seed), tmp_path / "m.toml",
                                         barrier=barrier, vertical=vertical))
    assert m.safety.barrier == barrier
    for k in (1, 2):
        (tmp_path / f"flight{k}").mkdir(exist_ok=True)
    try:
        return _fly_mission(m, tmp_path / "flight1", T_END, preflight=preflight)
    except GfmavError as e:
        if "before the start" not in str(e):
            raise
        # a lockstep start that a starved host held past the agents' patience (a CI run:
        # "vehicle 5: no telemetry for 10 s before the start"): nothing flew; once more
        print(f"the run did not start ({e}); flown again")
        return _fly_mission(m, tmp_path / "flight2", T_END, preflight=preflight)


def _fly_mission(m, tmp_path, t_end, **run):
    """``m`` flown by its agents against its own stubs in lockstep (``run``: more of
    :func:`run_mission`'s options), and its twin from the states they started from."""
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    d = design(m.problem())
    base = free_udp_base(10 * len(m.agents), listen_offset=5)
    server = mission_server(m, base_port=base, lockstep=True, speedup=4.0)
    urls = {a.id: f"udpin:127.0.0.1:{base + 10 * a.instance}" for a in m.agents}
    lines: list[str] = []
    with StubThread(server):
        result = asyncio.run(run_mission(m, d, tmp_path / "run", t_end=t_end,
                                         zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                         mavlink_urls=urls, log=lines.append, clock="vehicle",
                                         **run))
    twin = simulate_sampled(m, d, t_end=t_end, initial_states=initial_states(m, result.run))
    return m, result, twin, lines


@pytest.mark.parametrize("name,case,seed", [("sitl_quad", "headon", 0),
                                            ("sitl_quad_attitude", "line", 0)])
def test_crossing_followers_keep_d_ca_min_on_delayed_stubs(name, case, seed, tmp_path):
    """Two cases with an agent per process and the pre-flight check (the whole matrix is
    below: ``make test-matrix``)."""
    m, result, twin, lines = _fly(name, case, tmp_path, seed=seed)
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-20:])
    flown, predicted = closest_by_group(result.run), closest_by_group(twin)
    age = result.loop["neighbour_age_max_ms"]
    print(f"{name} {case}: stub {flown}, twin {predicted}, neighbour age max {age:.1f} ms")
    # lockstep's contract with the twin: every neighbour one tick old (a loaded host once left
    # them 2-3 ticks old, and the run 0.73 m from its twin); older only where an agent waited
    # for one in vain and said so (a CI run starved by the SITL tier beside it, once)
    vain = [line for line in lines if "for the previous tick within" in line]
    assert age == pytest.approx(1e3 / m.rate_hz, abs=0.5) or vain, (age, result.loop["agents"])
    assert len(vain) <= 2, vain
    # where the followers were at the go and at the start (a CI run's attitude case once
    # started where its twin, too, came to 1.43 m)
    went = [line for line in lines if line.startswith("pre-flight")]
    start = {a.id: np.round(a.vehicle.model.C @ x, 2).tolist()
             for a, x in zip(m.followers, initial_states(m, result.run) or [], strict=False)}
    for g, D in flown.items():
        assert D > m.safety.params.D_CA_min, (g, flown, predicted, went, start)
        # the same inner loop and the same law: the twin predicts the stub's closest approach
        assert abs(D - predicted[g]) < 0.3, (g, flown, predicted)
    assert metrics(result.run)["safety_violations"] == 0


FLEET_CASES = [(c, 0) for c in CASES] + [("random", s) for s in range(RANDOM_STARTS)]
FLEET_T_END = 12.0
"""Every closest approach of the matrix comes before 11.2 s in the twin (the last, 11.8 m
apart, in sitl_quad B random2)."""


@pytest.mark.skipif(not os.environ.get("GFMAV_MATRIX"),
                    reason="the whole crossing matrix on the stubs: make test-matrix")
@pytest.mark.parametrize("name", ["sitl_quad", "sitl_quad_attitude"])
def test_the_whole_crossing_matrix_keeps_d_ca_min_on_delayed_stubs_like_its_twin(name, tmp_path):
    """Every case of the matrix (head-on, swap, line, ten random starts) at once: one mission
    holding a copy of both groups per case (:func:`tests.crossing.fleet_mission`; groups never
    interact), its 78 agents hosted in one process, in lockstep on delayed stubs. Without the
    pre-flight check: its twin of 78 agents over the horizon, beside the hosted agents in one
    process, took 13 s for 2 s of mission (the tests above fly with it).

    Not in ``make test``: 40-50 s each on a quiet machine, but in a CI run beside the SITL
    tier the one process hosting 78 agents and their stubs fell behind (a vehicle without
    telemetry for 10 s before the start; the stubs' gates giving up on late setpoints, and a
    group 1.0 m from its twin), and the suite's 20 minutes do not hold it."""
    path = fleet_mission(ROOT / "mission" / f"{name}.toml", FLEET_CASES, tmp_path / "fleet.toml",
                         barrier="braking")
    m, result, twin, lines = _fly_mission(load_mission(path), tmp_path, FLEET_T_END,
                                          in_process=True, preflight=False)
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-20:])
    flown, predicted = closest_by_group(result.run), closest_by_group(twin)
    rows = sorted((group_of_copy(g)[1], group_of_copy(g)[0], D, predicted[g]) for g, D in flown.items())
    print(f"\n{name}: closest approach per case and group, stub (twin), m")
    for case, g, D, P in rows:
        print(f"  {case:9s} {g}: {D:6.3f} ({P:6.3f})")
    worst = max(abs(D - P) for _, _, D, P in rows)
    print(f"  {len(rows)} groups; least {min(D for *_, D, _ in rows):.3f} m; largest "
          f"stub-twin difference {worst:.3f} m")
    for case, g, D, P in rows:
        assert D > m.safety.params.D_CA_min, (case, g, D, P)
        # the same inner loop and the same law: the twin predicts the stub's closest approach
        assert abs(D - P) < 0.3, (case, g, D, P)
    assert metrics(result.run)["safety_violations"] == 0


def _lockstep_broken(m, result, lines) -> str | None:
    """What broke lockstep's contract with the twin (every neighbour one tick old, no agent
    waiting in vain for one), or None."""
    age = result.loop["neighbour_age_max_ms"]
    vain = [line for line in lines if "for the previous tick within" in line]
    if vain:
        return f"{len(vain)} agent(s) waited in vain for a neighbour: {vain[0]}"
    if age != pytest.approx(1e3 / m.rate_hz, abs=0.5):
        return f"a neighbour's state {age:.1f} ms old (one tick: {1e3 / m.rate_hz:g} ms)"
    return None


def test_law_21_alone_flies_through_on_delayed_stubs(tmp_path):
    # without the barrier the pre-flight check would refuse this start (what it is for)
    m, result, _, lines = _fly("sitl_quad", "headon", tmp_path, barrier="none", preflight=False)
    flown = closest_by_group(result.run)
    assert min(flown.values()) < m.safety.params.D_CA_min, flown
    assert any("safety" in ln.lower() for ln in lines) or metrics(result.run)["safety_violations"] > 0


def test_law_21_alone_with_altitude_slots_passes_over_at_d_ca_min_on_delayed_stubs(tmp_path):
    """The same start with ``[safety] vertical = "slots"``: the followers still meet in the
    plane, but each takes its altitude slot first (the pre-flight twin, which flies the
    slots, lets them start); in three dimensions no pair comes within D_CA,min, as its twin."""
    for k in range(2):
        (tmp_path / f"flight{k}").mkdir()
        m, result, twin, lines = _fly("sitl_quad", "headon", tmp_path / f"flight{k}",
                                      barrier="none", vertical="slots")
        broken = _lockstep_broken(m, result, lines)
        if broken is None:
            break
        # the twin is this run's only while lockstep's contract holds; a loaded host broke it
        # in a CI run (the stub's closest approach 0.75 m off its twin's)
        print(f"flight {k + 1}: {broken}")
    assert broken is None, broken
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-20:])
    D = m.safety.params.D_CA_min
    flown, predicted = closest_by_group(result.run), closest_by_group(twin)
    plane = closest_by_group(replace(result.run, extra={}))
    print(f"slots: stub {flown} (plane {plane}), twin {predicted}")
    assert min(plane.values()) < D, plane
    for g, d in flown.items():
        assert d > D, (g, flown, predicted)
        assert abs(d - predicted[g]) < 0.3, (g, flown, predicted)
    escapes = [ln for ln in lines if "vertical separation at" in ln]
    assert escapes and all("to the altitude slot" in ln for ln in escapes), lines[-20:]
    assert counters(result)["vertical_escapes"] == len(escapes)
    assert metrics(result.run)["safety_violations"] == 0


def test_a_stub_reverses_its_velocity_at_the_autopilots_bound(tmp_path):
    """5 m/s north, then -5 m/s: ArduCopter brakes at WPNAV_ACCEL (2.5 m/s^2), reached at
    PSC_JERK_XY, after its delay; a stub without the inner loop reversed within a few tenths
    of a second (this test's velocity was then below -4 m/s)."""
    from gfmav.mavlink.geo import GeoPoint
    from gfmav.vehicle import load_vehicle
    from sim_stub.cli import add_vehicle
    from sim_stub.physics import Setpoint
    from sim_stub.server import StubServer

    profile = load_vehicle(ROOT / "vehicles" / "arducopter_velocity.toml")
    server = StubServer(None)
    add_vehicle(server, profile, 0, origin=GeoPoint(-35.363261, 149.165230, 584.0),
                x0=np.array([0.0, 5.0, 0.0, 0.0]), name="c", base_port=free_udp_base(10, listen_offset=5))
    v = server.vehicles[0]
    v.armed, v.alt_m = True, 10.0
    from sim_stub.flavours import Behaviour
    v.behaviour = Behaviour.EXTERNAL
    v.target = Setpoint(t=0.0, vel_ne=np.array([5.0, 0.0]), u=np.array([5.0, 0.0]), times_out=True)
    v.advance(2.0)
    t0 = v.t
    v.target = Setpoint(t=t0, vel_ne=np.array([-5.0, 0.0]), u=np.array([-5.0, 0.0]), times_out=True)
    v.advance(profile.delay_s + 1.0)
    vel = v.velocity_ne_m_s[0]
    # one second after the delay: the deceleration ramps up at PSC_JERK_XY (5 m/s^3) to
    # WPNAV_ACCEL (2.5 m/s^2) in 0.5 s, then holds: 5 - (2.5 * 1 - 2.5^2 / (2 * 5)) = 3.125 m/s
    j, a = profile.limits.shaping_jerk_m_s3, profile.limits.shaping_accel_m_s2
    assert vel == pytest.approx(5.0 - (a * 1.0 - a * a / (2 * j)), abs=0.15), vel
