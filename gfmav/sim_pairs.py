"""The safety pairs that can carry a force, kept exact with a skin (:class:`_PairList`, a
Verlet list): with many safety pairs :class:`gfmav.sim.ClosedLoop` evaluates only those.

Imports numpy, scipy and :mod:`gfmav.core.potential`, nothing of the closed loop:
:mod:`gfmav.sim` imports it.
"""

from __future__ import annotations

import numpy as np

from gfmav.core.potential import pair_forces

TREE_PAIRS_MIN = 200_000
"""From this many safety pairs on (``group`` or ``all`` pairs), the pair list is rebuilt by
neighbour search (a k-d tree) instead of from every pair's distance."""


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
