"""Communication topology → ``L_F`` (Section 2.1), reachability and the eigenvalue bound of Step 4."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from gfmav.errors import DesignError

__all__ = ["Topology", "follower_laplacian", "check_topology"]


@dataclass(frozen=True, eq=False)
class Topology:
    """Weights among followers and from leaders.

    Parameters
    ----------
    adjacency : (M, M) array
        ``a_ij >= 0``: follower ``i`` receives ``ŷ_j`` from follower ``j`` with weight ``a_ij``.
        Inter-group entries may be negative only as part of a zero-sum row block (SPEC §1).
    pinning : (M,) array
        ``ω_i0 >= 0``: follower ``i`` receives its own leader's output with this weight.
    group : (M,) int array
        Group index (0-based) of every follower.
    """

    adjacency: np.ndarray
    pinning: np.ndarray
    group: np.ndarray

    @property
    def size(self) -> int:
        return self.adjacency.shape[0]

    def laplacian(self) -> np.ndarray:
        """``L_F = D − A + diag(ω_i0)`` (Section 2.1)."""
        return follower_laplacian(self.adjacency, self.pinning)


def _min_real_eigenvalue(L: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> float:
    """``min Re λ(L)`` from the diagonal blocks of its block-triangular form.

    Ordered by the strongly connected components of its nonzero pattern, ``L`` is block
    triangular, so its eigenvalues are those of the components' blocks: a mission of many
    groups costs the eigenvalues of many small matrices instead of one large one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    M = L.shape[0]
    if M <= 64:
        return float(np.linalg.eigvals(L).real.min())
    pattern = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(M, M))
    n, label = connected_components(pattern, directed=True, connection="strong")
    order = np.argsort(label, kind="stable")
    bounds = np.searchsorted(label[order], np.arange(n + 1))
    return float(min(np.linalg.eigvals(L[np.ix_(idx, idx)]).real.min()
                     for idx in (order[bounds[k]:bounds[k + 1]] for k in range(n))))


def follower_laplacian(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """``L_F = diag(A 1) − A + diag(ω_i0)``."""
    adjacency = np.asarray(adjacency, dtype=float)
    L = -adjacency
    L[np.diag_indices_from(L)] += adjacency.sum(axis=1) + np.asarray(pinning, dtype=float)
    return L


def check_topology(topology: Topology, names: list[str]) -> float:
    """Validate SPEC §1's conditions and return ``min Re λ(L_F)``.

    Raises
    ------
    DesignError
        An intra-group weight is negative; a follower's inter-group weights do not sum to zero
        for some other group (the compact error system (9)-(10) would not hold); a follower is not
        reachable from its group's leader; or ``L_F`` has an eigenvalue with ``Re λ <= 0``.
    """
    A, w0, g = topology.adjacency, topology.pinning, topology.group
    M = topology.size
    if np.any(w0 < 0):
        i = int(np.flatnonzero(w0 < 0)[0])
        raise DesignError(f"follower {names[i]}: pinning weight {w0[i]:g} < 0")
    G = int(g.max()) + 1 if M else 0
    # every weight with its (receiver, sender); a dense M x M mask would cost M^2 booleans
    rows, cols = np.nonzero(A)
    vals = A[rows, cols]
    intra = g[rows] == g[cols]
    bad = np.flatnonzero(intra & (vals < 0))
    if bad.size:
        i, j = int(rows[bad[0]]), int(cols[bad[0]])
        raise DesignError(f"follower {names[i]}: weight from {names[j]} is {A[i, j]:g} < 0 "
                          "(intra-group weights must be >= 0)")
    # each follower's summed weight per group of senders (M, G)
    S = np.zeros((M, G))
    np.add.at(S, (rows, g[cols]), vals)
    S[np.arange(M), g] = 0.0
    off = np.argwhere(np.abs(S) > 1e-9)
    if off.size:
        i, other = (int(v) for v in off[0])
        raise DesignError(
            f"follower {names[i]}: inter-group weights to group {other + 1} sum to "
            f"{S[i, other]:g}, not 0 (SPEC §1: needed for the compact error system (9)-(10))")
    # Reachability: a directed path leader -> ... -> i over intra-group edges (j -> i when
    # a_ij > 0), searched from every pinned follower at once.
    keep = intra & (vals > 0)
    senders = [[] for _ in range(M)]
    for i, j in zip(rows[keep].tolist(), cols[keep].tolist(), strict=True):
        senders[j].append(i)
    seen = w0 > 0
    queue = deque(np.flatnonzero(seen).tolist())
    while queue:
        j = queue.popleft()
        for i in senders[j]:
            if not seen[i]:
                seen[i] = True
                queue.append(i)
    if not seen.all():
        i = int(np.flatnonzero(~seen)[0])
        raise DesignError(
            f"follower {names[i]}: not reachable from the leader of its group "
            f"(no directed path from the leader; Re λ(L_F) > 0 needs one)")
    lam_min = _min_real_eigenvalue(topology.laplacian(), rows, cols)
    if lam_min <= 1e-12:
        raise DesignError(f"L_F has an eigenvalue with Re λ = {lam_min:.3g} <= 0")
    return lam_min
