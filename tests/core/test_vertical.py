"""Vertical separation (gfmav.core.vertical): the slots, the decision, and the twin that
flies them — law (21) alone, whose followers fly through each other where they cross, keeps
them more than D_CA,min apart in three dimensions with altitude slots; the braking barrier
with slots keeps the shipped mission's tracking."""

from __future__ import annotations

import itertools
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gfmav.core.design import design
from gfmav.core.vertical import (
    ENTER_H_M_S,
    RELEASE_H_M_S,
    VerticalGuard,
    climb_rate,
    slot_offset,
)
from gfmav.errors import ConfigError
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.run import VERTICAL
from gfmav.sampled_sim import simulate_sampled, vertical_for, vertical_problems
from tests.crossing import closest_by_group, mission_with_starts, starts

ROOT = Path(__file__).resolve().parents[2]
QUAD = ROOT / "mission" / "sitl_quad.toml"
T_END = 20.0


@pytest.mark.parametrize("n", range(1, 9))
def test_any_two_slots_and_any_slot_and_the_group_altitude_are_a_step_apart(n):
    step = 2.5
    levels = [0.0] + [slot_offset(k, step) for k in range(n)]
    gaps = [abs(a - b) for a, b in itertools.combinations(levels, 2)]
    assert min(gaps) == pytest.approx(step)


def test_the_guard_takes_the_slot_below_the_entry_and_leaves_it_past_the_release():
    g = VerticalGuard(2.5)
    assert g.update(np.array([3.0, ENTER_H_M_S])) == 0.0       # the entry is strict
    assert g.update(np.array([3.0, ENTER_H_M_S - 1e-6])) == 2.5
    assert g.update(np.array([3.0, ENTER_H_M_S + 0.1])) == 2.5  # not yet separating enough
    assert g.update(np.array([3.0, RELEASE_H_M_S])) == 2.5      # the release is strict
    assert g.update(np.array([3.0, RELEASE_H_M_S + 1e-6])) == 0.0
    assert g.escapes == 1 and ENTER_H_M_S < RELEASE_H_M_S
    # with the braking barrier the slot is taken only once braking has run out
    b = VerticalGuard(-2.5, enter_h=0.0)
    assert b.update(np.array([0.01])) == 0.0 and b.update(np.array([-0.01])) == -2.5


def test_a_partner_that_falls_silent_keeps_the_slot_taken():
    """Its vehicle flies on where nobody sees it: the slot is left only once every pair of
    the escape is heard from again and separating."""
    g = VerticalGuard(2.5)
    assert g.update(np.array([0.5, 3.0])) == 2.5
    assert g.update(None) == 2.5                                # everybody silent
    assert g.update(np.array([3.0])) == 2.5                     # one of the two is back
    assert g.update(np.array([3.0, 3.0])) == 0.0
    g.update(np.array([-1.0]))
    g.reset()
    assert not g.escaping and g.update(np.array([3.0])) == 0.0


def test_the_altitude_loop_is_proportional_and_bounded():
    assert climb_rate(12.0, 11.5) == pytest.approx(0.5)
    assert climb_rate(20.0, 10.0) == 1.0 and climb_rate(0.0, 10.0, 1.5) == -1.5


def _mission(tmp_path, case: str, barrier: str, vertical: str, name: str = "m.toml"):
    m0 = load_mission(QUAD)
    x0 = starts(m0, case, 0) if case != "shipped" else [a.x0 for a in m0.followers]
    path = mission_with_starts(QUAD, m0, x0, tmp_path / name, barrier=barrier,
                               vertical=vertical)
    return load_mission(path)


def _closest_planar(run):
    flat = replace(run, extra={k: v for k, v in run.extra.items() if k != VERTICAL})
    return closest_by_group(flat)


@pytest.mark.parametrize("case", ["headon", "line"])
def test_law_21_alone_with_slots_keeps_crossing_followers_apart_in_three_dimensions(case, tmp_path):
    plane = _mission(tmp_path, case, "none", "none", "plane.toml")
    slots = _mission(tmp_path, case, "none", "slots", "slots.toml")
    d = design(plane.problem())
    D = plane.safety.params.D_CA_min
    without = simulate_sampled(plane, d, t_end=T_END, initial_states=starts(plane, case, 0))
    run = simulate_sampled(slots, d, t_end=T_END, initial_states=starts(slots, case, 0))
    assert run.extra[VERTICAL] and VERTICAL not in without.extra
    # the plane is the same: law (21) alone flies through (the test can fail)
    assert min(closest_by_group(without).values()) < D
    assert min(_closest_planar(run).values()) < D
    # in three dimensions the pair is kept apart: every follower that met another took its slot
    closest = closest_by_group(run)
    assert min(closest.values()) > D, closest
    assert metrics(run)["safety_violations"] == 0
    offsets = np.array(vertical_for(slots).offsets_m)
    climbed = run.follower_alt_m.max(axis=0) - run.follower_alt_m.min(axis=0)
    assert np.any(climbed > 0.5 * np.abs(offsets)), climbed
    # and they came back: the slots are left once the pairs separate
    nominal = np.array([a.altitude_m for a in slots.followers])
    assert np.allclose(run.follower_alt_m[-1], nominal, atol=0.2), run.follower_alt_m[-1]


def test_with_the_braking_barrier_slots_leave_the_shipped_mission_as_it_was(tmp_path):
    plane = _mission(tmp_path, "shipped", "braking", "none", "plane.toml")
    slots = _mission(tmp_path, "shipped", "braking", "slots", "slots.toml")
    d = design(plane.problem())
    a, b = metrics(simulate_sampled(plane, d)), metrics(simulate_sampled(slots, d))
    assert b["final_tracking_error_max"] == pytest.approx(a["final_tracking_error_max"], abs=1e-9)
    assert b["safety_violations"] == 0


def _edited(tmp_path, text: str) -> Path:
    path = tmp_path / "m.toml"
    path.write_text(QUAD.read_text().replace("[safety]\n", "[safety]\n" + text, 1))
    return path


def test_a_slot_step_within_d_ca_min_is_refused_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"vertical_step_m.*2 m must exceed D_CA,min = 2 m"):
        load_mission(_edited(tmp_path, 'vertical = "slots"\nvertical_step_m = 2.0\n'))


def test_slots_for_attitude_setpoints_are_refused_naming_the_follower(tmp_path):
    path = tmp_path / "att.toml"
    text = (ROOT / "mission" / "sitl_quad_attitude.toml").read_text()
    path.write_text(text.replace("[safety]\n", '[safety]\nvertical = "slots"\n', 1))
    with pytest.raises(ConfigError, match=r"vertical.*follower A1: altitude slots need velocity"):
        load_mission(path)


def test_gfmav_design_refuses_a_slot_at_another_groups_altitude(tmp_path):
    # group A's followers fly at 15 m, group B's leader at 20 m: a 3 m step puts A1 at 18 m
    m = load_mission(_edited(tmp_path, 'vertical = "slots"\nvertical_step_m = 3.0\n'))
    assert "follower A1: its altitude slot 18 m is within D_CA,min = 2 m of LB" in \
        vertical_problems(m)[0]
    r = subprocess.run([sys.executable, "-m", "gfmav", "design", str(m.path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "[safety] vertical: follower A1" in r.stderr
    ok = load_mission(_edited(tmp_path, 'vertical = "slots"\n'))
    assert vertical_problems(ok) == [] and vertical_for(ok).step_m == 2.5


def test_a_slot_at_another_followers_slot_is_refused_and_never_flown(tmp_path):
    """Group B at 20 m: B2's slot (17.5 m) is A1's; gfmav run refuses before anything flies."""
    import asyncio

    from gfmav.errors import DesignError
    from gfmav.runtime.supervisor import run_mission

    text = QUAD.read_text().replace("altitude_m = 25.0", "altitude_m = 20.0", 1)
    path = tmp_path / "m.toml"
    path.write_text(text.replace("[safety]\n", '[safety]\nvertical = "slots"\n', 1))
    m = load_mission(path)
    assert [f.altitude_m for f in m.followers] == [15.0, 15.0, 20.0, 20.0]
    problems = vertical_problems(m)
    assert "follower A1: its altitude slot 17.5 m is within D_CA,min = 2 m of the slot of B2 " \
           "of group B at 17.5 m" in problems, problems
    with pytest.raises(DesignError, match=r"\[safety\] vertical: follower A1"):
        asyncio.run(run_mission(m, design(m.problem()), tmp_path / "run", t_end=1.0,
                                log=lambda s: None))
    assert not (tmp_path / "run").exists()


def test_a_slot_step_without_slots_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r'vertical_step_m: is read only with vertical = "slots"'):
        load_mission(_edited(tmp_path, "vertical_step_m = 3.0\n"))
