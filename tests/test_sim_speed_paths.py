"""The simulator's fast paths compute what the core functions compute: the fused affine
right-hand side, the exact pair list, the built-in DOP853, the batched formation reference
and force magnitudes, and the samples of u and F."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import gfmav.sim as sim
from gfmav.core.formation import ExpressionFormation, FormationSet, RotatingPolygon
from gfmav.core.potential import (
    SafetyParams,
    _force_magnitude_masks,
    force_magnitude,
    pair_forces,
    pair_indices,
)
from gfmav.metrics import metrics
from gfmav.sim import ClosedLoop, SimOptions, dop853, simulate

PAPER = SafetyParams(D_CA_min=0.65, D_CA_max=1.0, D_CA_max_exp=1.1, k_CA=3e-6, v_CA=5.0,
                     D_CM_max=55.0, D_CM_min=50.0, D_CM_min_exp=40.0, k_CM=0.01, v_CM=3.0)


def _states_in_every_band(loop, rng):
    """Random states, some with group-2 followers 0.7 m and 1.05 m apart and group-1
    followers 45 m and 52 m apart, so that every band of both fields is exercised."""
    out = []
    for k in range(6):
        z = loop.initial_state() + rng.normal(scale=3.0, size=loop.size)
        x = z[loop.sx].reshape(loop.M, 4)  # both paper models: [p_n, v_n, p_e, v_e]
        if k % 2:
            x[5, [0, 2]] = x[4, [0, 2]] + [0.7, 0.0]
            x[6, [0, 2]] = x[4, [0, 2]] + [0.0, 1.05]
            x[1, [0, 2]] = x[0, [0, 2]] + [45.0, 0.0]
            x[2, [0, 2]] = x[0, [0, 2]] + [0.0, 52.0]
        out.append(z)
    return out


@pytest.mark.parametrize("safety", [True, False])
@pytest.mark.parametrize("fused,dense_pairs", [(True, True), (True, False), (False, True)])
def test_fast_rates_equal_the_core_functions(mission, paper_design, safety, fused, dense_pairs,
                                             monkeypatch):
    if not dense_pairs:
        monkeypatch.setattr(sim, "DENSE_PAIRS_MAX", 0)
    loop = ClosedLoop(mission, paper_design, safety, fused=fused)
    rng = np.random.default_rng(3)
    for z in _states_in_every_band(loop, rng):
        for t in (0.0, 1.7, 23.4):
            ref = loop.evaluate(t, z)[0]
            np.testing.assert_allclose(loop(t, z), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_the_bands_are_exercised(mission, paper_design):
    loop = ClosedLoop(mission, paper_design, True)
    zs = _states_in_every_band(loop, np.random.default_rng(3))
    Y = (loop.st.C @ zs[1][loop.sx]).reshape(loop.M, 2)
    D = np.linalg.norm(Y[loop.I] - Y[loop.J], axis=1)
    bands = set(np.searchsorted(PAPER.breakpoints, D).tolist())
    assert {1, 2, 4, 5} <= bands


def test_dop853_takes_the_steps_of_solve_ivp():
    A = np.array([[0.0, 1.0, 0.0], [-4.0, -0.2, 1.0], [0.0, 0.0, -3.0]])

    def f(t, y):
        return A @ y + np.array([0.0, np.sin(3 * t), 0.0])

    ts = np.linspace(0.0, 12.0, 241)
    ours = dop853(f, 0.0, np.array([1.0, 0.0, 2.0]), ts, 1e-9, 1e-11)
    ref = solve_ivp(f, (0.0, 12.0), [1.0, 0.0, 2.0], method="DOP853", t_eval=ts, rtol=1e-9,
                    atol=1e-11)
    np.testing.assert_allclose(ours.y, ref.y.T, rtol=0, atol=1e-12)
    assert abs(ours.nfev - ref.nfev) <= 3


def test_simulate_agrees_with_solve_ivp(mission, paper_design):
    t_end = 10.0
    ours = simulate(mission, paper_design, safety=True, t_end=t_end)
    ref = simulate(mission, paper_design, safety=True, t_end=t_end,
                   options=SimOptions(method="RK45", rtol=1e-11, atol=1e-13))
    # the default tolerance bounds each step's error relative to the state; over the run's
    # steps the error grows to some tens of it (measured 1.2e-6 m on positions of up to 60 m
    # at rtol 1e-9, where RK45 at 1e-11, DOP853 at 1e-13 and Radau at 1e-12 agree within
    # 5e-9 m; 1e-6 m held on other machines only by their rounding)
    bound = 100 * SimOptions().rtol
    np.testing.assert_allclose(ours.y, ref.y, rtol=0, atol=bound * np.abs(ref.y).max())
    np.testing.assert_allclose(ours.eta, ref.eta, rtol=0, atol=bound * np.abs(ref.eta).max())
    a, b = metrics(ours), metrics(ref)
    for g in a["groups"]:
        for k in ("min_distance", "max_distance"):
            assert a["groups"][g][k] == pytest.approx(b["groups"][g][k], rel=1e-6)


def test_samples_of_u_and_f_are_the_core_functions(mission, paper_design):
    run = simulate(mission, paper_design, safety=True, t_end=4.0)
    loop = ClosedLoop(mission, paper_design, True)
    for k in (0, 37, 150, len(run.t) - 1):
        z = np.concatenate([run.x[k].reshape(-1), run.xhat[k].reshape(-1), run.eta[k].reshape(-1),
                            run.x0[k].reshape(-1)])
        _, Y, u, F, h = loop.evaluate(run.t[k], z)
        np.testing.assert_allclose(run.y[k], Y, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(run.u[k].reshape(-1), u, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(run.F[k], F, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(run.h_y[k], h @ paper_design.C0.T, rtol=0, atol=1e-12)


def test_progress_gets_increasing_solver_times_to_the_end(mission, paper_design):
    seen = []
    simulate(mission, paper_design, safety=True, t_end=3.0, progress=seen.append)
    assert len(seen) > 10
    assert all(b > a for a, b in zip(seen, seen[1:], strict=False))
    assert seen[-1] == 3.0


def test_pair_list_keeps_every_force(mission, paper_design, monkeypatch):
    """Inside an integration the pair list gives exactly the run of the plain pair sums."""
    monkeypatch.setattr(sim, "FUSED_MAX", 0)
    plain = simulate(mission, paper_design, safety=True, t_end=6.0)
    monkeypatch.setattr(sim, "PAIR_LIST_MIN", 1)
    listed = simulate(mission, paper_design, safety=True, t_end=6.0)
    assert "pair_list_rebuilds" not in plain.extra and listed.extra["pair_list_rebuilds"] >= 1
    assert listed.extra["nfev"] == plain.extra["nfev"]
    np.testing.assert_array_equal(listed.y, plain.y)
    np.testing.assert_array_equal(listed.F, plain.F)


@pytest.mark.parametrize("tree", [False, True], ids=["distances", "kd-tree"])
@pytest.mark.parametrize("mode", ["group", "all"])
def test_pair_list_forces_equal_all_pairs_under_motion(mode, tree):
    """Rings 37 m across (pairs on both sides of the fields' gap) that turn, drift and
    deform: the pair list, rebuilt from every distance or by k-d tree search, gives the
    all-pairs force sums bit for bit."""
    rng = np.random.default_rng(11)
    group = np.repeat(np.arange(3), 40)
    I, J = pair_indices(group, mode)
    plist = sim._PairList(I, J, PAPER, group, mode, tree=tree)
    phi = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    ring = np.stack([18.5 * np.sin(phi), 18.5 * np.cos(phi)], axis=1)
    base = np.concatenate([ring + [100.0 * g, 0.0] for g in range(3)])
    bend = rng.normal(size=base.shape)
    rebuilds = []
    for k in range(300):
        th = 0.05 * k  # the swarm turns and drifts as a whole, and from k = 100 on deforms
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        Y = (base + 0.01 * max(0, k - 100) * bend) @ R.T + [3.0 * k, -1.0 * k]
        np.testing.assert_array_equal(plist.forces(Y), pair_forces(Y, I, J, PAPER)[0])
        rebuilds.append(plist.rebuilds)
    assert rebuilds[100] == 1  # a rigid motion never rebuilds the list
    assert 3 <= rebuilds[-1] < 100


def test_kd_tree_pair_list_is_the_distance_rule_on_large_compact_and_spread_groups():
    """Two groups of 400 followers (159,600 pairs): a compact disc (no pair as far as the
    connectivity field) and a spread grid (pairs on both sides of the gap): the neighbour
    search keeps the pairs the distance rule keeps, in the same order."""
    rng = np.random.default_rng(5)
    group = np.repeat([0, 1], 400)
    I, J = pair_indices(group, "group")
    r = 15.0 * np.sqrt(rng.uniform(size=400))
    a = rng.uniform(0, 2 * np.pi, 400)
    disc = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    grid = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), axis=-1).reshape(-1, 2) * 2.6
    Y = np.concatenate([disc, grid + [200.0, 0.0] + rng.normal(scale=0.2, size=(400, 2))])
    by_rule = sim._PairList(I, J, PAPER, group, "group", tree=False)
    by_tree = sim._PairList(I, J, PAPER, group, "group", tree=True)
    F_rule, F_tree = by_rule.forces(Y), by_tree.forces(Y)
    np.testing.assert_array_equal(by_tree.Ia, by_rule.Ia)
    np.testing.assert_array_equal(by_tree.Ja, by_rule.Ja)
    np.testing.assert_array_equal(F_tree, F_rule)
    np.testing.assert_array_equal(F_tree, pair_forces(Y, I, J, PAPER)[0])
    assert 0 < len(by_tree.Ia) < len(I) // 4 and np.abs(F_tree).max() > 0


def test_formation_set_at_many_times_is_the_set_at_each_time():
    fs = [RotatingPolygon(3.0, 0.3, 1.7), ExpressionFormation.parse(["sin(t)", "2*t", "3", "t**2"]),
          RotatingPolygon(2.0, 1.0)]
    for formations in (fs, [fs[0], fs[2]]):
        S = FormationSet(formations)
        ts = np.linspace(0.0, 3.0, 7)
        h, hd = S.both(ts)
        assert h.shape == (7, len(formations), 4)
        for k, t in enumerate(ts):
            a, b = S.both(t)
            np.testing.assert_array_equal(a, h[k])
            np.testing.assert_array_equal(b, hd[k])


def test_polygon_set_is_bitwise_the_polygon_formula():
    polys = [RotatingPolygon(1.0 + k, 0.1 * k, 0.3 + 0.7 * k) for k in range(5)]
    h, hd = FormationSet(polys).both(1.3)
    for i, f in enumerate(polys):
        r, w = f.radius_m, f.rate_rad_s
        phi = w * 1.3 + f.phase_rad
        rs, rc = r * np.sin(phi), r * np.cos(phi)
        np.testing.assert_array_equal(h[i], [rs, w * rc, rc, -w * rs])
        np.testing.assert_array_equal(hd[i], [w * rc, -w * w * rs, -w * rs, -w * w * rc])


@pytest.mark.parametrize("params", [
    PAPER, SafetyParams(1.0, 0.5, 2.0, 1e-6, 5.0, 30.0, 40.0, 20.0, 0.01, 3.0)])  # unordered
def test_force_magnitude_is_the_term_by_term_definition(params):
    rng = np.random.default_rng(5)
    bp = np.array(PAPER.breakpoints)
    D = np.concatenate([rng.uniform(0.0, 60.0, 3000), bp, np.nextafter(bp, 0),
                        np.nextafter(bp, 99), [np.nan, np.inf, 0.0, -1.0]])
    with np.errstate(divide="ignore"):
        whole = _force_magnitude_masks(D, params)
        for k in range(0, len(D), 7):  # few distances: the band path
            np.testing.assert_array_equal(force_magnitude(D[k:k + 7], params), whole[k:k + 7])
        np.testing.assert_array_equal(force_magnitude(D, params), whole)
        assert force_magnitude(np.float64(0.7), params) == _force_magnitude_masks(
            np.asarray(0.7), params)


CHAIN3 = """name = "chain3"
description = "test: third order per axis, the input is a jerk"
autopilot = "stub"
frame = "multirotor"
input = "acceleration"
[model]
A = { kron_eye = 2, block = [[0, 1, 0], [0, 0, 1], [-1, -3, -3]] }
B = { kron_eye = 2, block = [[0], [0], [1]] }
C = { kron_eye = 2, block = [[1, 0, 0]] }
[limits]
speed_m_s = 30.0
climb_m_s = 10.0
accel_m_s2 = 1000.0
"""


@pytest.mark.parametrize("fused", [True, False])
def test_followers_of_different_sizes(mission_copy, fused):
    from gfmav.core.design import design
    from gfmav.mission import load_mission

    path = mission_copy(
        replace={'vehicle = "paper_follower_b"\nx0 = [7.639, -0.202, 23.348, 0.420]':
                 'vehicle = "chain3"\nx0 = [7.639, -0.202, 0.0, 23.348, 0.420, 0.0]'},
        vehicles={"chain3": CHAIN3})
    m = load_mission(path)
    d = design(m.problem())
    loop = ClosedLoop(m, d, True, fused=fused)
    z = loop.initial_state() + np.random.default_rng(2).normal(scale=3.0, size=loop.size)
    ref = loop.evaluate(0.4, z)[0]
    np.testing.assert_allclose(loop(0.4, z), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    run = simulate(m, d, safety=True, t_end=2.0)
    assert run.x.shape[2] == 6 and np.isnan(run.x[:, 0, 4:]).all()
    assert np.isfinite(run.x[:, 2]).all()
    k = 40
    z = np.concatenate([run.x[k][~np.isnan(run.x[k])], run.xhat[k][~np.isnan(run.xhat[k])],
                        run.eta[k].reshape(-1), run.x0[k].reshape(-1)])
    _, Y, u, F, _ = loop.evaluate(run.t[k], z)
    np.testing.assert_allclose(run.y[k], Y, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(run.u[k].reshape(-1), u, rtol=1e-12, atol=1e-9)
