"""Linear models ``x' = A x + B u``, ``y = C x`` and their exact zero-order-hold stepping."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from gfmav.core.memo import IdentityMemo

__all__ = ["LinearModel", "zoh", "foh", "LinearPropagator", "is_hurwitz", "is_stabilizable",
           "is_detectable", "state_from_output"]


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


def state_from_output(model: LinearModel) -> np.ndarray | None:
    """``P`` with ``x = P [y; y']`` when the output and its rate determine the state
    (``[C; C A]`` of rank ``n``: every position-velocity profile), else None."""
    O = np.vstack([model.C, model.C @ model.A])
    return np.linalg.pinv(O) if np.linalg.matrix_rank(O) == model.n else None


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


def _phis(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``e^z``, ``φ1 = (e^z − 1)/z`` and ``φ2 = (e^z − 1 − z)/z²``, with series near 0."""
    ez = np.exp(z)
    if np.abs(z).min() > 1e-2:
        em1 = ez - 1.0
        return ez, em1 / z, (em1 - z) / (z * z)
    small = np.abs(z) < 1e-2
    zs = np.where(small, 1.0, z)
    em1 = np.expm1(zs)
    p1 = np.where(small, 1 + z / 2 + z * z / 6 + z ** 3 / 24, em1 / zs)
    p2 = np.where(small, 0.5 + z / 6 + z * z / 24 + z ** 3 / 120, (em1 - zs) / (zs * zs))
    return ez, p1, p2


ZOH_MEMO = 64
"""Holds (input matrix, interval) a propagator remembers (:meth:`LinearPropagator.zoh`)."""


class LinearPropagator:
    """``e^{F t}`` and the hold integrals of ``x' = F x + G w`` for any ``t``, fast.

    With ``F = V Λ V⁻¹`` diagonalisable and well conditioned, every quantity is a diagonal
    function of ``Λ t`` (microseconds for the small matrices of a vehicle, exact for any
    measured interval); otherwise it falls back to :func:`scipy.linalg.expm` of the
    augmented matrices (:func:`zoh`, :func:`foh`).
    """

    COND_LIMIT = 1e6

    def __init__(self, F: np.ndarray):
        self.F = np.asarray(F, dtype=float)
        lam, V = np.linalg.eig(self.F)
        self.ok = bool(np.isfinite(lam).all()) and np.linalg.cond(V) < self.COND_LIMIT
        if self.ok:
            self.lam, self.V, self.Vi = lam, V, np.linalg.inv(V)
        self._g: dict[int, tuple] = {}
        self._zoh = IdentityMemo(ZOH_MEMO)
        self._expm = IdentityMemo(ZOH_MEMO)
        self._many = IdentityMemo(ZOH_MEMO)
        self._inputs: dict[int, np.ndarray] = {}

    def _VG(self, G: np.ndarray):
        key = id(G)
        if key not in self._g:
            self._g[key] = (G, self.Vi @ G)
        return self._g[key][1]

    def expm(self, t: float) -> np.ndarray:
        """``e^{F t}`` (remembered by ``t``, read-only: a live loop asks for its period's)."""
        return self._expm.get(self, t, lambda: self._expm_of(t))

    def _expm_of(self, t: float) -> np.ndarray:
        E = sla.expm(self.F * t) if not self.ok else ((self.V * np.exp(self.lam * t)) @ self.Vi).real
        E.flags.writeable = False
        return E

    def zoh(self, G: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(e^{Ft}, ∫_0^t e^{Fs} ds G)``: as :func:`zoh` ``(F, G, t)``."""
        # a live loop asks for the same few intervals every tick (its period, as its clock
        # rounds it): remembered, read-only, exactly as computed
        return self._zoh.get(G, t, lambda: self._zoh_of(G, t))

    def _zoh_of(self, G: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        if not self.ok:
            Ad, Bd = zoh(self.F, G, t)
        else:
            ez, p1, _ = _phis(self.lam * t)
            Ad, Bd = ((self.V * ez) @ self.Vi).real, ((self.V * (t * p1)) @ self._VG(G)).real
        Ad.flags.writeable = Bd.flags.writeable = False
        return Ad, Bd

    def foh(self, G: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :func:`foh` ``(F, G, t)``: ``x1 = Fd x0 + G0 w0 + G1 w1``."""
        if not self.ok:
            return foh(self.F, G, t)
        ez, p1, p2 = _phis(self.lam * t)
        VG = self._VG(G)
        # w(s) = w0 + (w1 − w0) s/t: G1 = ∫_0^t e^{F(t−s)} (s/t) ds G = t φ2(Ft) G
        g1 = (self.V * (t * p2)) @ VG
        return ((self.V * ez) @ self.Vi).real, ((self.V * (t * (p1 - p2))) @ VG).real, g1.real

    # ---- the same for a stack of intervals ``ts`` (one row per interval), for the
    # ---- followers a process steps together (:func:`gfmav.core.sampled.tick_many`)
    def _rows(self, w: np.ndarray, right: np.ndarray) -> np.ndarray:
        """``Re(V diag(w_k) right)`` for each row ``w_k`` of ``w``: a ``(k, n, ·)`` stack."""
        return ((self.V[None] * w[:, None, :]) @ right).real

    def expm_apply(self, ts, X: np.ndarray) -> np.ndarray:
        """``e^{F t_k} x_k`` for the rows ``x_k`` of ``X`` (``(k, n)``)."""
        ts = np.asarray(ts, float)
        if not self.ok:
            return np.array([self.expm(t) @ x for t, x in zip(ts, X, strict=True)]).reshape(X.shape)
        Z = (X @ self.Vi.T) * np.exp(np.outer(ts, self.lam))
        return (Z @ self.V.T).real

    def _remembered(self, kind: str, Gs: tuple, ts, compute):
        """A stack for the intervals ``ts``, remembered by their exact values (read-only):
        on a clock that ticks at its period (lockstep, the offline twin) every tick asks for
        the same stacks. The input matrices (a vehicle's, held for the run) are held here too,
        so that their ids stay theirs."""
        ts = np.asarray(ts, float)
        for G in Gs:
            self._inputs.setdefault(id(G), G)
        tag = (kind, *(id(G) for G in Gs), ts.tobytes())

        def made():
            out = compute(ts)
            for a in out:
                a.flags.writeable = False
            return out
        return self._many.get(self, tag, made)

    def zoh_many(self, G: np.ndarray, ts) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`zoh` for each ``t`` of ``ts``, stacked."""
        return self._remembered("zoh", (G,), ts, lambda ts: self._zoh_many(G, ts))

    def _zoh_many(self, G: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self.ok:
            return tuple(np.array(a) for a in zip(*(self.zoh(G, t) for t in ts), strict=True))
        ez, p1, _ = _phis(np.outer(ts, self.lam))
        return self._rows(ez, self.Vi), self._rows(ts[:, None] * p1, self._VG(G))

    def foh_many(self, G: np.ndarray, ts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`foh` for each ``t`` of ``ts``, stacked."""
        return self._remembered("foh", (G,), ts, lambda ts: self._foh_many(G, ts))

    def _foh_many(self, G: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.ok:
            return tuple(np.array(a) for a in zip(*(self.foh(G, t) for t in ts), strict=True))
        ez, p1, p2 = _phis(np.outer(ts, self.lam))
        VG, tt = self._VG(G), ts[:, None]
        return self._rows(ez, self.Vi), self._rows(tt * (p1 - p2), VG), self._rows(tt * p2, VG)

    def holds_many(self, Gu: np.ndarray, Gy: np.ndarray, ts):
        """:meth:`holds` for each ``t`` of ``ts``, stacked."""
        return self._remembered("holds", (Gu, Gy), ts, lambda ts: self._holds_many(Gu, Gy, ts))

    def _holds_many(self, Gu: np.ndarray, Gy: np.ndarray, ts: np.ndarray):
        if not self.ok:
            return tuple(np.array(a) for a in zip(*(self.holds(Gu, Gy, t) for t in ts), strict=True))
        ez, p1, p2 = _phis(np.outer(ts, self.lam))
        VGy, tt = self._VG(Gy), ts[:, None]
        return (self._rows(ez, self.Vi), self._rows(tt * p1, self._VG(Gu)),
                self._rows(tt * (p1 - p2), VGy), self._rows(tt * p2, VGy))

    def holds(self, Gu: np.ndarray, Gy: np.ndarray, t: float):
        """One step of ``x' = F x + Gu u + Gy y`` with ``u`` held and ``y`` linear:
        ``(Fd, Bu, Y0, Y1)`` with ``x1 = Fd x0 + Bu u + Y0 y0 + Y1 y1``."""
        if not self.ok:
            Fd, Bu = zoh(self.F, Gu, t)
            _, Y0, Y1 = foh(self.F, Gy, t)
            return Fd, Bu, Y0, Y1
        ez, p1, p2 = _phis(self.lam * t)
        VGy = self._VG(Gy)
        return (((self.V * ez) @ self.Vi).real, ((self.V * (t * p1)) @ self._VG(Gu)).real,
                ((self.V * (t * (p1 - p2))) @ VGy).real, ((self.V * (t * p2)) @ VGy).real)
