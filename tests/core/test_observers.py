import numpy as np
from scipy.integrate import solve_ivp

from gfmav.core.observers import LeaderObserver, StateObserver, state_observer_rate


def test_discrete_state_observer_equals_continuous_integration(paper_design):
    f = paper_design.followers[0]
    A, B, C, L0 = f.model.A, f.model.B, f.model.C, f.L0
    u = np.array([0.3, -0.2])
    y = np.array([1.0, 2.0])
    x0 = np.array([0.5, 0.0, -0.5, 0.1])
    dt = 0.037
    exact = solve_ivp(lambda t, x: state_observer_rate(A, B, C, L0, x, u, y), (0, dt), x0,
                      rtol=1e-12, atol=1e-14).y[:, -1]
    np.testing.assert_allclose(StateObserver(A, B, C, L0).step(x0, u, y, dt), exact, atol=1e-10)


def test_discrete_leader_observer_equals_continuous_integration(paper_design):
    d = paper_design
    obs = LeaderObserver(d.A0, d.C0, d.K0, d.mu)
    eta = np.array([1.0, 0.5, -1.0, 0.2])
    yj = [np.array([0.4, 0.1]), np.array([-0.3, 0.8])]
    weights = [1.0, 1.0]
    w0, y0 = 1.0, np.array([2.0, -1.0])

    def rate(t, e):
        yh = d.C0 @ e
        s = sum(w * (yh - y) for w, y in zip(weights, yj, strict=True)) + w0 * (yh - y0)
        return d.A0 @ e - d.mu * d.K0 @ s

    dt = 0.02
    exact = solve_ivp(rate, (0, dt), eta, rtol=1e-12, atol=1e-14).y[:, -1]
    weighted = sum(w * y for w, y in zip(weights, yj, strict=True)) + w0 * y0
    got = obs.step(eta, sum(weights) + w0, weighted, dt)
    np.testing.assert_allclose(got, exact, atol=1e-10)
