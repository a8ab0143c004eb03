"""Many followers' ticks as one stack of arrays (``tick_many``, what a process hosting many
agents and the offline twin run) against each follower's tick written out with SciPy's matrix
exponential of the augmented matrices, one follower at a time (a second method: no
eigen-decomposition, no stacking)."""

import copy

import numpy as np
import pytest
import scipy.linalg as sla

from gfmav.core.dynamics import foh, zoh
from gfmav.core.law import compensation, control
from gfmav.core.sampled import Peer, SampledFollower, TickInput, predicted_forces, tick_many
from gfmav.sampled_sim import bound_for


def _reference_tick(f: SampledFollower, x: TickInput):
    """Law (21) sampled, as the module docstring of gfmav.core.sampled states it."""
    d, g = f.d, f.g
    A, B, C, L0 = g.model.A, g.model.B, g.model.C, g.L0
    Fx = A + L0 @ C
    holds = lambda dt: (*zoh(Fx, B, dt), *foh(Fx, -L0, dt)[1:])  # noqa: E731
    muK0 = d.mu * d.K0

    def yhat(p, t):
        return p.yhat if p.eta is None else d.C0 @ sla.expm(d.A0 * (t - p.stamp_s)) @ p.eta

    def weighted(t):
        s, deg = np.zeros(d.C0.shape[0]), 0.0
        for w, p in x.peers:
            s, deg = s + w * yhat(p, t), deg + w
        if x.leader is not None and f.w0 > 0:
            s, deg = s + f.w0 * yhat(x.leader, t), deg + f.w0
        return s, deg

    t, y = x.t, np.asarray(x.y, float)
    s_now, deg = weighted(t)
    Fe_ = d.A0 - d.mu * deg * d.K0 @ d.C0
    if f.t_eta is not None and t > f.t_eta:
        s_prev, _ = weighted(f.t_eta)
        Fe, S0, S1 = foh(Fe_, muK0, t - f.t_eta)
        f.eta = Fe @ f.eta + S0 @ s_prev + S1 @ s_now
    if f.t_eta is None or t > f.t_eta:
        f.t_eta = t
    if f.t is not None and t > f.t:
        dt = t - f.t
        lead = min(f.lead_s, 0.5 * dt)
        if lead > 0:
            y_mid = f.y + (y - f.y) * (lead / dt)
            Fd, Bd, Y0, Y1 = holds(lead)
            xh = Fd @ f.xhat + Bd @ f.u_old + Y0 @ f.y + Y1 @ y_mid
            Fd, Bd, Y0, Y1 = holds(dt - lead)
            f.xhat = Fd @ xh + Bd @ f.u + Y0 @ y_mid + Y1 @ y
        else:
            Fd, Bd, Y0, Y1 = holds(dt)
            f.xhat = Fd @ f.xhat + Bd @ f.u + Y0 @ f.y + Y1 @ y
    f.t, f.y = t, y
    tau = f.lead_s + f.period / 2
    Fm, Bm, Y0m, Y1m = holds(tau)
    xhat_m = Fm @ f.xhat + Bm @ f.u + (Y0m + Y1m) @ y
    Fe, Se = zoh(Fe_, muK0, tau)
    eta_m = Fe @ f.eta + Se @ s_now
    h = f.formation.h(t + tau)
    r = compensation(g.R, d.A0, h, f.formation.hdot(t + tau))
    F = np.zeros(d.C0.shape[0])
    if f.safety is not None and x.others:
        oy = np.array([p.position_at(t) for p in x.others])
        ov = np.array([np.zeros_like(y) if p.vel is None else p.vel for p in x.others])
        hold = f.period if f.hold_s is None else max(f.hold_s, f.period)
        F = predicted_forces(y, np.asarray(x.v, float), oy, ov, f.safety, tau, hold + tau)
    u_law = control(g.K1, g.K2, f._K3Ct, xhat_m, eta_m + h, r, F if f.safety is not None else None)
    u, clipped = f.bound.apply(u_law)
    f.u_old, f.u = f.u, u
    return u, u_law, F


@pytest.fixture
def followers(mission, paper_design):
    d = paper_design
    return [SampledFollower(d.followers[i], d, a.formation, float(d.topology.pinning[i]), 0.02,
                            bound_for(a.vehicle), mission.safety.params)
            for i, a in enumerate(mission.followers)]


def test_a_stack_of_ticks_equals_each_follower_ticked_alone_by_scipy_expm(followers, paper_design):
    d = paper_design
    rng = np.random.default_rng(7)
    ref = copy.deepcopy(followers)
    adj = d.topology.adjacency
    p, q = d.C0.shape[0], d.A0.shape[0]
    t = 0.0
    forces = 0
    for k in range(40):
        t += 0.02 + rng.uniform(-0.003, 0.003)
        states = [Peer(y=rng.normal(size=p) * 8, vel=rng.normal(size=p) if rng.random() < 0.8 else None,
                       eta=rng.normal(size=q) * 8 if rng.random() < 0.8 else None,
                       yhat=rng.normal(size=p), stamp_s=t - rng.uniform(0, 0.06)) for _ in followers]
        leader = Peer(y=rng.normal(size=p), vel=None, eta=rng.normal(size=q) * 8,
                      yhat=rng.normal(size=p), stamp_s=t - 0.01)
        items = []
        for i, f in enumerate(followers):
            # neighbours come and go (degrees differ), some fields are close, each follower
            # has its own time, lead and barrier horizon
            peers = [(float(adj[i, j]), states[j]) for j in np.flatnonzero(adj[i]) if rng.random() < 0.8]
            others = [Peer(y=states[j].y * 0.06 + 0.7 * rng.normal(size=p), vel=states[j].vel,
                           eta=None, yhat=states[j].yhat, stamp_s=states[j].stamp_s)
                      for j in range(len(followers)) if j != i and rng.random() < 0.5]
            for g in (f, ref[i]):
                g.lead_s = 0.0 if (k + i) % 3 == 0 else 0.004
                g.hold_s = None if k % 2 else 0.05
            items.append((f, TickInput(t + 0.001 * (i % 3), rng.normal(size=p), rng.normal(size=p),
                                       peers, leader if rng.random() < 0.9 else None, others)))
        results = tick_many(items)
        for (f, x), res, g in zip(items, results, ref, strict=True):
            u, u_law, F = _reference_tick(g, x)
            forces += bool(np.any(F != 0))
            np.testing.assert_allclose(res.u_law, u_law, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(res.u, u, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(res.F, F, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(f.eta, g.eta, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(f.xhat, g.xhat, rtol=1e-9, atol=1e-9)
            # the distances the agent counts safety events with: each pair's own, in order
            if x.others:
                want = [np.linalg.norm(np.asarray(x.y) - q.position_at(x.t)) for q in x.others]
                np.testing.assert_allclose(res.distances, want, rtol=1e-12)
            else:
                assert res.distances is None
    assert forces > 20  # the fields were in play


def test_a_follower_alone_is_a_stack_of_one(followers, paper_design):
    """``tick`` and ``tick_many`` of one item are the same code path: the twin and a live
    agent of its own step exactly as a hosted one."""
    a, b = followers[0], copy.deepcopy(followers[0])
    x = TickInput(0.5, np.array([1.0, 2.0]), np.array([0.1, 0.0]), [], None, [])
    ra = a.tick(x.t, x.y, x.v, x.peers, x.leader, x.others)
    (rb,) = tick_many([(b, x)])
    assert np.array_equal(ra.u, rb.u) and np.array_equal(a.xhat, b.xhat)
