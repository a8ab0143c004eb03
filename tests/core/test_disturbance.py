"""The own-state observer's input-disturbance estimate (``[gains] disturbance = "input"``):
Algorithm 1's gains stand, the estimate is designed and checked, and in the offline twin a
vehicle that flies 0.75 or 1.25 of its setpoint, or under a steady 2 m/s wind, is tracked
within centimetres to decimetres where law (21) alone is metres off, with the barrier held."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from gfmav.core.design import design, design_tracker, measures_velocity
from gfmav.core.dynamics import LinearModel
from gfmav.errors import ConfigError, DesignError
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.sampled_sim import simulate_sampled
from gfmav.sim import simulate
from gfmav.vehicle import load_vehicle
from tests.crossing import closest_by_group, starts

ROOT = Path(__file__).resolve().parents[2]
CIRCLE = np.kron(np.eye(2), [[0, 1], [-0.01, 0]]), np.kron(np.eye(2), [[1, 0]])


def _mission(tmp_path, source: Path, profile: str):
    """``source`` with every agent on ``profile`` (the shipped profiles beside it)."""
    (tmp_path / "vehicles").mkdir(exist_ok=True)
    for d in (ROOT / "vehicles", ROOT / "tests" / "sitl" / "vehicles"):
        for f in d.glob("*.toml"):
            shutil.copy(f, tmp_path / "vehicles" / f.name)
    text = source.read_text()
    for name in ("arducopter_velocity", "px4_velocity", "multirotor_velocity"):
        text = text.replace(f'vehicle = "{name}"', f'vehicle = "{profile}"')
    path = tmp_path / f"{source.stem}_{profile}.toml"
    path.write_text(text)
    m = load_mission(path)
    return m, design(m.problem())


def test_algorithm_1_is_unchanged_and_the_observer_sees_the_disturbance():
    v = load_vehicle("px4_velocity")
    assert v.disturbance == "input"
    A0, C0 = CIRCLE
    on = design_tracker("L", v.model, A0, C0, disturbance=True)
    off = design_tracker("L", v.model, A0, C0)
    for name in ("X", "U", "K1", "K2", "K3"):
        np.testing.assert_array_equal(getattr(on, name), getattr(off, name))
    obs = on.observer_model
    assert measures_velocity(v.model) and obs.n == v.model.n + v.model.m
    assert on.L0.shape == (obs.n, 4)                  # position and velocity measured
    assert np.linalg.eigvals(obs.A + on.L0 @ obs.C).real.max() < 0
    np.testing.assert_array_equal(on.K1_observer, np.hstack([on.K1, -np.eye(2)]))
    # the augmented model: a constant input d acts as u does
    x, d, u = np.arange(4.0), np.array([0.3, -0.2]), np.array([1.0, 2.0])
    z = np.concatenate([x, d])
    np.testing.assert_allclose((obs.A @ z + obs.B @ u)[:4], v.model.A @ x + v.model.B @ (u + d))


def test_a_model_that_hides_a_constant_input_disturbance_is_refused():
    # y = p with p'' + 2 p' + p = u': a zero at s = 0, so a constant input never shows in y
    a, b, c = [[0, 1], [-1, -2]], [[0], [1]], [[0, 1]]
    model = LinearModel(np.kron(np.eye(2), a), np.kron(np.eye(2), b), np.kron(np.eye(2), c))
    A0, C0 = CIRCLE
    design_tracker("L", model, A0, C0)               # law (21) alone is fine
    with pytest.raises(DesignError, match=r"leader L: disturbance = \"input\" needs rank \[A B; C 0\]"):
        design_tracker("L", model, A0, C0, disturbance=True)


def test_a_wrong_disturbance_key_or_l0_is_one_line_naming_it(tmp_path):
    text = (ROOT / "vehicles" / "px4_velocity.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('disturbance = "input"', 'disturbance = "wind"'))
    with pytest.raises(ConfigError, match=r"bad.toml.*gains.disturbance"):
        load_vehicle(bad)
    bad.write_text(text + "L0 = { eye = 4 }\n")
    v = load_vehicle(bad)
    with pytest.raises(DesignError, match=r"L0 must be 6x4, got \(4, 4\)"):
        design_tracker("L", v.model, *CIRCLE, L0=v.L0, disturbance=True)


@pytest.mark.parametrize("gain,offset", [(0.75, None), (1.25, None), (1.0, [2.0, 0.0])])
def test_the_twin_rejects_a_gain_error_and_a_steady_wind(tmp_path, gain, offset):
    """The mixed SITL mission (a 1 m/s leader): the generic PX4 profile with the estimate
    against the same profile without it, on a vehicle the profile gets wrong."""
    src = ROOT / "tests" / "sitl" / "sitl_mixed.toml"
    runs = {}
    for profile in ("px4_velocity", "multirotor_velocity"):
        m, d = _mission(tmp_path, src, profile)
        runs[profile] = metrics(simulate_sampled(m, d, plant_gain=gain, plant_offset=offset))
    with_estimate = runs["px4_velocity"]["final_tracking_error_max"]
    law_21 = runs["multirotor_velocity"]["final_tracking_error_max"]
    assert with_estimate < 0.1, runs
    assert law_21 > 0.5, runs                          # the test can fail: law (21) is off
    assert runs["px4_velocity"]["safety_violations"] == 0


@pytest.mark.parametrize("case", ["headon", "line"])
@pytest.mark.parametrize("gain", [0.75, 1.25])
def test_followers_that_cross_keep_d_ca_min_with_a_gain_error(tmp_path, case, gain):
    m, d = _mission(tmp_path, ROOT / "mission" / "sitl_quad.toml", "px4_velocity")
    run = simulate_sampled(m, d, plant_gain=gain, initial_states=starts(m, case, 0))
    closest = closest_by_group(run)
    assert min(closest.values()) > m.safety.params.D_CA_min, closest
    live = metrics(run)
    assert live["safety_violations"] == 0
    assert live["final_tracking_error_max"] < 0.3, live   # law (21) alone: 1.3-2.2 m


def test_the_continuous_simulator_carries_the_estimate(tmp_path):
    """With an exact model the estimate starts at 0 and stays near it; the continuous law and
    the sampled twin agree, and x̂ converges to x."""
    m, d = _mission(tmp_path, ROOT / "tests" / "sitl" / "sitl_mixed.toml", "px4_velocity")
    cont = simulate(m, d)
    samp = simulate_sampled(m, d)
    assert metrics(cont)["final_tracking_error_max"] < 0.01
    assert metrics(samp)["final_tracking_error_max"] < 0.01
    np.testing.assert_allclose(cont.xhat[-1], cont.x[-1], atol=1e-3)
    np.testing.assert_allclose(cont.y[-1], samp.y[-1], atol=0.05)


def test_gfmav_design_says_which_followers_estimate_a_disturbance(tmp_path):
    from gfmav.cli import design_json, design_text

    m, d = _mission(tmp_path, ROOT / "tests" / "sitl" / "sitl_mixed.toml", "px4_velocity")
    out = design_json(d)["followers"]["F"]
    assert out["disturbance"] == "input" and np.array(out["L0"]).shape == (6, 4)
    assert "L0 (designed) (state and input disturbance, from position and velocity) =" in design_text(m, d)
    plain = design_json(design(load_mission(ROOT / "mission" / "sitl_quad.toml").problem()))
    assert {f["disturbance"] for f in plain["followers"].values()} == {"none"}
