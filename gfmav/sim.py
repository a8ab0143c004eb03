"""The offline closed loop of SPEC §1: followers, observers, leaders and law (21) (or (5)),
integrated across all agents at once.

The right-hand side evaluates the core functions on stacked (block-diagonal) matrices, so
its cost grows with the number of agents through array sizes, not Python loops. The
potential field is stiff near ``D_CA,min`` (≈2·10⁴ at 0.66 m with the paper's values), so
the integration is adaptive: an explicit 8th-order Dormand-Prince method with error control
(``scipy.integrate.solve_ivp(method="DOP853")``) at tight tolerances.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from gfmav.core.design import Design
from gfmav.core.formation import FormationSet
from gfmav.core.law import compensation, control
from gfmav.core.observers import innovation, leader_observer_rate, state_observer_rate
from gfmav.core.potential import pair_forces, pair_indices
from gfmav.core.stack import Stack, stack
from gfmav.mission import Mission
from gfmav.run import RunData

__all__ = ["ClosedLoop", "simulate", "SimOptions"]


@dataclass(frozen=True)
class SimOptions:
    rtol: float = 1e-8
    atol: float = 1e-10
    sample_hz: float = 50.0
    """Rate of the recorded time series."""
    method: str = "DOP853"


class ClosedLoop:
    """``z' = f(t, z)`` for ``z = [x, x̂, η̂, x_0]`` of the whole mission."""

    def __init__(self, mission: Mission, d: Design, safety: bool = True):
        self.mission, self.design, self.safety = mission, d, safety
        self.st: Stack = stack(d)
        st = self.st
        self.M, self.N, self.n0, self.p = st.M, len(mission.leaders), st.n0, st.p
        self.formations = FormationSet([a.formation for a in mission.followers])
        self.has_r = bool(np.any(np.abs(np.asarray(
            st.R.toarray() if hasattr(st.R, "toarray") else st.R)) > 0))
        self.I, self.J = pair_indices(st.group, mission.safety.pairs, d.topology.adjacency)
        self.params = mission.safety.params
        self.L_F = d.L_F
        self.w0 = d.topology.pinning
        groups = [g.id for g in mission.groups]
        self.leader_of = np.array([groups.index(a.group) for a in mission.followers])
        nx = st.nx
        self.sx = slice(0, nx)
        self.sxh = slice(nx, 2 * nx)
        self.seta = slice(2 * nx, 2 * nx + self.M * self.n0)
        self.sl = slice(self.seta.stop, self.seta.stop + self.N * self.n0)
        self.size = self.sl.stop
        self.nfev = 0

    def initial_state(self) -> np.ndarray:
        z = np.zeros(self.size)
        z[self.sx] = np.concatenate([a.x0 for a in self.mission.followers])
        z[self.sl] = np.concatenate([a.x0 for a in self.mission.leaders])
        return z

    def evaluate(self, t: float, z: np.ndarray):
        """Everything at ``(t, z)``: ``(dz, y, u, F, h)``."""
        st, d = self.st, self.design
        x, xh = z[self.sx], z[self.sxh]
        eta = z[self.seta].reshape(self.M, self.n0)
        x0 = z[self.sl].reshape(self.N, self.n0)
        y = st.C @ x
        Y = y.reshape(self.M, self.p)
        h, hd = self.formations.both(t)
        r = compensation(st.R, d.A0, h, hd) if self.has_r else 0.0
        F = pair_forces(Y, self.I, self.J, self.params)[0] if self.safety else None
        u = control(st.K1, st.K2, st.K3Ct, xh, (eta + h).reshape(-1), r,
                    None if F is None else F.reshape(-1))
        dz = np.empty_like(z)
        dz[self.sx] = st.A @ x + st.B @ u
        dz[self.sxh] = state_observer_rate(st.A, st.B, st.C, st.L0, xh, u, y)
        y0 = x0 @ d.C0.T
        innov = innovation(eta @ d.C0.T, self.L_F, self.w0, y0[self.leader_of])
        dz[self.seta] = leader_observer_rate(d.A0, d.K0, d.mu, eta, innov).reshape(-1)
        dz[self.sl] = (x0 @ d.A0.T).reshape(-1)
        return dz, Y, u, F, h

    def __call__(self, t: float, z: np.ndarray) -> np.ndarray:
        self.nfev += 1
        return self.evaluate(t, z)[0]


def _pad(rows: list[np.ndarray], width: int) -> np.ndarray:
    out = np.full((len(rows), width), np.nan)
    for k, r in enumerate(rows):
        out[k, : r.shape[0]] = r
    return out


def simulate(mission: Mission, d: Design, safety: bool = True, t_end: float | None = None,
             options: SimOptions = SimOptions(), progress=None) -> RunData:
    """Simulate the closed loop and return the sampled run.

    Parameters
    ----------
    progress : callable(t) or None
        Called with the solver time as the integration advances.
    """
    t_end = mission.horizon_s if t_end is None else float(t_end)
    loop = ClosedLoop(mission, d, safety)
    z0 = loop.initial_state()
    n_samples = int(round(t_end * options.sample_hz)) + 1
    t_eval = np.linspace(0.0, t_end, n_samples)
    fun = loop
    if progress is not None:
        def fun(t, z):
            progress(t)
            return loop(t, z)
    t_wall = time.perf_counter()
    sol = solve_ivp(fun, (0.0, t_end), z0, method=options.method, t_eval=t_eval,
                    rtol=options.rtol, atol=options.atol)
    wall = time.perf_counter() - t_wall
    if sol.status != 0:
        raise RuntimeError(f"integration failed at t = {sol.t[-1]:.3f} s: {sol.message}")
    return _sampled_run(mission, d, loop, sol.t, sol.y.T, safety, wall,
                        {"solver": options.method, "nfev": int(sol.nfev), "rtol": options.rtol,
                         "atol": options.atol})


def _sampled_run(mission, d, loop: ClosedLoop, ts, Z, safety, wall, extra) -> RunData:
    st = loop.st
    M, N, n0, p = loop.M, loop.N, loop.n0, loop.p
    nmax = max(s.stop - s.start for s in st.x_slices)
    mmax = max(s.stop - s.start for s in st.u_slices)
    T = len(ts)
    Y = np.empty((T, M, p))
    U = np.full((T, M, mmax), np.nan)
    Fs = np.zeros((T, M, p))
    H = np.empty((T, M, n0))
    X = np.empty((T, M, nmax))
    XH = np.empty((T, M, nmax))
    for k, (t, z) in enumerate(zip(ts, Z, strict=True)):
        _, y, u, F, h = loop.evaluate(t, z)
        Y[k], H[k] = y, h
        if F is not None:
            Fs[k] = F
        U[k] = _pad([u[s] for s in st.u_slices], mmax)
        X[k] = _pad([z[loop.sx][s] for s in st.x_slices], nmax)
        XH[k] = _pad([z[loop.sxh][s] for s in st.x_slices], nmax)
    eta = Z[:, loop.seta].reshape(T, M, n0)
    x0 = Z[:, loop.sl].reshape(T, N, n0)
    return RunData(
        mission=mission.name, source="simulate", safety=safety,
        follower_ids=[a.id for a in mission.followers], leader_ids=[a.id for a in mission.leaders],
        follower_group=[a.group for a in mission.followers],
        leader_group=[a.group for a in mission.leaders],
        t=np.asarray(ts), y=Y, h_y=H @ d.C0.T, x0=x0, y0=x0 @ d.C0.T, eta=eta, x=X, xhat=XH,
        u=U, F=Fs,
        follower_alt_m=np.tile([a.altitude_m for a in mission.followers], (T, 1)),
        leader_alt_m=np.tile([a.altitude_m for a in mission.leaders], (T, 1)),
        pairs=np.stack([loop.I, loop.J], axis=1),
        D_CA_min=mission.safety.params.D_CA_min, D_CM_max=mission.safety.params.D_CM_max,
        wall_time_s=wall, extra=extra,
    )
