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
from gfmav.vehicle import load_vehicle
from tests.crossing import CASES, RANDOM_STARTS, closest_by_group, starts

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ("sitl_quad", "sitl_quad_attitude")
RANDOM_IN_TEST = 3
"""Random starts flown by ``make test`` per mission; the others by ``make test-full``."""
MATRIX = [(m, c, 0) for m in MISSIONS for c in CASES] + \
         [pytest.param(m, "random", s, marks=() if s < RANDOM_IN_TEST else pytest.mark.full)
          for m in MISSIONS for s in range(RANDOM_STARTS)]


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


def _design_line(tmp_path, edit) -> tuple[int, str]:
    import subprocess
    import sys

    text = (ROOT / "mission" / "sitl_quad.toml").read_text()
    path = tmp_path / "m.toml"
    path.write_text(edit(text))
    r = subprocess.run([sys.executable, "-m", "gfmav", "design", str(path)], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    return r.returncode, r.stdout + r.stderr


def test_gfmav_design_refuses_a_mission_the_barrier_cannot_keep_safe(tmp_path):
    code, out = _design_line(tmp_path, lambda t: t)
    assert code == 0, out
    # A1 starts 1.0 m from A2: inside D_s = 2.5 m
    code, out = _design_line(tmp_path, lambda t: t.replace("x0 = [16.0, 0.0, 4.0, 0.0]",
                                                           "x0 = [24.0, 0.0, -4.0, 0.0]"))
    assert code != 0 and "pair A1-A2 starts 1 m apart" in out and "Traceback" not in out, out
    assert len(out.strip().splitlines()) == 1, out
    # a braking acceleration above the one ArduCopter flies (its profile's shaping bound)
    flies = load_vehicle("arducopter_velocity").limits.shaping_accel_m_s2
    code, out = _design_line(tmp_path, lambda t: t.replace(
        "[safety]\n", "[safety]\nbarrier_accel_m_s2 = 4.0\n"))
    assert code != 0 and f"follower A1: braking acceleration 4 m/s^2 exceeds the {flies:.3g}" in out, out
    # formation slots 2 m apart (radius 1 m)
    code, out = _design_line(tmp_path, lambda t: t.replace("radius_m = 6.0", "radius_m = 1.0", 1))
    assert code != 0 and "pair A1-A2: formation slots 2 m apart" in out, out
