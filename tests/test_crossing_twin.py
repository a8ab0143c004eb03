"""The crossing matrix (tests/crossing.py) in the offline twin, whose vehicles fly their
profiles' inner-loop delay and acceleration bound: with the braking barrier no follower
comes within D_CA,min of another, in every case of both SITL missions; law (21) alone does
(the test can fail), and the barrier leaves the shipped mission's tracking as it was."""

from dataclasses import replace
from pathlib import Path

import pytest

from gfmav.core.design import design
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.sampled_sim import simulate_sampled
from tests.crossing import CASES, RANDOM_STARTS, closest_by_group, starts

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ("sitl_quad", "sitl_quad_attitude")
MATRIX = [(m, c, 0) for m in MISSIONS for c in CASES] + \
         [(m, "random", s) for m in MISSIONS for s in range(RANDOM_STARTS)]


def _fly(name: str, case: str, seed: int, barrier: str = "braking"):
    m = load_mission(ROOT / "mission" / f"{name}.toml")
    m = replace(m, safety=replace(m.safety, barrier=barrier))
    d = design(m.problem())
    run = simulate_sampled(m, d, initial_states=None if case == "shipped" else starts(m, case, seed))
    return m, run


@pytest.mark.parametrize("name,case,seed", MATRIX)
def test_with_the_barrier_no_follower_enters_d_ca_min(name, case, seed):
    m, run = _fly(name, case, seed)
    closest = closest_by_group(run)
    assert min(closest.values()) > m.safety.params.D_CA_min, closest
    assert metrics(run)["safety_violations"] == 0


@pytest.mark.parametrize("name,case", [("sitl_quad", "headon"), ("sitl_quad", "line"),
                                       ("sitl_quad_attitude", "line")])
def test_law_21_alone_enters_d_ca_min_where_followers_cross(name, case):
    m, run = _fly(name, case, 0, barrier="none")
    assert min(closest_by_group(run).values()) < m.safety.params.D_CA_min


@pytest.mark.parametrize("name", MISSIONS)
def test_the_barrier_leaves_the_shipped_mission_as_it_was(name):
    _, with_barrier = _fly(name, "shipped", 0)
    _, without = _fly(name, "shipped", 0, barrier="none")
    a, b = metrics(with_barrier), metrics(without)
    assert a["final_tracking_error_max"] == pytest.approx(b["final_tracking_error_max"], abs=1e-3)
