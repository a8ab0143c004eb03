"""The offline closed loop of SPEC §1: followers, observers, leaders and law (21) (or (5)),
integrated across all agents at once.

The right-hand side works on arrays over agents, never a Python loop per agent, so its cost
grows with the number of agents through array sizes. The potential field is stiff near
``D_CA,min`` (≈2·10⁴ at 0.66 m with the paper's values), so the integration is adaptive: the
explicit 8th-order Dormand-Prince method DOP853 with its 7th-order dense output for the
sample grid, at tight tolerances.

Apart from the potential field and the formation reference ``h(t)``, the closed loop is
linear in ``z = [x, x̂, η̂, x_0]``: ``z' = A z + G_h h(t) + G_ḣ ḣ(t) + G_F F(y)``. For small
swarms (state size up to :data:`FUSED_MAX`) these matrices are obtained once by applying the
core functions (law (21) via :func:`~gfmav.core.law.control`, the observers via
:mod:`gfmav.core.observers`) to the columns of the identity, which gives them exactly: there
is still one implementation of the law, and :meth:`ClosedLoop.evaluate` computes the same
rates by calling the core functions directly. Larger swarms call the core functions on the
sparse stacked matrices at every evaluation, and with many safety pairs evaluate only those
that can carry a force (:class:`_PairList`, exact). The integrator is a lean DOP853 loop
(:func:`dop853`) with the step control of ``scipy.integrate.solve_ivp``: it evaluates the
formation reference once per step for all its stages, and samples in batches.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from gfmav.core.design import Design
from gfmav.core.formation import FormationSet
from gfmav.core.law import compensation, control
from gfmav.core.observers import innovation, leader_observer_rate, state_observer_rate
from gfmav.core.potential import force_magnitude, pair_forces, pair_indices
from gfmav.core.stack import Stack, stack
from gfmav.mission import Mission
from gfmav.run import RunData
from gfmav.sim_dop853 import BLAS_BELOW, Dop853Result, dop853
from gfmav.sim_pairs import TREE_PAIRS_MIN, _PairList

__all__ = ["ClosedLoop", "simulate", "SimOptions", "dop853", "Dop853Result", "BLAS_BELOW",
           "TREE_PAIRS_MIN"]

FUSED_MAX = 256
"""Largest state size for which the linear part is one dense matrix: above it a dense product
reads more memory than the sparse core calls cost."""
DENSE_PAIRS_MAX = 64
"""Up to this many safety pairs, pair differences and force sums are dense matrix products."""
PAIR_LIST_MIN = 2000
"""From this many safety pairs on, only the pairs that can carry a force are evaluated."""


@dataclass(frozen=True)
class SimOptions:
    rtol: float = 1e-9
    """Relative tolerance. At 1e-8 DOP853 takes steps of up to 0.5 s on the default mission,
    where its error estimate no longer holds: sampled leader-observer states are then wrong
    by ~3e-3 and the final leader-observer error by a factor of 5; 1e-9 costs few more steps."""
    atol: float = 1e-11
    sample_hz: float = 50.0
    """Rate of the recorded time series."""
    method: str = "DOP853"
    """``DOP853`` uses the built-in integrator; any other ``solve_ivp`` method is passed on."""


# ---------------------------------------------------------------------------- the closed loop

class ClosedLoop:
    """``z' = f(t, z)`` for ``z = [x, x̂, η̂, x_0]`` of the whole mission.

    ``fused`` chooses the dense affine right-hand side (default: for state sizes up to
    :data:`FUSED_MAX`); both give the rates of :meth:`evaluate` to rounding.
    """

    def __init__(self, mission: Mission, d: Design, safety: bool = True,
                 fused: bool | None = None):
        self.mission, self.design, self.safety = mission, d, safety
        self.st: Stack = stack(d)
        st = self.st
        self.M, self.N, self.n0, self.p = st.M, len(mission.leaders), st.n0, st.p
        self.formations = FormationSet([a.formation for a in mission.followers])
        self.has_r = bool(np.any(np.abs(st.R.data if sp.issparse(st.R) else st.R) > 0))
        self.I, self.J = pair_indices(st.group, mission.safety.pairs, d.topology.adjacency)
        self.params = mission.safety.params
        self.L_F = sp.csr_matrix(d.L_F) if self.M > 64 else np.asarray(d.L_F)
        self.w0 = d.topology.pinning
        groups = [g.id for g in mission.groups]
        self.leader_of = np.array([groups.index(a.group) for a in mission.followers])
        nx = st.nx
        self.sx = slice(0, nx)
        self.measures_y = all(not f.disturbance for f in d.followers)
        """Every own-state observer measures the output alone (law (21) as the paper has it)."""
        self.sxh = slice(nx, nx + st.nxo)
        """The own-state observers: ``x̂`` (with ``d̂`` where a follower estimates it)."""
        self.seta = slice(nx + st.nxo, nx + st.nxo + self.M * self.n0)
        self.sl = slice(self.seta.stop, self.seta.stop + self.N * self.n0)
        self.size = self.sl.stop
        self.nfev = 0
        self.fused = self.size <= FUSED_MAX if fused is None else bool(fused)
        self._stage: dict[float, object] = {}
        self._pairs = _PairList(self.I, self.J, self.params, st.group, mission.safety.pairs) \
            if safety and len(self.I) >= PAIR_LIST_MIN else None
        if self.fused:
            self._build_fused()
        self.rhs = self._make_rhs()
        """``dz = rhs(t, z)``: :meth:`__call__` without the count of evaluations."""

    def initial_state(self) -> np.ndarray:
        z = np.zeros(self.size)
        z[self.sx] = np.concatenate([a.x0 for a in self.mission.followers])
        z[self.sl] = np.concatenate([a.x0 for a in self.mission.leaders])
        return z

    # -- the rates, from the core functions

    def rates(self, z: np.ndarray, h: np.ndarray, hd: np.ndarray, F: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(dz, y, u)`` for given ``h``, ``h'`` and force sums ``F`` (``None``: law (5)).

        One state: ``z`` ``(size,)``, ``h``, ``hd`` ``(M, n0)``, ``F`` ``(M, p)``. A batch of
        ``S`` states: ``z`` ``(size, S)``, ``h``, ``hd`` ``(S, M, n0)``, ``F`` ``(S, M, p)``;
        then ``dz`` is ``(size, S)``, ``y`` ``(M p, S)`` and ``u`` ``(nu, S)``.
        """
        st, d = self.st, self.design
        M, N, n0, p = self.M, self.N, self.n0, self.p
        x, xh = z[self.sx], z[self.sxh]
        if z.ndim == 1:
            eta = z[self.seta].reshape(M, n0)
            x0 = z[self.sl].reshape(N, n0)
            eta_plus_h = (eta + h).reshape(-1)
            Fv = None if F is None else F.reshape(-1)
        else:
            S = z.shape[1]
            # follower-major batches (M, S, ·): the core functions act on the last axis
            eta = z[self.seta].reshape(M, n0, S).transpose(0, 2, 1)
            x0 = z[self.sl].reshape(N, n0, S).transpose(0, 2, 1)
            eta_plus_h = (eta + h.transpose(1, 0, 2)).transpose(0, 2, 1).reshape(M * n0, S)
            Fv = None if F is None else F.reshape(S, M * p).T
        r = self._compensation(h, hd)
        y = st.C @ x
        u = control(st.K1, st.K2, st.K3Ct, xh, eta_plus_h, r, Fv)
        dz = np.empty(z.shape)
        dz[self.sx] = st.A @ x + st.B @ u
        dz[self.sxh] = state_observer_rate(st.A_obs, st.B_obs, st.C_obs, st.L0, xh, u,
                                           y if self.measures_y else st.C_meas @ x)
        yhat = eta @ d.C0.T
        y0 = (x0 @ d.C0.T)[self.leader_of]
        if z.ndim == 1:
            innov = innovation(yhat, self.L_F, self.w0, y0)
            deta = leader_observer_rate(d.A0, d.K0, d.mu, eta, innov)
            dz[self.seta] = deta.reshape(-1)
            dz[self.sl] = (x0 @ d.A0.T).reshape(-1)
        else:
            innov = innovation(yhat.reshape(M, S * p), self.L_F, self.w0,
                               y0.reshape(M, S * p)).reshape(M, S, p)
            deta = leader_observer_rate(d.A0, d.K0, d.mu, eta, innov)
            dz[self.seta] = deta.transpose(0, 2, 1).reshape(M * n0, S)
            dz[self.sl] = (x0 @ d.A0.T).transpose(0, 2, 1).reshape(N * n0, S)
        return dz, y, u

    def _compensation(self, h, hd):
        if not self.has_r:
            return 0.0
        if h.ndim == 2:
            return compensation(self.st.R, self.design.A0, h, hd)
        return np.stack([compensation(self.st.R, self.design.A0, a, b)
                         for a, b in zip(h, hd, strict=True)], axis=1)

    def forces(self, Y: np.ndarray) -> np.ndarray:
        """``F`` ``(M, p)`` of law (21) at outputs ``Y`` ``(M, p)``."""
        if self._pairs is not None:
            return self._pairs.forces(Y)
        return pair_forces(Y, self.I, self.J, self.params)[0]

    def evaluate(self, t: float, z: np.ndarray):
        """Everything at ``(t, z)`` from the core functions: ``(dz, y, u, F, h)``."""
        h, hd = self.formations.both(t)
        Y = (self.st.C @ z[self.sx]).reshape(self.M, self.p)
        F = pair_forces(Y, self.I, self.J, self.params)[0] if self.safety else None
        dz, _, u = self.rates(z, h, hd, F)
        return dz, Y, u, F, h

    # -- the fast right-hand side

    def _build_fused(self):
        """The matrices of the affine part, from :meth:`rates` on the identity (exact: the
        rates are linear in ``z``, ``h``, ``h'`` and ``F`` jointly)."""
        M, n0, p, size = self.M, self.n0, self.p, self.size
        nh, nF = M * n0, M * p
        S = size + 2 * nh + nF
        E = np.eye(S)
        Z = E[:size]
        H = E[size:size + nh].T.reshape(S, M, n0)
        HD = E[size + nh:size + 2 * nh].T.reshape(S, M, n0)
        F = E[size + 2 * nh:].T.reshape(S, M, p)
        dz, y, u = self.rates(Z, H, HD, F)
        self._A = np.ascontiguousarray(dz[:, :size])
        self._U = np.ascontiguousarray(u.T)  # u = [z, h, h', F] @ _U, for the samples
        # rows in the order of FormationSet.stacked: [h_i, h_i'] follower by follower
        G_h = dz[:, size:size + nh].T.reshape(M, n0, size)
        G_hd = dz[:, size + nh:size + 2 * nh].T.reshape(M, n0, size)
        self._G_hh = np.ascontiguousarray(np.concatenate([G_h, G_hd], axis=1).reshape(-1, size))
        G_F = dz[:, size + 2 * nh:]
        self._Cz = np.ascontiguousarray(y[:, :size])
        self._G_F = np.ascontiguousarray(G_F)
        self._Dz = self._G_fe = None
        P = len(self.I)
        if self.safety and 0 < P <= DENSE_PAIRS_MAX:
            # pair differences d_k = y_I − y_J (rows c·P + k) and F = Σ ±f e: G_F · incidence
            rows = [self.I * p + c for c in range(p)], [self.J * p + c for c in range(p)]
            pairs = list(zip(*rows, strict=True))
            self._Dz = np.concatenate([self._Cz[i] - self._Cz[j] for i, j in pairs])
            self._G_fe = np.concatenate([G_F[:, i] - G_F[:, j] for i, j in pairs], axis=1)
            # squared distances strictly inside (D_CA,max,exp, D_CM,min,exp] (with a margin
            # for rounding in the square root) mean no pair is in a field
            lo = max(self.params.D_CA_max, self.params.D_CA_max_exp)
            hi = min(self.params.D_CM_min, self.params.D_CM_min_exp)
            self._lo2, self._hi2 = lo * lo * (1 + 1e-12), hi * hi * (1 - 1e-12)
            self._A_Dz = np.vstack([self._A, self._Dz])  # one product for both

    def inputs(self, Z: np.ndarray, h: np.ndarray, hd: np.ndarray, F: np.ndarray | None
               ) -> np.ndarray:
        """``u`` ``(T, nu)`` of samples ``Z`` ``(T, size)``, ``h``, ``hd`` ``(T, M, n0)``,
        ``F`` ``(T, M, p)`` (or None)."""
        T = Z.shape[0]
        if self.fused:
            size, nh = self.size, self.M * self.n0
            U = Z @ self._U[:size]
            U += h.reshape(T, -1) @ self._U[size:size + nh]
            U += hd.reshape(T, -1) @ self._U[size + nh:size + 2 * nh]
            if F is not None:
                U += F.reshape(T, -1) @ self._U[size + 2 * nh:]
            return U
        U = np.empty((T, self.st.nu))
        chunk = max(1, (1 << 20) // max(self.size, 1))  # samples per batch: ~8 MB arrays
        for a in range(0, T, chunk):
            b = min(T, a + chunk)
            U[a:b] = self.rates(np.ascontiguousarray(Z[a:b].T), h[a:b], hd[a:b],
                                None if F is None else F[a:b])[2].T
        return U

    def prepare(self, ts: np.ndarray) -> None:
        """Evaluate the formation reference at the stage times ``ts`` of the coming step."""
        ts = np.asarray(ts, dtype=float)
        self._stage.clear()  # in place: the right-hand side holds this dict
        if self.fused:
            g = self.formations.stacked(ts).reshape(len(ts), -1) @ self._G_hh
            self._stage.update(zip(ts.tolist(), g, strict=True))
        else:
            h, hd = self.formations.both(ts)
            self._stage.update(zip(ts.tolist(), zip(h, hd, strict=True), strict=True))

    def _staged(self, t: float):
        v = self._stage.get(t)
        if v is None:
            v = self.formations.stacked(t).reshape(-1) @ self._G_hh if self.fused \
                else self.formations.both(t)
        return v

    def __call__(self, t: float, z: np.ndarray) -> np.ndarray:
        """``dz`` at ``(t, z)``; ``h(t)`` comes from :meth:`prepare` when ``t`` is a stage time
        of the current step."""
        self.nfev += 1
        return self.rhs(t, z)

    def _make_rhs(self):
        """The right-hand side as a closure over its arrays (a few µs per evaluation on a
        small swarm, where attribute look-ups count)."""
        stage, staged, safety = self._stage, self._staged, self.safety
        if not self.fused:
            C, sx, M, p, rates, forces = self.st.C, self.sx, self.M, self.p, self.rates, \
                self.forces

            def rhs(t, z):
                h, hd = staged(t)
                F = forces((C @ z[sx]).reshape(M, p)) if safety else None
                return rates(z, h, hd, F)[0]
            return rhs
        if self._Dz is None:
            A, Cz, G_F, M, p, forces = self._A, self._Cz, self._G_F, self.M, self.p, self.forces

            def rhs(t, z):
                v = stage.get(t)
                dz = A @ z
                dz += staged(t) if v is None else v
                if safety:
                    dz += G_F @ forces((Cz @ z).reshape(M, p)).reshape(-1)
                return dz
            return rhs
        A_Dz, G_fe, size, p, params = self._A_Dz, self._G_fe, self.size, self.p, self.params
        lo2_in, hi2_in = self._lo2, self._hi2

        def rhs(t, z):
            v = stage.get(t)
            w = A_Dz @ z
            dz = w[:size]
            dz += staged(t) if v is None else v
            d = w[size:].reshape(p, -1)
            q = d * d
            D2 = q[0] + q[1] if p == 2 else q.sum(axis=0)
            lo2 = D2.min()
            if lo2 > lo2_in and D2.max() < hi2_in:  # no pair in a field
                return dz
            D = np.sqrt(D2)
            f = force_magnitude(D, params)
            if lo2 > 0:
                dz += G_fe @ (d * (f / D)).reshape(-1)
            else:
                with np.errstate(invalid="ignore", divide="ignore"):
                    dz += G_fe @ np.where(D > 0, d * (f / D), 0.0).reshape(-1)
            return dz
        return rhs


# ---------------------------------------------------------------------------- simulate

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
    t_wall = time.perf_counter()
    if options.method == "DOP853":
        res = dop853(loop.rhs, 0.0, z0, t_eval, options.rtol, options.atol,
                     prepare=loop.prepare, progress=progress)
        Z, extra = res.y, {"nfev": res.nfev, "steps": res.nsteps, "rejected": res.nrejected}
    else:
        fun = loop
        if progress is not None:
            def fun(t, z):
                progress(t)
                return loop(t, z)
        from scipy.integrate import solve_ivp  # only for methods other than DOP853

        sol = solve_ivp(fun, (0.0, t_end), z0, method=options.method, t_eval=t_eval,
                        rtol=options.rtol, atol=options.atol)
        if sol.status != 0:
            raise RuntimeError(f"integration failed at t = {sol.t[-1]:.3f} s: {sol.message}")
        Z, extra = sol.y.T, {"nfev": int(sol.nfev)}
    wall = time.perf_counter() - t_wall
    extra = {"solver": options.method, **extra, "rtol": options.rtol, "atol": options.atol}
    if loop._pairs is not None:
        extra["pair_list_rebuilds"] = loop._pairs.rebuilds
    return _sampled_run(mission, d, loop, t_eval, Z, safety, wall, extra)


def _padded_index(slices: tuple[slice, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``(idx, pad)`` ``(M, width)``: stacked index of each follower's entries, NaN padding."""
    width = max(s.stop - s.start for s in slices)
    k = np.arange(width)
    start = np.array([s.start for s in slices])[:, None]
    size = np.array([s.stop - s.start for s in slices])[:, None]
    pad = k >= size
    return np.where(pad, 0, start + k), pad


def _per_follower(v: np.ndarray, slices) -> np.ndarray:
    """Stacked ``(T, n)`` values → ``(T, M, n_max)``, NaN-padded."""
    idx, pad = _padded_index(slices)
    out = v[:, idx]
    out[:, pad] = np.nan
    return out


def _sampled_run(mission, d, loop: ClosedLoop, ts, Z, safety, wall, extra) -> RunData:
    """The run at the sample times ``ts`` (states ``Z`` ``(T, size)``), every quantity from the
    core functions, evaluated for all samples at once."""
    st = loop.st
    M, N, n0, p = loop.M, loop.N, loop.n0, loop.p
    ts = np.asarray(ts, dtype=float)
    T = len(ts)
    H, HD = loop.formations.both(ts)
    Y = (Z[:, loop.sx] @ st.C.T if not sp.issparse(st.C) else (st.C @ Z[:, loop.sx].T).T)
    Y = np.asarray(Y).reshape(T, M, p)
    Fs = np.zeros((T, M, p))
    if safety and loop._pairs is not None:
        for k in range(T):
            Fs[k] = loop.forces(Y[k])
    elif safety:
        P = max(len(loop.I), 1)
        chunk = max(1, (1 << 20) // P)  # samples per call: at most ~1M pairs at once
        for a in range(0, T, chunk):
            b = min(T, a + chunk)
            off = (np.arange(b - a) * M)[:, None]
            I = (loop.I[None, :] + off).reshape(-1)
            J = (loop.J[None, :] + off).reshape(-1)
            Fs[a:b] = pair_forces(Y[a:b].reshape(-1, p), I, J, loop.params)[0].reshape(b - a, M, p)
    U = loop.inputs(Z, H, HD, Fs if safety else None)
    eta = Z[:, loop.seta].reshape(T, M, n0)
    x0 = Z[:, loop.sl].reshape(T, N, n0)
    return RunData(
        mission=mission.name, source="simulate", safety=safety,
        follower_ids=[a.id for a in mission.followers], leader_ids=[a.id for a in mission.leaders],
        follower_group=[a.group for a in mission.followers],
        leader_group=[a.group for a in mission.leaders],
        t=ts, y=Y, h_y=H @ d.C0.T, x0=x0, y0=x0 @ d.C0.T, eta=eta,
        x=_per_follower(Z[:, loop.sx], st.x_slices),
        xhat=_per_follower(Z[:, loop.sxh], st.xhat_slices),
        u=_per_follower(U, st.u_slices), F=Fs,
        follower_alt_m=np.tile([a.altitude_m for a in mission.followers], (T, 1)),
        leader_alt_m=np.tile([a.altitude_m for a in mission.leaders], (T, 1)),
        pairs=np.stack([loop.I, loop.J], axis=1),
        D_CA_min=mission.safety.params.D_CA_min, D_CM_max=mission.safety.params.D_CM_max,
        wall_time_s=wall, extra=extra,
    )
