"""Linear models ``x' = A x + B u``, ``y = C x`` and their exact zero-order-hold stepping."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

__all__ = ["LinearModel", "zoh", "zoh_affine", "is_hurwitz", "is_stabilizable", "is_detectable"]


def _as_matrix(name: str, value, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    a = np.array(value, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a matrix, got shape {a.shape}")
    if rows is not None and a.shape[0] != rows:
        raise ValueError(f"{name} must have {rows} rows, got shape {a.shape}")
    if cols is not None and a.shape[1] != cols:
        raise ValueError(f"{name} must have {cols} columns, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has a non-finite entry")
    return a


@dataclass(frozen=True, eq=False)
class LinearModel:
    """A continuous-time linear system ``x' = A x + B u``, ``y = C x`` (Eq. 1).

    Parameters
    ----------
    A : (n, n) array
    B : (n, m) array
    C : (p, n) array
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    def __post_init__(self):
        A = _as_matrix("A", self.A)
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", _as_matrix("B", self.B, rows=n))
        object.__setattr__(self, "C", _as_matrix("C", self.C, cols=n))

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.B.shape[1]

    @property
    def p(self) -> int:
        """Output dimension."""
        return self.C.shape[0]

    def output_rate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``y' = C A x + C B u``: the output's exact time derivative (velocity of a position output)."""
        return self.C @ (self.A @ x + self.B @ u)


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation.

    Returns ``(Ad, Bd)`` with ``x[k+1] = Ad x[k] + Bd u[k]`` for ``u`` held over ``dt``,
    from one matrix exponential of the augmented matrix ``[[A, B], [0, 0]] dt``.
    """
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    e = sla.expm(aug * float(dt))
    return e[:n, :n], e[:n, n:]


def zoh_affine(A: np.ndarray, B: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One exact step of ``x' = A x + B u`` with ``u`` held constant over ``dt``."""
    Ad, Bd = zoh(A, B, dt)
    return Ad @ x + Bd @ u


def is_hurwitz(A: np.ndarray, margin: float = 0.0) -> bool:
    """True when every eigenvalue of ``A`` has real part ``< -margin``."""
    return bool(np.all(np.linalg.eigvals(A).real < -margin))


def is_stabilizable(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> bool:
    """PBH test: ``rank [A - λI, B] = n`` for every eigenvalue with ``Re λ >= 0``."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real >= -tol:
            mat = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.matrix_rank(mat, tol=1e-8 * max(1.0, np.abs(mat).max())) < n:
                return False
    return True


def is_detectable(C: np.ndarray, A: np.ndarray, tol: float = 1e-9) -> bool:
    """``(C, A)`` detectable, i.e. ``(Aᵀ, Cᵀ)`` stabilizable."""
    return is_stabilizable(A.T, C.T, tol)


def foh(F: np.ndarray, G: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact first-order-hold discretisation of ``x' = F x + G w`` with ``w`` linear in time
    between ``w0`` (at the start of the step) and ``w1`` (at its end).

    Returns ``(Fd, G0, G1)`` with ``x[k+1] = Fd x[k] + G0 w0 + G1 w1``, from one matrix
    exponential of ``[[F dt, G dt, 0], [0, 0, I], [0, 0, 0]]``.
    """
    n, k = G.shape
    aug = np.zeros((n + 2 * k, n + 2 * k))
    aug[:n, :n] = F * dt
    aug[:n, n:n + k] = G * dt
    aug[n:n + k, n + k:] = np.eye(k)
    e = sla.expm(aug)
    Fd, Ga, Gb = e[:n, :n], e[:n, n:n + k], e[:n, n + k:]
    return Fd, Ga - Gb, Gb
