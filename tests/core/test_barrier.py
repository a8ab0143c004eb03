"""The braking barrier's pieces (gfmav.core.barrier): its condition against its analytic
values, and its quadratic programme against a general solver."""

import numpy as np
import pytest
from scipy.optimize import minimize

from gfmav.core.barrier import BarrierParams, nearest_feasible, pair_constraints

P = BarrierParams(D_safe_m=2.5, accel_m_s2=1.75, gamma_per_s=1.0, accel_limit_m_s2=2.5)


def test_on_the_barrier_each_vehicle_must_brake_with_a():
    """h = 0 for a pair closing at exactly √(4a(D − D_s)): each half asks e·a_i ≥ a."""
    D = 6.0
    c = np.sqrt(4 * P.accel_m_s2 * (D - P.D_safe_m))
    e, r, h, dist = pair_constraints(np.array([[D, 0.0]]), np.array([[-c, 0.0]]), P, 0.05)
    assert h[0] == pytest.approx(0.0, abs=1e-12)
    assert r[0] == pytest.approx(P.accel_m_s2)
    assert np.allclose(e, [[1.0, 0.0]]) and dist[0] == pytest.approx(D)


def test_a_pair_at_rest_outside_d_s_may_close_and_one_inside_must_open():
    e, r, h, _ = pair_constraints(np.array([[0.0, 5.0], [0.0, 2.0]]), np.zeros((2, 2)), P, 0.05)
    assert h[0] > 0 and r[0] < 0       # may even accelerate towards the other
    assert h[1] < 0 and r[1] > 0       # must accelerate away


def test_sliding_past_relaxes_the_condition_by_the_centripetal_term():
    rel = np.array([[4.0, 0.0]])
    _, r_still, _, _ = pair_constraints(rel, np.zeros((1, 2)), P, 0.05)
    _, r_slide, _, _ = pair_constraints(rel, np.array([[0.0, 2.0]]), P, 0.05)
    assert r_slide[0] == pytest.approx(r_still[0] - 0.5 * 4.0 / 4.0)


def _reference(u0, G, c, disks, box):
    cons = [{"type": "ineq", "fun": lambda u, g=g, cc=cc: g @ u - cc} for g, cc in zip(G, c, strict=True)]
    for ctr, rad in disks:
        cons.append({"type": "ineq", "fun": lambda u, ctr=ctr, rad=rad: rad**2 - np.sum((u - ctr) ** 2)})
    bounds = None if box is None else [(-box, box)] * 2
    best = None
    for start in ([0.0, 0.0], *[d[0] for d in disks], u0):
        r = minimize(lambda u: np.sum((u - u0) ** 2), np.asarray(start, float), jac=lambda u: 2 * (u - u0),
                     constraints=cons, bounds=bounds, method="SLSQP", options={"ftol": 1e-12, "maxiter": 500})
        feas = all(cn["fun"](r.x) >= -1e-7 for cn in cons) and (box is None or np.all(np.abs(r.x) <= box + 1e-9))
        if feas and (best is None or r.fun < best.fun):
            best = r
    return best


@pytest.mark.parametrize("seed", range(40))
def test_the_nearest_feasible_command_is_the_general_solvers_optimum(seed):
    rng = np.random.default_rng(seed)
    u0 = rng.uniform(-6, 6, 2)
    k = int(rng.integers(1, 5))
    G = rng.normal(size=(k, 2))
    c = rng.uniform(-3, 1, k)
    disks = [(np.zeros(2), 5.0)]
    if seed % 2:
        disks.append((rng.uniform(-1, 1, 2), 3.0))
    box = 4.0 if seed % 3 == 0 else None
    u, ok = nearest_feasible(u0, G, c, disks, box)
    ref = _reference(u0, G, c, disks, box)
    if ref is None:
        assert not ok
        return
    assert ok
    assert np.all(G @ u >= c - 1e-6)
    assert all(np.linalg.norm(u - ctr) <= rad + 1e-6 for ctr, rad in disks)
    assert np.linalg.norm(u - u0) == pytest.approx(np.linalg.norm(ref.x - u0), abs=1e-5)


def test_an_infeasible_programme_keeps_the_hard_bounds_and_says_so():
    # two half-planes that cannot both hold: u_x >= 3 and u_x <= -3, inside |u| <= 5
    u, ok = nearest_feasible(np.zeros(2), np.array([[1.0, 0], [-1.0, 0]]), np.array([3.0, 3.0]),
                             [(np.zeros(2), 5.0)], None)
    assert not ok and np.linalg.norm(u) <= 5 + 1e-9
