"""Algorithm 1 on the paper's example against the values the paper prints (SPEC §2) and
SPEC §3's corrections, and on cases with analytic answers."""

import numpy as np
import pytest

from gfmav.core.design import design, lqr, observer_gain, solve_regulator
from gfmav.core.dynamics import LinearModel, is_hurwitz
from gfmav.core.law import compensation

I2 = np.eye(2)
TYPE_A = {"1", "2", "5", "6"}


def test_lambda_min_and_default_mu(paper_design):
    assert paper_design.lambda_min == pytest.approx(0.18639, abs=5e-6)
    assert paper_design.mu == pytest.approx(2.6825, abs=5e-5)


def test_mu_respects_the_corrected_bound(paper_design):
    # SPEC §3.1: the proof needs 2 mu Re λ >= 1 for every eigenvalue of L_F
    lam = np.linalg.eigvals(paper_design.L_F)
    assert np.all(2 * paper_design.mu * lam.real >= 1 - 1e-12)


def test_riccati_solution_matches_the_analytic_one(paper_design):
    # per axis P = [[a, b], [b, c]]: b^2 + 2b - 1 = 0, a^2 = 2b + 1, c = a (1 + b)
    b = np.sqrt(2) - 1
    a = np.sqrt(2 * b + 1)
    P_axis = np.array([[a, b], [b, a * (1 + b)]])
    np.testing.assert_allclose(paper_design.P0, np.kron(I2, P_axis), atol=1e-10)
    np.testing.assert_allclose(paper_design.K0, paper_design.P0 @ paper_design.C0.T)


@pytest.mark.parametrize("fid", ["1", "2", "3", "4", "5", "6", "7"])
def test_printed_design_values(paper_design, fid):
    f = paper_design.followers[paper_design.index(fid)]
    np.testing.assert_allclose(f.X, np.eye(4), atol=1e-10)
    U = np.kron(I2, [[2, 3]]) if fid in TYPE_A else np.kron(I2, [[0, 1.2]])
    np.testing.assert_allclose(f.U, U, atol=1e-10)
    np.testing.assert_allclose(f.K2, np.kron(I2, [[-0.5, 1.5]]), atol=1e-10)
    np.testing.assert_allclose(f.M, np.kron(I2, [[4, 2], [2, 2]]), atol=1e-10)
    assert f.feasibility_residual < 1e-12


@pytest.mark.parametrize("fid", ["1", "3", "7"])
def test_k3_follows_theorem_3_sign(paper_design, fid):
    # SPEC §3.2: the formula gives I2 ⊗ [-1, 1.25]; the paper prints the opposite sign
    f = paper_design.followers[paper_design.index(fid)]
    np.testing.assert_allclose(f.K3, np.kron(I2, [[-1, 1.25]]), atol=1e-10)
    # and with it -K3 C^T F pushes a follower along a repulsive force F
    F = np.array([1.0, 0.0])
    du = -f.K3 @ f.model.C.T @ F
    dv = f.model.B @ du  # the acceleration it causes
    assert dv[1] > 0, "the repulsive force must accelerate the follower away"


def test_compensation_is_zero_for_the_paper_formation(mission, paper_design):
    # SPEC §3.5: A0 h - h' = 0 for the paper's h, so r_i = 0 (the paper prints -15 sin)
    for a, f in zip(mission.followers, paper_design.followers, strict=True):
        for t in np.linspace(0, 40, 81):
            r = compensation(f.R, paper_design.A0, a.formation.h(t), a.formation.hdot(t))
            assert np.abs(r).max() < 1e-12


def test_regulator_of_a_velocity_lag_is_analytic():
    tau = 0.5
    block_A = np.array([[0, 1], [0, -1 / tau]])
    model = LinearModel(np.kron(I2, block_A), np.kron(I2, [[0], [1 / tau]]), np.kron(I2, [[1, 0]]))
    A0 = np.kron(I2, [[0, 1], [-1, 0]])
    C0 = np.kron(I2, [[1, 0]])
    X, U, res = solve_regulator(model, A0, C0)
    assert res < 1e-12
    np.testing.assert_allclose(X, np.eye(4), atol=1e-10)
    np.testing.assert_allclose(U, np.kron(I2, [[-tau, 1]]), atol=1e-10)


def test_regulator_on_random_heterogeneous_models():
    rng = np.random.default_rng(1)
    A0 = np.kron(I2, [[0, 1], [-1, 0]])
    C0 = np.kron(I2, [[1, 0]])
    for n in (4, 6):
        A = rng.normal(size=(n, n))
        B = rng.normal(size=(n, 2))
        C = rng.normal(size=(2, n))
        X, U, res = solve_regulator(LinearModel(A, B, C), A0, C0)
        if res < 1e-9:
            np.testing.assert_allclose(X @ A0, A @ X + B @ U, atol=1e-8)
            np.testing.assert_allclose(C @ X, C0, atol=1e-8)


def test_designed_gains_are_hurwitz():
    A = np.kron(I2, [[0, 1], [0, 0]])
    B = np.kron(I2, [[0], [1]])
    C = np.kron(I2, [[1, 0]])
    assert is_hurwitz(A + B @ lqr(A, B))
    assert is_hurwitz(A + observer_gain(A, C) @ C)


def test_lqr_gain_of_a_double_integrator_is_analytic():
    # Q = I, R = 1 on x'' = u: K = -[1, sqrt(3)]
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    np.testing.assert_allclose(lqr(A, B), [[-1.0, -np.sqrt(3.0)]], atol=1e-9)


def test_designs_gains_when_profile_has_none(mission_copy):
    from gfmav.mission import load_mission

    path = mission_copy(replace={'vehicle = "paper_follower_a"\nx0 = [-16.053':
                                 'vehicle = "multirotor_velocity"\nx0 = [-16.053'})
    d = design(load_mission(path).problem())
    f = d.followers[d.index("1")]
    assert f.K1_designed and f.L0_designed
    A, B, C = f.model.A, f.model.B, f.model.C
    assert is_hurwitz(A + B @ f.K1) and is_hurwitz(A + f.L0 @ C)
    np.testing.assert_allclose(f.X @ d.A0, A @ f.X + B @ f.U, atol=1e-9)


def test_eigenvalue_bound_by_components_equals_the_full_eigenvalues():
    """150 followers in 6 directed rings with random extra edges and zero-sum inter-group
    weights: min Re λ(L_F) from the strongly connected components' blocks is the one of the
    whole matrix."""
    from gfmav.core.graph import Topology, check_topology

    rng = np.random.default_rng(3)
    M, G = 150, 6
    g = np.repeat(np.arange(G), M // G)
    A = np.zeros((M, M))
    for grp in range(G):
        idx = np.flatnonzero(g == grp)
        for k, i in enumerate(idx):
            A[i, idx[k - 1]] = rng.uniform(0.5, 2.0)
            j = rng.choice(idx)
            if j != i:
                A[i, j] += rng.uniform(0.0, 1.0)
    for i in rng.choice(M, 20, replace=False):  # a +w, -w pair into another group
        other = np.flatnonzero(g == (g[i] + 1) % G)
        a, b = rng.choice(other, 2, replace=False)
        w = rng.uniform(0.1, 0.5)
        A[i, a] += w
        A[i, b] -= w
    w0 = np.where(np.arange(M) % 7 == 0, 1.0, 0.0)
    top = Topology(A, w0, g)
    lam = check_topology(top, [f"f{i}" for i in range(M)])
    full = float(np.linalg.eigvals(top.laplacian()).real.min())
    assert lam == pytest.approx(full, rel=1e-9, abs=1e-12) and lam > 0
