"""A plain reference implementation of the closed loop of SPEC §1, for ``bench_sim.py``.

Written the way a user would write it first: a right-hand side that loops over agents and
pairs in Python with small per-agent numpy matrices, integrated by
``scipy.integrate.solve_ivp`` with its default method (RK45). It shares nothing with
``gfmav.sim`` or ``gfmav.core`` except the numbers it reads: the mission (models,
topology, formations, safety distances, initial states) and the gains of Algorithm 1
(``X, U, K1, K2, K3, L0, μ, K0`` from :func:`gfmav.core.design.design`; the design is not
what is compared). Forces, compensation, law (21)/(5), observers and leaders are
re-implemented here, one agent at a time.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.integrate import solve_ivp

from gfmav.run import RunData

__all__ = ["reference_simulate", "ReferenceLoop"]


def _force(D: float, s) -> float:
    """``f_CA(D) + f_CM(D)`` (SPEC §1, potential fields), one pair."""
    f = 0.0
    if s.D_CA_min < D <= s.D_CA_max:
        f += s.k_CA * D / abs(D - s.D_CA_min) ** s.v_CA
    elif s.D_CA_max < D <= s.D_CA_max_exp:
        fb = s.k_CA * s.D_CA_max / (2 * abs(s.D_CA_max - s.D_CA_min) ** s.v_CA)
        w = math.pi / (s.D_CA_max_exp - s.D_CA_max)
        f += fb * math.cos(w * (D - s.D_CA_max)) + fb
    if s.D_CM_min < D <= s.D_CM_max:
        f += -s.k_CM * D / abs(D - s.D_CM_max) ** s.v_CM
    elif s.D_CM_min_exp < D <= s.D_CM_min:
        fb = -s.k_CM * s.D_CM_min / (2 * abs(s.D_CM_min - s.D_CM_max) ** s.v_CM)
        w = math.pi / (s.D_CM_min - s.D_CM_min_exp)
        f += -fb * math.cos(w * (D - s.D_CM_min_exp)) + fb
    return f


def _h(formation, t: float):
    """``(h_i(t), h_i'(t))``; the paper's rotating polygon written out, anything else asked
    of the formation object."""
    if hasattr(formation, "radius_m"):
        r, w = formation.radius_m, formation.rate_rad_s
        phi = w * t + formation.phase_rad
        s, c = math.sin(phi), math.cos(phi)
        return (np.array([r * s, r * w * c, r * c, -r * w * s]),
                np.array([r * w * c, -r * w * w * s, -r * w * s, -r * w * w * c]))
    return np.asarray(formation.h(t), float), np.asarray(formation.hdot(t), float)


class ReferenceLoop:
    """``z' = f(t, z)`` with ``z = [x, x̂, η̂, x_0]`` laid out as in ``gfmav.sim``, one agent at a
    time."""

    def __init__(self, mission, d, safety: bool):
        self.safety = safety
        self.s = mission.safety.params
        fol, lead = mission.followers, mission.leaders
        self.M, self.N = len(fol), len(lead)
        self.A0, self.C0, self.K0, self.mu = d.A0, d.C0, d.K0, d.mu
        self.n0 = d.A0.shape[0]
        self.agents = []
        for a, g in zip(fol, d.followers, strict=True):
            A, B, C = a.vehicle.model.A, a.vehicle.model.B, a.vehicle.model.C
            self.agents.append(dict(
                A=A, B=B, C=C, K1=g.K1, K2=g.K2, K3Ct=g.K3 @ C.T, L0=g.L0,
                R=-np.linalg.pinv(B) @ g.X, n=A.shape[0], formation=a.formation))
        groups = [g.id for g in mission.groups]
        self.group = [groups.index(a.group) for a in fol]
        self.leader = [groups.index(a.group) for a in lead]
        self.leader_of = [self.leader.index(g) for g in self.group]
        adj = d.topology.adjacency
        self.neigh = [[(j, float(adj[i, j])) for j in range(self.M) if adj[i, j] != 0]
                      for i in range(self.M)]
        self.pin = [float(w) for w in d.topology.pinning]
        mode = mission.safety.pairs
        self.pairs = [(i, j) for i in range(self.M) for j in range(i + 1, self.M)
                      if mode == "all"
                      or (mode == "group" and self.group[i] == self.group[j])
                      or (mode == "edges" and (adj[i, j] != 0 or adj[j, i] != 0))]
        off = 0
        self.sx, self.sxh = [], []
        for ag in self.agents:
            self.sx.append(slice(off, off + ag["n"]))
            off += ag["n"]
        for ag in self.agents:
            self.sxh.append(slice(off, off + ag["n"]))
            off += ag["n"]
        self.seta = [slice(off + k * self.n0, off + (k + 1) * self.n0) for k in range(self.M)]
        off += self.M * self.n0
        self.sl = [slice(off + k * self.n0, off + (k + 1) * self.n0) for k in range(self.N)]
        self.size = off + self.N * self.n0
        self.z0 = np.zeros(self.size)
        for k, a in enumerate(fol):
            self.z0[self.sx[k]] = a.x0
        for k, a in enumerate(lead):
            self.z0[self.sl[k]] = a.x0

    def law(self, t, z):
        """Outputs, forces, formation offsets and inputs of every follower."""
        ys = [ag["C"] @ z[self.sx[i]] for i, ag in enumerate(self.agents)]
        Fs = [np.zeros_like(y) for y in ys]
        if self.safety:
            for i, j in self.pairs:
                dv = ys[i] - ys[j]
                D = math.sqrt(float(dv @ dv))
                if D > 0:
                    fe = _force(D, self.s) / D * dv
                    Fs[i] = Fs[i] + fe
                    Fs[j] = Fs[j] - fe
        hs, us = [], []
        for i, ag in enumerate(self.agents):
            h, hd = _h(ag["formation"], t)
            r = ag["R"] @ (self.A0 @ h - hd)
            u = ag["K1"] @ z[self.sxh[i]] + ag["K2"] @ (z[self.seta[i]] + h) + r
            if self.safety:
                u = u - ag["K3Ct"] @ Fs[i]
            hs.append(h)
            us.append(u)
        return ys, Fs, hs, us

    def __call__(self, t, z):
        ys, _, _, us = self.law(t, z)
        dz = np.empty_like(z)
        for i, ag in enumerate(self.agents):
            x, xh, u = z[self.sx[i]], z[self.sxh[i]], us[i]
            dz[self.sx[i]] = ag["A"] @ x + ag["B"] @ u
            dz[self.sxh[i]] = ag["A"] @ xh + ag["B"] @ u + ag["L0"] @ (ag["C"] @ xh - ys[i])
        yhat = [self.C0 @ z[self.seta[i]] for i in range(self.M)]
        for i in range(self.M):
            innov = self.pin[i] * (yhat[i] - self.C0 @ z[self.sl[self.leader_of[i]]])
            for j, a in self.neigh[i]:
                innov = innov + a * (yhat[i] - yhat[j])
            dz[self.seta[i]] = self.A0 @ z[self.seta[i]] - self.mu * (self.K0 @ innov)
        for k in range(self.N):
            dz[self.sl[k]] = self.A0 @ z[self.sl[k]]
        return dz


def reference_simulate(mission, d, safety: bool = True, t_end: float | None = None,
                       rtol: float = 1e-8, atol: float = 1e-10, sample_hz: float = 50.0,
                       method: str = "RK45") -> RunData:
    """Integrate the closed loop with the per-agent right-hand side and sample it on the
    same grid as :func:`gfmav.sim.simulate`. ``wall_time_s`` is the whole call (integration
    and sampling); ``extra["integrate_s"]`` the integration alone."""
    t_end = mission.horizon_s if t_end is None else float(t_end)
    t0 = time.perf_counter()
    loop = ReferenceLoop(mission, d, safety)
    ts = np.linspace(0.0, t_end, int(round(t_end * sample_hz)) + 1)
    sol = solve_ivp(loop, (0.0, t_end), loop.z0, method=method, t_eval=ts, rtol=rtol, atol=atol)
    t_int = time.perf_counter() - t0
    if sol.status != 0:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    T, M, N, n0 = len(ts), loop.M, loop.N, loop.n0
    nmax = max(ag["n"] for ag in loop.agents)
    mmax = max(ag["B"].shape[1] for ag in loop.agents)
    p = d.C0.shape[0]
    Y, Fs, H = np.empty((T, M, p)), np.zeros((T, M, p)), np.empty((T, M, n0))
    U = np.full((T, M, mmax), np.nan)
    X, XH = np.full((T, M, nmax), np.nan), np.full((T, M, nmax), np.nan)
    eta, x0 = np.empty((T, M, n0)), np.empty((T, N, n0))
    for k, (t, z) in enumerate(zip(sol.t, sol.y.T, strict=True)):
        ys, fs, hs, us = loop.law(t, z)
        for i, ag in enumerate(loop.agents):
            Y[k, i], Fs[k, i], H[k, i] = ys[i], fs[i], hs[i]
            U[k, i, : us[i].shape[0]] = us[i]
            X[k, i, : ag["n"]] = z[loop.sx[i]]
            XH[k, i, : ag["n"]] = z[loop.sxh[i]]
            eta[k, i] = z[loop.seta[i]]
        for j in range(N):
            x0[k, j] = z[loop.sl[j]]
    wall = time.perf_counter() - t0
    return RunData(
        mission=mission.name, source="reference", safety=safety,
        follower_ids=[a.id for a in mission.followers], leader_ids=[a.id for a in mission.leaders],
        follower_group=[a.group for a in mission.followers],
        leader_group=[a.group for a in mission.leaders],
        t=sol.t, y=Y, h_y=H @ d.C0.T, x0=x0, y0=x0 @ d.C0.T, eta=eta, x=X, xhat=XH, u=U, F=Fs,
        follower_alt_m=np.tile([a.altitude_m for a in mission.followers], (T, 1)),
        leader_alt_m=np.tile([a.altitude_m for a in mission.leaders], (T, 1)),
        pairs=np.array(loop.pairs, dtype=int).reshape(-1, 2),
        D_CA_min=mission.safety.params.D_CA_min, D_CM_max=mission.safety.params.D_CM_max,
        wall_time_s=wall,
        extra={"solver": method, "nfev": int(sol.nfev), "rtol": rtol, "atol": atol,
               "integrate_s": t_int},
    )


def main(argv=None) -> int:
    """What a user's first script does: the mission under both laws, the metrics printed as
    JSON (nothing recorded, nothing drawn)."""
    import argparse
    import json

    from gfmav.core.design import design
    from gfmav.metrics import metrics
    from gfmav.mission import load_mission

    ap = argparse.ArgumentParser(description="the plain per-agent reference, as a script")
    ap.add_argument("mission", nargs="?")
    ap.add_argument("--t-end", type=float)
    args = ap.parse_args(argv)
    m = load_mission(args.mission)
    d = design(m.problem())
    run = reference_simulate(m, d, safety=True, t_end=args.t_end)
    reference_simulate(m, d, safety=False, t_end=args.t_end)  # as gfmav simulate: both laws
    print(json.dumps(metrics(run)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
