"""The control law (5)/(21) and the bounds a real vehicle imposes on it."""

from __future__ import annotations

import numpy as np

__all__ = ["control", "compensation", "bound_norm", "bound_box"]


def compensation(R, A0, h: np.ndarray, hdot: np.ndarray) -> np.ndarray:
    """``r_i = −B̄_i X_i (A0 h_i − h_i')`` (Eq. 7); ``R`` is ``−B̄ X`` (one follower or stacked),
    ``h``, ``hdot`` are ``(M, n0)`` (or ``(n0,)`` for one follower)."""
    d = h @ A0.T - hdot
    return R @ d.reshape(-1)


def control(K1, K2, K3Ct, xhat, eta_plus_h, r, F=None):
    """``u = K1 x̂ + K2 (η̂ + h) + r − K3 Cᵀ F`` (Eq. 21); ``F=None`` gives law (5).

    All arguments may be one follower's or a stack's (flattened over followers).
    """
    u = K1 @ xhat + K2 @ eta_plus_h + r
    if F is not None:
        u = u - K3Ct @ F
    return u


def bound_norm(u: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    """Scale ``u`` down to Euclidean norm ``limit`` (keeps its direction). Returns ``(u, clipped)``."""
    n = float(np.linalg.norm(u))
    if not np.isfinite(n):
        return np.zeros_like(u), True
    if n > limit:
        return u * (limit / n), True
    return u, False


def bound_box(u: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    """Clip each component of ``u`` to ``[-limit, limit]``. Returns ``(u, clipped)``."""
    if not np.all(np.isfinite(u)):
        return np.zeros_like(u), True
    c = np.clip(u, -limit, limit)
    return c, bool(np.any(c != u))
