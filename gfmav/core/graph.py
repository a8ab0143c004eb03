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


def follower_laplacian(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """``L_F = diag(A 1) − A + diag(ω_i0)``."""
    adjacency = np.asarray(adjacency, dtype=float)
    return np.diag(adjacency.sum(axis=1)) - adjacency + np.diag(np.asarray(pinning, dtype=float))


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
    same = g[:, None] == g[None, :]
    if np.any(A[same] < 0):
        i, j = (int(v[0]) for v in np.nonzero((A < 0) & same))
        raise DesignError(f"follower {names[i]}: weight from {names[j]} is {A[i, j]:g} < 0 "
                          "(intra-group weights must be >= 0)")
    for i in range(M):
        for other in np.unique(g):
            if other == g[i]:
                continue
            s = A[i, g == other].sum()
            if abs(s) > 1e-9:
                raise DesignError(
                    f"follower {names[i]}: inter-group weights to group {int(other) + 1} sum to "
                    f"{s:g}, not 0 (SPEC §1: needed for the compact error system (9)-(10))")
    # Reachability: a directed path leader -> ... -> i over intra-group edges (j -> i when a_ij > 0).
    for grp in np.unique(g):
        members = np.flatnonzero(g == grp)
        seen = {int(i) for i in members if w0[i] > 0}
        queue = deque(seen)
        while queue:
            j = queue.popleft()
            for i in members:
                if int(i) not in seen and A[i, j] > 0:
                    seen.add(int(i))
                    queue.append(int(i))
        missing = [names[i] for i in members if int(i) not in seen]
        if missing:
            raise DesignError(
                f"follower {missing[0]}: not reachable from the leader of its group "
                f"(no directed path from the leader; Re λ(L_F) > 0 needs one)")
    lam = np.linalg.eigvals(topology.laplacian())
    lam_min = float(lam.real.min())
    if lam_min <= 1e-12:
        raise DesignError(f"L_F has an eigenvalue with Re λ = {lam_min:.3g} <= 0")
    return lam_min
