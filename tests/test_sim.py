"""The offline closed loop: the paper's claims on the default mission, and agreement with an
independent per-agent integration."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gfmav.core.potential import force_magnitude
from gfmav.metrics import metrics
from gfmav.sim import simulate


@pytest.fixture(scope="module")
def runs(mission, paper_design):
    return {s: simulate(mission, paper_design, safety=s) for s in (True, False)}


def test_with_safety_the_paper_limits_hold(runs):
    m = metrics(runs[True])
    assert m["groups"]["1"]["max_distance"] < 55.0
    assert m["groups"]["2"]["min_distance"] > 0.65
    assert m["safety_violations"] == 0


def test_without_safety_both_limits_are_crossed(runs):
    m = metrics(runs[False])
    assert m["groups"]["1"]["max_distance"] > 55.0  # group 1 loses connectivity
    assert m["groups"]["2"]["min_distance"] < 0.65  # group 2 collides
    assert m["safety_violations"] >= 2


@pytest.mark.parametrize("safety", [True, False])
def test_errors_converge(runs, safety):
    run = runs[safety]
    m = metrics(run)
    first = run.t <= 1.0
    assert m["final_tracking_error_max"] < 1e-2 < run.tracking_error()[first].max()
    assert m["leader_observer_error_final_max"] < 2e-2 < run.leader_observer_error()[first].max()
    assert m["state_observer_error_final_max"] < 1e-6


def _reference(mission, d, t_end, safety):
    """A plain per-agent loop, written from SPEC §1 independently of gfmav.sim."""
    fs = d.followers
    M = len(fs)
    groups = [g.id for g in mission.groups]
    grp = [groups.index(a.group) for a in mission.followers]
    A_adj, w0 = d.topology.adjacency, d.topology.pinning
    s = mission.safety.params

    def rhs(t, z):
        x = z[:4 * M].reshape(M, 4)
        xh = z[4 * M:8 * M].reshape(M, 4)
        eh = z[8 * M:12 * M].reshape(M, 4)
        L = z[12 * M:].reshape(-1, 4)
        y = [f.model.C @ x[i] for i, f in enumerate(fs)]
        out = np.zeros_like(z)
        for i, f in enumerate(fs):
            F = np.zeros(2)
            if safety:
                for j in range(M):
                    if j != i and grp[j] == grp[i]:
                        dv = y[i] - y[j]
                        D = np.linalg.norm(dv)
                        F += force_magnitude(np.array([D]), s)[0] * dv / D
            h = mission.followers[i].formation.h(t)
            u = f.K1 @ xh[i] + f.K2 @ (eh[i] + h) - f.K3 @ f.model.C.T @ F
            out[4 * i:4 * i + 4] = f.model.A @ x[i] + f.model.B @ u
            out[4 * M + 4 * i:4 * M + 4 * i + 4] = (f.model.A @ xh[i] + f.model.B @ u
                                                     + f.L0 @ (f.model.C @ xh[i] - y[i]))
            inn = w0[i] * (d.C0 @ eh[i] - d.C0 @ L[grp[i]])
            for j in range(M):
                inn += A_adj[i, j] * (d.C0 @ eh[i] - d.C0 @ eh[j])
            out[8 * M + 4 * i:8 * M + 4 * i + 4] = d.A0 @ eh[i] - d.mu * d.K0 @ inn
        out[12 * M:] = (L @ d.A0.T).ravel()
        return out

    z0 = np.concatenate([np.concatenate([a.x0 for a in mission.followers]), np.zeros(8 * M),
                         np.concatenate([a.x0 for a in mission.leaders])])
    ts = np.linspace(0, t_end, int(t_end * 50) + 1)
    sol = solve_ivp(rhs, (0, t_end), z0, t_eval=ts, rtol=1e-10, atol=1e-12)
    return sol.y[:4 * M].reshape(M, 4, -1)


@pytest.mark.parametrize("safety", [True, False])
def test_agrees_with_an_independent_per_agent_integration(mission, paper_design, safety):
    t_end = 6.0
    run = simulate(mission, paper_design, safety=safety, t_end=t_end)
    ref = _reference(mission, paper_design, t_end, safety)
    np.testing.assert_allclose(run.x[:, :, :4], np.moveaxis(ref, 2, 0), rtol=1e-5, atol=1e-5)
