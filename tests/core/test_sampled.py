"""The sampled-data law (what a live agent runs) against the continuous closed loop."""

import numpy as np
import pytest

from gfmav.core.potential import force_magnitude
from gfmav.core.sampled import predicted_forces
from gfmav.metrics import metrics
from gfmav.sampled_sim import simulate_sampled


@pytest.fixture(scope="module")
def sampled(mission, paper_design):
    return {rate: metrics(simulate_sampled(mission, paper_design, safety=True, rate_hz=rate))
            for rate in (25.0, 50.0)}


def test_at_50_hz_the_paper_limits_hold_and_tracking_converges(sampled):
    m = sampled[50.0]
    assert m["groups"]["1"]["max_distance"] < 55.0
    assert m["groups"]["2"]["min_distance"] > 0.65
    assert m["safety_violations"] == 0
    assert m["final_tracking_error_max"] < 0.1


def test_discretisation_error_is_second_order(sampled):
    ratio = sampled[25.0]["final_tracking_error_max"] / sampled[50.0]["final_tracking_error_max"]
    assert 3.0 < ratio < 5.5, ratio


def test_without_safety_the_sampled_loop_crosses_both_limits(mission, paper_design):
    m = metrics(simulate_sampled(mission, paper_design, safety=False, t_end=12.0))
    assert m["groups"]["1"]["max_distance"] > 55.0
    assert m["groups"]["2"]["min_distance"] < 0.65


def test_predicted_forces_equal_the_field_for_a_pair_at_rest(mission):
    s = mission.safety.params
    y = np.array([0.0, 0.0])
    other = np.array([[0.8, 0.0]])
    F = predicted_forces(y, np.zeros(2), other, np.zeros((1, 2)), s, 0.01, 0.03)
    np.testing.assert_allclose(F, [-force_magnitude(np.array([0.8]), s)[0], 0.0])


def test_a_closing_pair_feels_the_force_at_its_predicted_distance(mission):
    s = mission.safety.params
    y = np.array([0.0, 0.0])
    other = np.array([[0.70, 0.0]])
    v_rel = np.array([[-1.0, 0.0]])  # the other approaches at 1 m/s
    F = predicted_forces(y, np.zeros(2), other, v_rel, s, 0.01, 0.03)
    expect = force_magnitude(np.array([0.67]), s)[0]
    assert -F[0] == pytest.approx(expect)
    # a pair predicted to cross the limit gets the force at the margin, not zero
    F = predicted_forces(y, np.zeros(2), np.array([[0.66, 0.0]]), v_rel, s, 0.01, 0.03)
    assert -F[0] > 1e6


def test_host_stalls_cost_tracking_not_safety(mission, paper_design, sampled):
    """A free-running loop on a computer that stalls (here once a second for 80 ms, every
    controller at once) flies the vehicles on held commands: at the followers' ~300 m/s^2
    turning at 1 rad/s that leaves ~1 m/s of velocity error per stall, which the paper's
    slow gains take seconds to remove. The band still holds."""
    m = metrics(simulate_sampled(mission, paper_design, stall_rate_hz=1.0, stall_s=0.08, seed=1))
    assert m["final_tracking_error_max"] > 3 * sampled[50.0]["final_tracking_error_max"]
    assert m["safety_violations"] == 0
    assert m["groups"]["2"]["min_distance"] > 0.65 and m["groups"]["1"]["max_distance"] < 55.0
    # stalls of no length change nothing
    a = simulate_sampled(mission, paper_design, t_end=2.0)
    b = simulate_sampled(mission, paper_design, t_end=2.0, stall_rate_hz=5.0, stall_s=0.0)
    np.testing.assert_array_equal(a.y, b.y)


def test_a_barrier_horizon_as_long_as_a_stall_keeps_the_band(mission, paper_design):
    """A 160 ms stall of every controller at 2.2 s, when group 1 spreads towards D_CM,max:
    with one period's horizon the pair crosses 55 m (and, outside the band, feels no force);
    predicting the barrier over 0.2 s keeps it inside. Without stalls that horizon leaves the
    tracking error as it is."""
    stall = ((2.2, 0.16),)
    short = metrics(simulate_sampled(mission, paper_design, t_end=8.0, stalls=stall))
    assert short["groups"]["1"]["max_distance"] > 55.0 and short["safety_violations"] >= 1
    long = metrics(simulate_sampled(mission, paper_design, t_end=8.0, stalls=stall, hold_s=0.2))
    assert long["groups"]["1"]["max_distance"] < 55.0 and long["safety_violations"] == 0
    nominal = metrics(simulate_sampled(mission, paper_design, hold_s=0.2))
    assert nominal["final_tracking_error_max"] < 0.06 and nominal["safety_violations"] == 0


def test_one_agent_stopped_on_the_wall_clock_leaves_the_band_after_2_s(mission, paper_design):
    """One follower's process stopped (agent 3, index 2) at 10 s, free-running: its vehicle
    flies the last command for the autopilot's setpoint-loss timeout (1 s), then holds with
    the autopilot's tracker, while the formation turns on at ~45 m/s. Up to 2 s the others'
    fields keep the band; at 3 s group 1 spreads past D_CM,max = 55 m, as in the live run
    (`bench/bench_faults.py --only stall --clock realtime`: ~120 m, 3 violations). Keeping the
    silent agent in the fields at its predicted hold does not save it: the paper's guarantee
    needs every agent running the law; lockstep waits for the stopped agent instead."""
    t_end = 20.0
    two = metrics(simulate_sampled(mission, paper_design, t_end=t_end,
                                   agent_stalls=((2, 10.0, 2.0),)))
    assert two["safety_violations"] == 0 and two["groups"]["1"]["max_distance"] < 55.0
    for fields in ("drop", "hold"):
        three = metrics(simulate_sampled(mission, paper_design, t_end=t_end,
                                         agent_stalls=((2, 10.0, 3.0),), silent_fields=fields))
        assert three["safety_violations"] >= 1, fields
        assert three["groups"]["1"]["max_distance"] > 80.0, fields
    # the vehicle held: once back, the agent brings it into the formation again
    r = simulate_sampled(mission, paper_design, t_end=t_end, agent_stalls=((2, 10.0, 3.0),))
    te = r.tracking_error()
    k_hold = int(round(12.9 * 50))
    assert te[k_hold, 2] > 20.0 and te[-1, 2] < 0.5 * te[k_hold, 2]
