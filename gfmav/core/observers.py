"""The state observer and the distributed leader observer of law (5)/(21).

Continuous rates serve the offline simulator; exact zero-order-hold steps over a measured
``dt`` serve the live runtime. Both are built from the same matrices.
"""

from __future__ import annotations

import numpy as np

from gfmav.core.dynamics import zoh

__all__ = [
    "state_observer_rate", "leader_observer_rate", "innovation", "StateObserver", "LeaderObserver",
]


def state_observer_rate(A, B, C, L0, xhat, u, y):
    """``x̂' = A x̂ + B u + L0 (C x̂ − y)``. Works on one follower or on a :class:`Stack`."""
    return A @ xhat + B @ u + L0 @ (C @ xhat - y)


def innovation(yhat: np.ndarray, L_F, pinning: np.ndarray, y0: np.ndarray) -> np.ndarray:
    """``Σ_j a_ij (ŷ_i − ŷ_j) + ω_i0 (ŷ_i − y_0g)`` for all followers, ``= L_F ŷ − ω ∘ y_0``.

    Parameters
    ----------
    yhat : (M, p) array
        ``ŷ_i = C0 η̂_i``.
    L_F : (M, M) array or sparse matrix
    pinning : (M,) array
        ``ω_i0``.
    y0 : (M, p) array
        The output of each follower's own leader.
    """
    return L_F @ yhat - pinning[:, None] * y0


def leader_observer_rate(A0, K0, mu: float, eta: np.ndarray, innov: np.ndarray) -> np.ndarray:
    """``η̂' = A0 η̂ − μ K0 (innovation)`` for rows of ``eta`` (M, n0) and ``innov`` (M, p)."""
    return eta @ A0.T - mu * innov @ K0.T


class StateObserver:
    """Exact discrete state observer of one follower, ``u`` and ``y`` held over each step:
    ``x̂' = (A + L0 C) x̂ + B u − L0 y``."""

    def __init__(self, A, B, C, L0):
        self.F = A + L0 @ C
        self.G = np.hstack([B, -L0])
        self.m = B.shape[1]
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def step(self, xhat, u, y, dt: float) -> np.ndarray:
        key = round(float(dt), 6)
        if key not in self._cache:
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = zoh(self.F, self.G, key)
        Fd, Gd = self._cache[key]
        return Fd @ xhat + Gd @ np.concatenate([u, y])


class LeaderObserver:
    """Exact discrete leader observer of one follower, neighbour data held over each step.

    With ``d = Σ_{j present} a_ij + ω_i0`` (only neighbours whose data is fresh count) and
    ``s = Σ_j a_ij ŷ_j + ω_i0 y_0``: ``η̂' = (A0 − μ d K0 C0) η̂ + μ K0 s``.
    """

    def __init__(self, A0, C0, K0, mu: float):
        self.A0, self.C0, self.K0, self.mu = A0, C0, K0, float(mu)
        self._cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}

    def step(self, eta, degree: float, weighted_sum, dt: float) -> np.ndarray:
        key = (round(float(degree), 9), round(float(dt), 6))
        if key not in self._cache:
            if len(self._cache) > 256:
                self._cache.clear()
            F = self.A0 - self.mu * key[0] * self.K0 @ self.C0
            self._cache[key] = zoh(F, self.mu * self.K0, key[1])
        Fd, Gd = self._cache[key]
        return Fd @ eta + Gd @ weighted_sum
