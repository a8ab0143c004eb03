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

import bisect
import math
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

__all__ = ["ClosedLoop", "simulate", "SimOptions", "dop853"]

FUSED_MAX = 256
"""Largest state size for which the linear part is one dense matrix: above it a dense product
reads more memory than the sparse core calls cost."""
DENSE_PAIRS_MAX = 64
"""Up to this many safety pairs, pair differences and force sums are dense matrix products."""
PAIR_LIST_MIN = 2000
"""From this many safety pairs on, only the pairs that can carry a force are evaluated."""
TREE_PAIRS_MIN = 200_000
"""From this many safety pairs on (``group`` or ``all`` pairs), the pair list is rebuilt by
neighbour search (a k-d tree) instead of from every pair's distance."""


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


class _PairList:
    """The safety pairs that can carry a force, kept exact with a skin (a Verlet list).

    A pair is left out only while its distance is certainly inside
    ``(D_CA,max,exp, D_CM,min,exp]``, where both fields are zero. At a rebuild the pairs with
    ``D_ref ∈ [D_CA,max,exp + skin, D_CM,min,exp − skin]`` are dropped. Distances are unchanged
    by a rigid motion, so each class of followers (its group when every pair is within a
    group, else the whole swarm) is compared with the best rigid motion of its reference
    positions: if every follower is less than ``skin/2`` from it, every distance has changed by
    less than ``skin`` and the dropped pairs still carry no force; otherwise the list is
    rebuilt. A formation that translates or rotates as a whole never triggers a rebuild.
    """

    def __init__(self, I, J, params, group, mode, tree: bool | None = None):
        self.I, self.J, self.params = I, J, params
        self.mode = mode
        self.tree = (mode in ("group", "all") and len(I) >= TREE_PAIRS_MIN) if tree is None \
            else bool(tree)
        # both fields vanish on (lo, hi] (for the ordered distances of SPEC §1,
        # (D_CA,max,exp, D_CM,min,exp])
        self.lo = max(params.D_CA_max, params.D_CA_max_exp)
        self.hi = min(params.D_CM_min, params.D_CM_min_exp)
        self.skin = (self.hi - self.lo) / 10.0  # ≈3.9 m with the paper's values
        # half the skin, less a margin for the rounding of distances in floating point
        self.tol2 = (0.5 * self.skin * (1 - 1e-9)) ** 2
        self.cls = np.asarray(group) if mode == "group" else np.zeros(len(group), dtype=int)
        self.ncls = int(self.cls.max()) + 1 if len(self.cls) else 0
        self.count = np.maximum(np.bincount(self.cls, minlength=self.ncls), 1).astype(float)
        self.Y_ref = None
        self.rebuilds = 0

    def _centred(self, Y):
        c = np.stack([np.bincount(self.cls, Y[:, k], self.ncls) for k in range(Y.shape[1])],
                     axis=1) / self.count[:, None]
        return Y - c[self.cls]

    def _off_rigid(self, Y) -> float:
        """Largest squared distance of a follower from the best rigid motion (translation, and
        in the plane rotation, per class) of its reference position."""
        Yc, R = self._centred(Y), self.R_ref
        if Y.shape[1] == 2:
            sxx = np.bincount(self.cls, R[:, 0] * Yc[:, 0] + R[:, 1] * Yc[:, 1], self.ncls)
            sxy = np.bincount(self.cls, R[:, 0] * Yc[:, 1] - R[:, 1] * Yc[:, 0], self.ncls)
            th = np.arctan2(sxy, sxx)
            c, s = np.cos(th)[self.cls], np.sin(th)[self.cls]
            ex = Yc[:, 0] - (c * R[:, 0] - s * R[:, 1])
            ey = Yc[:, 1] - (s * R[:, 0] + c * R[:, 1])
            return float((ex * ex + ey * ey).max())
        e = Yc - R
        return float(np.einsum("ij,ij->i", e, e).max())

    def forces(self, Y: np.ndarray) -> np.ndarray:
        """``F`` ``(M, p)`` at outputs ``Y``, equal to the sums over all pairs."""
        if not self.skin > 0:  # the fields leave no gap between them: every pair counts
            return pair_forces(Y, self.I, self.J, self.params)[0]
        if self.Y_ref is None or not self._off_rigid(Y) < self.tol2:
            if self.tree:
                self.Ia, self.Ja = self._search(Y)
            else:
                D = _distances(Y, self.I, self.J)
                keep = ~((D >= self.lo + self.skin) & (D <= self.hi - self.skin))
                self.Ia, self.Ja = self.I[keep], self.J[keep]
            self.Y_ref = Y.copy()
            self.R_ref = self._centred(Y)
            self.rebuilds += 1
        return pair_forces(Y, self.Ia, self.Ja, self.params)[0]

    def _search(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs the distance rule keeps, by neighbour search: those closer than
        ``lo + skin`` from a k-d tree (per class), and those not closer than ``hi - skin``
        only in a class wide enough to hold one (else none: a class whose every follower is
        within ``(hi - skin) / 2`` of its centroid has none). In the order of (I, J), so
        the force sums add the same terms in the same order as the full list."""
        from scipy.spatial import cKDTree

        near_r, far_r = self.lo + self.skin, self.hi - self.skin
        found = []
        members = [np.flatnonzero(self.cls == c) for c in range(self.ncls)]
        for idx in members:
            if len(idx) < 2:
                continue
            P = Y[idx]
            # D < near_r (strictly, as the rule keeps D < lo + skin)
            ab = cKDTree(P).query_pairs(np.nextafter(near_r, 0), output_type="ndarray")
            if len(ab):
                found.append(np.sort(idx[ab], axis=1))
            reach = np.sqrt(np.einsum("ij,ij->i", P - P.mean(axis=0), P - P.mean(axis=0)).max())
            if 2 * reach > far_r:  # pairs as far as hi - skin may exist: measure them all
                a, b = np.triu_indices(len(idx), 1)
                i, j = idx[a], idx[b]
                D = _distances(Y, i, j)
                far = D > far_r
                found.append(np.stack([i[far], j[far]], axis=1))
        if not found:
            return self.I[:0], self.J[:0]
        ij = np.unique(np.concatenate(found), axis=0)  # sorted as (I, J) are
        return ij[:, 0].astype(self.I.dtype), ij[:, 1].astype(self.J.dtype)


def _distances(Y: np.ndarray, I: np.ndarray, J: np.ndarray) -> np.ndarray:
    """``‖Y_I − Y_J‖`` gathered one coordinate at a time (faster than gathering rows)."""
    cols = [np.ascontiguousarray(Y[:, k]) for k in range(Y.shape[1])]
    return np.sqrt(sum((np.take(c, I) - np.take(c, J)) ** 2 for c in cols))


# ---------------------------------------------------------------------------- DOP853

# The Dormand-Prince 8(5,3) pair and its 7th-order dense output, as published with the
# code DOP853 of E. Hairer, S. P. Nørsett and G. Wanner, "Solving Ordinary Differential
# Equations I: Nonstiff Problems", 2nd ed., Springer 1993, Sec. II.10.
_C = np.array([
    0.0, 0.526001519587677318785587544488e-01, 0.789002279381515978178381316732e-01,
    0.118350341907227396726757197510, 0.281649658092772603273242802490,
    0.333333333333333333333333333333, 0.25, 0.307692307692307692307692307692,
    0.651282051282051282051282051282, 0.6, 0.857142857142857142857142857142, 1.0, 1.0,
    0.1, 0.2, 0.777777777777777777777777777778])
_A = np.zeros((16, 16))
for _row, _entries in {
    1: {0: 5.26001519587677318785587544488e-2},
    2: {0: 1.97250569845378994544595329183e-2, 1: 5.91751709536136983633785987549e-2},
    3: {0: 2.95875854768068491816892993775e-2, 2: 8.87627564304205475450678981324e-2},
    4: {0: 2.41365134159266685502369798665e-1, 2: -8.84549479328286085344864962717e-1,
        3: 9.24834003261792003115737966543e-1},
    5: {0: 3.7037037037037037037037037037e-2, 3: 1.70828608729473871279604482173e-1,
        4: 1.25467687566822425016691814123e-1},
    6: {0: 3.7109375e-2, 3: 1.70252211019544039314978060272e-1,
        4: 6.02165389804559606850219397283e-2, 5: -1.7578125e-2},
    7: {0: 3.70920001185047927108779319836e-2, 3: 1.70383925712239993810214054705e-1,
        4: 1.07262030446373284651809199168e-1, 5: -1.53194377486244017527936158236e-2,
        6: 8.27378916381402288758473766002e-3},
    8: {0: 6.24110958716075717114429577812e-1, 3: -3.36089262944694129406857109825,
        4: -8.68219346841726006818189891453e-1, 5: 2.75920996994467083049415600797e1,
        6: 2.01540675504778934086186788979e1, 7: -4.34898841810699588477366255144e1},
    9: {0: 4.77662536438264365890433908527e-1, 3: -2.48811461997166764192642586468,
        4: -5.90290826836842996371446475743e-1, 5: 2.12300514481811942347288949897e1,
        6: 1.52792336328824235832596922938e1, 7: -3.32882109689848629194453265587e1,
        8: -2.03312017085086261358222928593e-2},
    10: {0: -9.3714243008598732571704021658e-1, 3: 5.18637242884406370830023853209,
         4: 1.09143734899672957818500254654, 5: -8.14978701074692612513997267357,
         6: -1.85200656599969598641566180701e1, 7: 2.27394870993505042818970056734e1,
         8: 2.49360555267965238987089396762, 9: -3.0467644718982195003823669022},
    11: {0: 2.27331014751653820792359768449, 3: -1.05344954667372501984066689879e1,
         4: -2.00087205822486249909675718444, 5: -1.79589318631187989172765950534e1,
         6: 2.79488845294199600508499808837e1, 7: -2.85899827713502369474065508674,
         8: -8.87285693353062954433549289258, 9: 1.23605671757943030647266201528e1,
         10: 6.43392746015763530355970484046e-1},
    12: {0: 5.42937341165687622380535766363e-2, 5: 4.45031289275240888144113950566,
         6: 1.89151789931450038304281599044, 7: -5.8012039600105847814672114227,
         8: 3.1116436695781989440891606237e-1, 9: -1.52160949662516078556178806805e-1,
         10: 2.01365400804030348374776537501e-1, 11: 4.47106157277725905176885569043e-2},
    13: {0: 5.61675022830479523392909219681e-2, 6: 2.53500210216624811088794765333e-1,
         7: -2.46239037470802489917441475441e-1, 8: -1.24191423263816360469010140626e-1,
         9: 1.5329179827876569731206322685e-1, 10: 8.20105229563468988491666602057e-3,
         11: 7.56789766054569976138603589584e-3, 12: -8.298e-3},
    14: {0: 3.18346481635021405060768473261e-2, 5: 2.83009096723667755288322961402e-2,
         6: 5.35419883074385676223797384372e-2, 7: -5.49237485713909884646569340306e-2,
         10: -1.08347328697249322858509316994e-4, 11: 3.82571090835658412954920192323e-4,
         12: -3.40465008687404560802977114492e-4, 13: 1.41312443674632500278074618366e-1},
    15: {0: -4.28896301583791923408573538692e-1, 5: -4.69762141536116384314449447206,
         6: 7.68342119606259904184240953878, 7: 4.06898981839711007970213554331,
         8: 3.56727187455281109270669543021e-1, 12: -1.39902416515901462129418009734e-3,
         13: 2.9475147891527723389556272149, 14: -9.15095847217987001081870187138},
}.items():
    for _col, _v in _entries.items():
        _A[_row, _col] = _v
_B = _A[12, :12].copy()
_E3 = np.zeros(13)
_E3[:12] = _B
_E3[0] -= 0.244094488188976377952755905512
_E3[8] -= 0.733846688281611857341361741547
_E3[11] -= 0.220588235294117647058823529412e-1
_E5 = np.zeros(13)
_E5[[0, 5, 6, 7, 8, 9, 10, 11]] = [
    0.1312004499419488073250102996e-1, -0.1225156446376204440720569753e+1,
    -0.4957589496572501915214079952, 0.1664377182454986536961530415e+1,
    -0.3503288487499736816886487290, 0.3341791187130174790297318841,
    0.8192320648511571246570742613e-1, -0.2235530786388629525884427845e-1]
_E35 = np.stack([_E5, _E3])
_D = np.zeros((4, 16))
for _k, _entries in enumerate([
    {0: -0.84289382761090128651353491142e+1, 5: 0.56671495351937776962531783590,
     6: -0.30689499459498916912797304727e+1, 7: 0.23846676565120698287728149680e+1,
     8: 0.21170345824450282767155149946e+1, 9: -0.87139158377797299206789907490,
     10: 0.22404374302607882758541771650e+1, 11: 0.63157877876946881815570249290,
     12: -0.88990336451333310820698117400e-1, 13: 0.18148505520854727256656404962e+2,
     14: -0.91946323924783554000451984436e+1, 15: -0.44360363875948939664310572000e+1},
    {0: 0.10427508642579134603413151009e+2, 5: 0.24228349177525818288430175319e+3,
     6: 0.16520045171727028198505394887e+3, 7: -0.37454675472269020279518312152e+3,
     8: -0.22113666853125306036270938578e+2, 9: 0.77334326684722638389603898808e+1,
     10: -0.30674084731089398182061213626e+2, 11: -0.93321305264302278729567221706e+1,
     12: 0.15697238121770843886131091075e+2, 13: -0.31139403219565177677282850411e+2,
     14: -0.93529243588444783865713862664e+1, 15: 0.35816841486394083752465898540e+2},
    {0: 0.19985053242002433820987653617e+2, 5: -0.38703730874935176555105901742e+3,
     6: -0.18917813819516756882830838328e+3, 7: 0.52780815920542364900561016686e+3,
     8: -0.11573902539959630126141871134e+2, 9: 0.68812326946963000169666922661e+1,
     10: -0.10006050966910838403183860980e+1, 11: 0.77771377980534432092869265740,
     12: -0.27782057523535084065932004339e+1, 13: -0.60196695231264120758267380846e+2,
     14: 0.84320405506677161018159903784e+2, 15: 0.11992291136182789328035130030e+2},
    {0: -0.25693933462703749003312586129e+2, 5: -0.15418974869023643374053993627e+3,
     6: -0.23152937917604549567536039109e+3, 7: 0.35763911791061412378285349910e+3,
     8: 0.93405324183624310003907691704e+2, 9: -0.37458323136451633156875139351e+2,
     10: 0.10409964950896230045147246184e+3, 11: 0.29840293426660503123344363579e+2,
     12: -0.43533456590011143754432175058e+2, 13: 0.96324553959188282948394950600e+2,
     14: -0.39177261675615439165231486172e+2, 15: -0.14972683625798562581422125276e+3},
]):
    for _col, _v in _entries.items():
        _D[_k, _col] = _v
del _row, _col, _v, _k, _entries

# step-size control of scipy.integrate.solve_ivp's RK methods (Hairer et al., Sec. II.4)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_EXPONENT = -1.0 / 8.0  # error estimator of order 7


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.einsum("i,i->", x, x) / x.size))


BLAS_BELOW = 4096
"""State size below which the stepper's linear combinations go to BLAS; above, numpy's own
loops, which are as fast there and do not compete for cores with other processes."""


_DENSE_BUFFER_BYTES = 16 << 20


def _dense_eval(pending: list, t_eval: np.ndarray, out: np.ndarray) -> None:
    """Evaluate the buffered dense outputs ``(i, j, t_old, h, F)`` of several steps at their
    samples ``t_eval[i:j]`` at once: ``y = y_old + x(F0 + (1−x)(F1 + x(F2 + …)))``."""
    if not pending:
        return
    i0, j1 = pending[0][0], pending[-1][1]
    step = np.concatenate([np.full(j - i, k) for k, (i, j, _, _, _) in enumerate(pending)])
    t_old = np.array([p[2] for p in pending])[step]
    h = np.array([p[3] for p in pending])[step]
    x = ((t_eval[i0:j1] - t_old) / h)[:, None]
    F = np.stack([p[4] for p in pending])  # (steps, 8, n)
    ye = F[step, 6].copy()
    ye *= x
    for k in range(5, -1, -1):
        ye += F[step, k]
        ye *= x if k % 2 == 0 else 1 - x
    ye += F[step, 7]
    out[i0:j1] = ye


def _einsum_dot(a, b):
    return np.einsum("i,i->", a, b)


def _einsum_vm(a, K, out=None):
    """``a @ K`` for a vector or matrix ``a`` and a wide ``K``, without BLAS."""
    return np.einsum("...i,ij->...j", a, K, out=out)


@dataclass
class Dop853Result:
    """What :func:`dop853` returns."""

    y: np.ndarray
    """(T, n) solution at the requested times."""
    nfev: int
    nsteps: int
    nrejected: int


def dop853(fun, t0: float, y0: np.ndarray, t_eval: np.ndarray, rtol: float, atol: float,
           prepare=None, progress=None, max_step: float = math.inf) -> Dop853Result:
    """Integrate ``y' = fun(t, y)`` from ``t0`` to ``t_eval[-1]`` with DOP853 and return the
    solution at the increasing times ``t_eval`` (within ``[t0, t_eval[-1]]``).

    The error norm, the step-size controller and the initial step are those of
    ``scipy.integrate.solve_ivp(method="DOP853")``, so both take the same steps; samples come
    from the 7th-order dense output of each step that contains them.

    Parameters
    ----------
    prepare : callable(ts) or None
        Called before the stages of each attempted step with the 16 stage times.
    progress : callable(t) or None
        Called with the time reached after each accepted step.

    Raises
    ------
    RuntimeError
        When the step size falls below the resolution of ``t``.
    """
    y = np.array(y0, dtype=float)
    n = y.size
    t_eval = np.asarray(t_eval, dtype=float)
    t_end = float(t_eval[-1])
    t = float(t0)
    out = np.empty((len(t_eval), n))
    nfev = nsteps = nrejected = 0
    i_eval = int(np.searchsorted(t_eval, t, side="left"))
    if i_eval < len(t_eval) and t_eval[i_eval] == t:
        out[i_eval] = y
        i_eval += 1
    f = fun(t, y)
    nfev += 1

    # initial step (Hairer et al., Sec. II.4, as in solve_ivp)
    scale = atol + np.abs(y) * rtol
    d0, d1 = _rms(y / scale), _rms(f / scale)
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    h0 = min(h0, t_end - t)
    f1 = fun(t + h0, y + h0 * f)
    nfev += 1
    d2 = _rms((f1 - f) / scale) / h0
    h1 = max(1e-6, h0 * 1e-3) if d1 <= 1e-15 and d2 <= 1e-15 else (0.01 / max(d1, d2)) ** (1 / 8)
    h_abs = min(100 * h0, h1, t_end - t, max_step)

    small = n < BLAS_BELOW
    combine = np.dot if small else _einsum_vm
    sq = np.dot if small else _einsum_dot
    c_stage = _C.tolist()
    t_list = t_eval.tolist()
    K = np.empty((16, n))
    Ah = np.empty((16, 16))
    rows = [Ah[s, :s] for s in range(16)]
    Ks = [K[:s] for s in range(16)]
    dy = np.empty(n)
    ys = np.empty(n)
    pending, pending_bytes = [], 0
    while t < t_end:
        min_step = 10 * abs(math.nextafter(t, math.inf) - t)
        h_abs = min(h_abs, max_step)
        if h_abs < min_step:
            h_abs = min_step
        rejected = False
        while True:
            if h_abs < min_step:
                raise RuntimeError(f"step size too small at t = {t:.6g}")
            t_new = t + h_abs
            if t_new > t_end:
                t_new = t_end
            h = t_new - t
            h_abs = abs(h)
            ts = [t + c * h for c in c_stage]
            if prepare is not None:
                prepare(np.array(ts))
            np.multiply(_A, h, out=Ah)
            K[0] = f
            for s in range(1, 12):
                combine(rows[s], Ks[s], out=dy)
                np.add(y, dy, out=ys)
                K[s] = fun(ts[s], ys)
            combine(rows[12], Ks[12], out=dy)
            y_new = y + dy
            f_new = fun(t + h, y_new)
            K[12] = f_new
            nfev += 12
            scale = atol + np.maximum(np.abs(y), np.abs(y_new)) * rtol
            err5, err3 = combine(_E35, K[:13]) / scale
            e5, e3 = float(sq(err5, err5)), float(sq(err3, err3))
            if e5 == 0 and e3 == 0:
                err = 0.0
            else:
                err = h_abs * e5 / math.sqrt((e5 + 0.01 * e3) * n)
            if err < 1:
                factor = _MAX_FACTOR if err == 0 else min(_MAX_FACTOR, _SAFETY * err ** _EXPONENT)
                if rejected:
                    factor = min(1.0, factor)
                h_abs *= factor
                break
            h_abs *= max(_MIN_FACTOR, _SAFETY * err ** _EXPONENT)
            rejected = True
            nrejected += 1
        nsteps += 1
        j = bisect.bisect_right(t_list, t_new, i_eval)
        if j > i_eval:
            for s in range(13, 16):
                combine(rows[s], Ks[s], out=dy)
                np.add(y, dy, out=ys)
                K[s] = fun(ts[s], ys)
            nfev += 3
            # the interpolant of this step (Hairer et al., Sec. II.6); evaluated in batches
            F = np.empty((8, n))
            dY = np.subtract(y_new, y, out=F[0])
            np.subtract(h * f, dY, out=F[1])
            np.subtract(2 * dY, h * (f_new + f), out=F[2])
            F[3:7] = h * combine(_D, K)
            F[7] = y
            pending.append((i_eval, j, t, h, F))
            pending_bytes += F.nbytes
            if pending_bytes > _DENSE_BUFFER_BYTES:
                _dense_eval(pending, t_eval, out)
                pending, pending_bytes = [], 0
            i_eval = j
        t, y, f = t_new, y_new, f_new
        if progress is not None:
            progress(t)
    _dense_eval(pending, t_eval, out)
    return Dop853Result(y=out, nfev=nfev, nsteps=nsteps, nrejected=nrejected)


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
