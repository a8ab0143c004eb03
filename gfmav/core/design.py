"""Algorithm 1 of the paper, and Theorem 3's safety gain.

Every failure raises :class:`~gfmav.errors.DesignError` with one line that names the follower
and the equation it violates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from gfmav.core.dynamics import LinearModel, is_detectable, is_hurwitz, is_stabilizable
from gfmav.core.formation import Formation
from gfmav.core.graph import Topology, check_topology
from gfmav.errors import DesignError

__all__ = [
    "FollowerSpec", "Problem", "FollowerGains", "Design", "design",
    "solve_regulator", "disturbance_model", "measures_velocity", "measurement_matrix",
    "left_inverse", "left_null", "lqr", "observer_gain", "feasibility",
    "REGULATOR_TOL", "FEASIBILITY_TOL",
]

REGULATOR_TOL = 1e-8
"""Largest residual of Eq. (4), relative to the size of the matrices, counted as exact."""
FEASIBILITY_TOL = 1e-8
"""Largest residual of Eq. (6), relative to ``max ‖X (A0 h − h')‖`` over the horizon."""


@dataclass(frozen=True, eq=False)
class FollowerSpec:
    """What Algorithm 1 needs of one follower."""

    id: str
    model: LinearModel
    formation: Formation
    K1: np.ndarray | None = None
    L0: np.ndarray | None = None
    lqr_Q: np.ndarray | None = None
    lqr_R: np.ndarray | None = None
    disturbance: bool = False
    """Estimate a constant input disturbance ``d`` in the own-state observer and cancel it
    (``x' = A x + B (u + d)``: a gain error, drag, wind; :func:`disturbance_model`)."""


@dataclass(frozen=True, eq=False)
class Problem:
    """The whole mission as Algorithm 1 sees it."""

    A0: np.ndarray
    C0: np.ndarray
    followers: list[FollowerSpec]
    topology: Topology
    horizon_s: float
    Q: np.ndarray | None = None
    mu: float | None = None
    leaders: list[FollowerSpec] = field(default_factory=list)
    """The leaders' own vehicles (zero formation): checked as :func:`design_tracker` would
    design them, so a leader that cannot track its reference fails here, not in flight."""


@dataclass(frozen=True, eq=False)
class FollowerGains:
    """Algorithm 1's result for one follower (the paper's names)."""

    id: str
    model: LinearModel
    X: np.ndarray
    U: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    K3: np.ndarray
    L0: np.ndarray
    M: np.ndarray
    B_bar: np.ndarray
    B_hat: np.ndarray
    regulator_residual: float
    feasibility_residual: float
    feasibility_time_s: float
    K1_designed: bool = False
    L0_designed: bool = False
    disturbance: bool = False
    """The own-state observer also estimates a constant input disturbance: its model is
    :attr:`observer_model`, ``L0`` its gain, and the law feeds back :attr:`K1_observer`."""

    @property
    def observer_model(self) -> LinearModel:
        """The model the own-state observer runs: the vehicle's, or with
        :attr:`disturbance` the vehicle's with a constant input disturbance appended."""
        return disturbance_model(self.model) if self.disturbance else self.model

    @property
    def K1_observer(self) -> np.ndarray:
        """The law's feedback of the observer's state: ``K1``, or ``[K1, −I]`` with
        :attr:`disturbance` (``u = K1 x̂ − d̂ + …`` cancels the estimated disturbance)."""
        if not self.disturbance:
            return self.K1
        return np.hstack([self.K1, -np.eye(self.model.m)])

    @property
    def R(self) -> np.ndarray:
        """``−B̄ X``: ``r_i = R (A0 h_i − h_i')`` (Eq. 7)."""
        return -self.B_bar @ self.X


@dataclass(frozen=True, eq=False)
class Design:
    """Algorithm 1's result for the mission."""

    A0: np.ndarray
    C0: np.ndarray
    Q: np.ndarray
    lambda_min: float
    mu: float
    P0: np.ndarray
    K0: np.ndarray
    followers: list[FollowerGains]
    topology: Topology
    L_F: np.ndarray = field(repr=False)

    def index(self, follower_id: str) -> int:
        for k, f in enumerate(self.followers):
            if f.id == follower_id:
                return k
        raise KeyError(follower_id)


def measures_velocity(model: LinearModel) -> bool:
    """Whether the output's rate ``y' = C A x`` is a measurement of the state alone
    (``C B = 0``: every velocity, acceleration and attitude profile), so that an observer can
    use the velocity every autopilot reports beside the position."""
    scale = max(1.0, float(np.abs(model.B).max()))
    return bool(np.abs(model.C @ model.B).max() <= 1e-12 * scale)


def disturbance_model(model: LinearModel) -> LinearModel:
    """``x' = A x + B (u + d)``, ``d' = 0`` as one model of the state ``[x; d]``, measured
    by ``[y; y'] = [C x; C A x]`` (position and velocity) where :func:`measures_velocity`,
    else by ``y = C x``.

    Its observer estimates the constant ``d``; the law ``u = K1 x̂ − d̂ + K2 (η̂ + h) + r − …``
    cancels it. The estimation error ``[x̂ − x; d̂ − d]`` obeys ``A_a + L C_a`` alone and the
    loop of ``x`` is law (21)'s with an exponentially vanishing input error, so Algorithm 1's
    ``X``, ``U``, ``K1``, ``K2`` and ``K3`` stand unchanged (``docs/mathematics.md``).
    """
    A, B, C = model.A, model.B, model.C
    n, m = model.n, model.m
    Aa = np.block([[A, B], [np.zeros((m, n)), np.zeros((m, m))]])
    Ba = np.vstack([B, np.zeros((m, m))])
    Cm = np.vstack([C, C @ A]) if measures_velocity(model) else C
    Ca = np.hstack([Cm, np.zeros((Cm.shape[0], m))])
    return LinearModel(Aa, Ba, Ca)


def measurement_matrix(gains: FollowerGains) -> np.ndarray:
    """What the own-state observer measures of the vehicle's state: ``C``, or ``[C; C A]``
    (position and velocity) with a disturbance estimate (:func:`disturbance_model`)."""
    return gains.observer_model.C[:, :gains.model.n]


def solve_regulator(model: LinearModel, A0: np.ndarray, C0: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """Solve the regulator equations (4) ``X A0 = A X + B U``, ``0 = C X − C0`` exactly.

    Vectorised with Kronecker products and solved in the least-squares sense; the returned
    residual is the norm of both equations at the solution, relative to the data's size.
    """
    A, B, C = model.A, model.B, model.C
    n, m, n0 = model.n, model.m, A0.shape[0]
    p = C.shape[0]
    In, In0 = np.eye(n), np.eye(n0)
    # vec(X A0) = (A0ᵀ ⊗ I) vec X ; vec(A X) = (I ⊗ A) vec X ; vec(B U) = (I ⊗ B) vec U
    top = np.hstack([np.kron(A0.T, In) - np.kron(In0, A), -np.kron(In0, B)])
    bottom = np.hstack([np.kron(In0, C), np.zeros((p * n0, m * n0))])
    lhs = np.vstack([top, bottom])
    rhs = np.concatenate([np.zeros(n * n0), C0.reshape(-1, order="F")])
    sol, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    X = sol[: n * n0].reshape((n, n0), order="F")
    U = sol[n * n0:].reshape((m, n0), order="F")
    scale = max(1.0, np.abs(lhs).max(), np.abs(C0).max())
    res = max(np.abs(X @ A0 - A @ X - B @ U).max(), np.abs(C @ X - C0).max()) / scale
    return X, U, float(res)


def left_inverse(B: np.ndarray) -> np.ndarray:
    """``B̄`` with ``B̄ B = I`` (Moore-Penrose)."""
    return np.linalg.pinv(B)


def left_null(B: np.ndarray) -> np.ndarray:
    """``B̂`` whose rows span the left null space of ``B`` (``B̂ B = 0``)."""
    return sla.null_space(B.T).T


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray | None = None, R: np.ndarray | None = None
        ) -> np.ndarray:
    """State feedback ``K = −R⁻¹ Bᵀ P`` of the LQR problem, so that ``A + B K`` is Hurwitz."""
    n, m = B.shape
    Q = np.eye(n) if Q is None else Q
    R = np.eye(m) if R is None else R
    P = sla.solve_continuous_are(A, B, Q, R)
    return -np.linalg.solve(R, B.T @ P)


def observer_gain(A: np.ndarray, C: np.ndarray, Q: np.ndarray | None = None) -> np.ndarray:
    """``L0 = −P Cᵀ`` from the dual (Kalman-filter) Riccati equation, so that ``A + L0 C`` is
    Hurwitz (unit process and measurement noise by default)."""
    n, p = A.shape[0], C.shape[0]
    Q = np.eye(n) if Q is None else Q
    P = sla.solve_continuous_are(A.T, C.T, Q, np.eye(p))
    return -P @ C.T


def feasibility(B_hat: np.ndarray, X: np.ndarray, A0: np.ndarray, formation: Formation,
                horizon_s: float, samples: int = 4001) -> tuple[float, float]:
    """Worst residual of Eq. (6), ``‖B̂ X (A0 h − h')‖``, on a dense grid over the horizon.

    Returns ``(residual, time)``: the residual relative to ``max ‖X (A0 h − h')‖`` (or
    absolute when that is below 1), and the time where it is largest; ``(nan, time)`` with
    the first time where ``h`` or ``h'`` is not finite.
    """
    ts = np.linspace(0.0, horizon_s, samples)
    with np.errstate(all="ignore"):  # a formation that is not finite is reported, not warned about
        H = np.asarray(formation.h(ts), dtype=float).reshape(A0.shape[0], -1)
        Hd = np.asarray(formation.hdot(ts), dtype=float).reshape(A0.shape[0], -1)
        D = X @ (A0 @ H - Hd)  # (n, T): every sample at once
    bad = ~(np.isfinite(H).all(axis=0) & np.isfinite(Hd).all(axis=0) & np.isfinite(D).all(axis=0))
    if bad.any():
        return math.nan, float(ts[np.flatnonzero(bad)[0]])
    if B_hat.shape[0] == 0:
        return 0.0, 0.0
    R = np.abs(B_hat @ D).max(axis=0)
    k = int(np.argmax(R))
    scale = max(1.0, float(np.abs(D).max()))
    return float(R[k]) / scale, float(ts[k])


def _check_weight(who: str, name: str, W: np.ndarray | None, size: int, definite: bool) -> None:
    """An LQR weight is symmetric positive semidefinite (``lqr_Q``) or definite (``lqr_R``),
    checked before SciPy's Riccati solver sees it."""
    if W is None:
        return
    W = np.asarray(W, dtype=float)
    kind = "definite" if definite else "semidefinite"
    if W.shape != (size, size) or not np.all(np.isfinite(W)):
        raise DesignError(f"{who}: {name} must be a finite {size}x{size} matrix, got shape {W.shape}")
    scale = max(1.0, float(np.abs(W).max()))
    if np.abs(W - W.T).max() > 1e-9 * scale:
        raise DesignError(f"{who}: {name} must be symmetric positive {kind} (LQR weight)")
    ev = float(np.linalg.eigvalsh(W).min())
    if (definite and not ev > 1e-12 * scale) or not ev >= -1e-9 * scale:
        raise DesignError(f"{who}: {name} must be symmetric positive {kind} (LQR weight), "
                          f"smallest eigenvalue {ev:.3g}")


def _design_follower(f: FollowerSpec, A0, C0, horizon_s, role: str = "follower") -> FollowerGains:
    A, B, C = f.model.A, f.model.B, f.model.C
    who = f"{role} {f.id}"
    if C.shape[0] != C0.shape[0]:
        raise DesignError(f"{who}: output size p = {C.shape[0]} differs from the leaders' "
                          f"{C0.shape[0]} (Eq. 3 compares y_i with y_0)")
    if np.linalg.matrix_rank(B) < f.model.m:
        raise DesignError(f"{who}: rank B = {np.linalg.matrix_rank(B)} < m = {f.model.m} (Eq. 1)")
    if not is_stabilizable(A, B):
        raise DesignError(f"{who}: (A, B) is not stabilizable (Eq. 1)")
    if not is_detectable(C, A):
        raise DesignError(f"{who}: (C, A) is not detectable (Eq. 1)")
    if f.formation.n0 != A0.shape[0]:
        raise DesignError(f"{who}: formation has {f.formation.n0} components, the leader state has "
                          f"{A0.shape[0]}")
    X, U, res = solve_regulator(f.model, A0, C0)
    if res > REGULATOR_TOL:
        raise DesignError(f"{who}: the regulator equations (4) have no exact solution "
                          f"(Assumption 1 fails; residual {res:.3g})")
    B_bar, B_hat = left_inverse(B), left_null(B)
    feas, feas_t = feasibility(B_hat, X, A0, f.formation, horizon_s)
    if not math.isfinite(feas):  # NaN > tol is false: say it
        raise DesignError(f"{who}: formation h or h' is not finite at t = {feas_t:.3f} s (Eq. 6)")
    if feas > FEASIBILITY_TOL:
        raise DesignError(f"{who}: formation infeasible, Eq. (6) residual {feas:.3g} at t = {feas_t:.3f} s")
    K1, k1_designed = f.K1, False
    if K1 is None:
        _check_weight(who, "lqr_Q", f.lqr_Q, f.model.n, definite=False)
        _check_weight(who, "lqr_R", f.lqr_R, f.model.m, definite=True)
        try:
            K1, k1_designed = lqr(A, B, f.lqr_Q, f.lqr_R), True
        except (np.linalg.LinAlgError, ValueError) as e:
            raise DesignError(f"{who}: the LQR Riccati equation has no stabilizing solution for "
                              f"lqr_Q, lqr_R (Step 5): {e}") from None
    elif K1.shape != (f.model.m, f.model.n):
        raise DesignError(f"{who}: K1 must be {f.model.m}x{f.model.n}, got {K1.shape}")
    if not is_hurwitz(A + B @ K1):
        ev = np.linalg.eigvals(A + B @ K1).real.max()
        raise DesignError(f"{who}: A + B K1 is not Hurwitz (largest Re λ = {ev:.4g}; Step 5)")
    obs, name = f.model, "A + L0 C"
    if f.disturbance:
        obs, name = disturbance_model(f.model), "A_d + L0 C_d (with the disturbance state)"
        if not is_detectable(obs.C, obs.A):
            raise DesignError(f"{who}: disturbance = \"input\" needs rank [A B; C 0] = n + m "
                              "(a zero of the model at s = 0 hides a constant input disturbance)")
    L0, l0_designed = f.L0, False
    if L0 is None:
        L0, l0_designed = observer_gain(obs.A, obs.C), True
    elif L0.shape != (obs.n, obs.C.shape[0]):
        raise DesignError(f"{who}: L0 must be {obs.n}x{obs.C.shape[0]}, got {L0.shape}"
                          + (" (the state and the input disturbance, from the position and the "
                             "velocity)" if f.disturbance else ""))
    if not is_hurwitz(obs.A + L0 @ obs.C):
        ev = np.linalg.eigvals(obs.A + L0 @ obs.C).real.max()
        raise DesignError(f"{who}: {name} is not Hurwitz (largest Re λ = {ev:.4g}; Step 5)")
    K2 = U - K1 @ X
    Acl = A + B @ K1
    M = sla.solve_continuous_lyapunov(Acl.T, -2.0 * np.eye(f.model.n))  # Eq. (22)
    K3 = -B_bar @ np.linalg.solve(M, Acl.T)  # Theorem 3, sign as the formula (SPEC §3.2)
    return FollowerGains(
        id=f.id, model=f.model, X=X, U=U, K1=K1, K2=K2, K3=K3, L0=L0, M=M, B_bar=B_bar,
        B_hat=B_hat, regulator_residual=res, feasibility_residual=feas, feasibility_time_s=feas_t,
        K1_designed=k1_designed, L0_designed=l0_designed, disturbance=f.disturbance,
    )


def design(problem: Problem) -> Design:
    """Run Algorithm 1 (Steps 1-5) and Theorem 3 on a mission.

    Raises
    ------
    DesignError
        Naming the follower and the equation: Eq. (1) conditions, Assumption 1 (Eq. 4),
        Eq. (6) (or a formation that is not finite), Step 4's bound on ``μ``, the Riccati
        equation (8), Step 5's Hurwitz conditions and LQR weights, or the topology conditions of
        SPEC §1; for :attr:`Problem.leaders`, naming the leader.
    """
    A0, C0 = np.asarray(problem.A0, float), np.asarray(problem.C0, float)
    n0 = A0.shape[0]
    names = [f.id for f in problem.followers]
    lam_min = check_topology(problem.topology, names)
    mu_bound = 1.0 / (2.0 * lam_min)
    if problem.mu is None:
        mu = mu_bound
    else:
        mu = float(problem.mu)
        if mu < mu_bound * (1 - 1e-12):
            raise DesignError(f"mu = {mu:g} is below the bound 1/(2 min Re λ(L_F)) = {mu_bound:.6g} "
                              "(Step 4, SPEC §3.1)")
    Q = np.eye(n0) if problem.Q is None else np.asarray(problem.Q, float)
    if not np.allclose(Q, Q.T) or np.linalg.eigvalsh((Q + Q.T) / 2).min() <= 0:
        raise DesignError("Q must be symmetric positive definite (Eq. 8)")
    if not is_detectable(C0, A0):
        raise DesignError("(C0, A0) is not detectable: the Riccati equation (8) has no stabilizing solution")
    try:
        P0 = sla.solve_continuous_are(A0.T, C0.T, Q, np.eye(C0.shape[0]))
    except (np.linalg.LinAlgError, ValueError) as e:
        raise DesignError(f"the Riccati equation (8) has no solution: {e}") from None
    K0 = P0 @ C0.T
    followers = [_design_follower(f, A0, C0, problem.horizon_s) for f in problem.followers]
    for f in problem.leaders:
        _design_follower(f, A0, C0, 1.0, role="leader")
    return Design(A0=A0, C0=C0, Q=Q, lambda_min=lam_min, mu=mu, P0=P0, K0=K0,
                  followers=followers, topology=problem.topology, L_F=problem.topology.laplacian())


def design_tracker(vehicle_id: str, model: LinearModel, A0: np.ndarray, C0: np.ndarray,
                   K1: np.ndarray | None = None, L0: np.ndarray | None = None,
                   lqr_Q: np.ndarray | None = None, lqr_R: np.ndarray | None = None,
                   disturbance: bool = False) -> FollowerGains:
    """Gains that make a leader's vehicle track its own reference ``x_0(t)``: Steps 1, 2 and 5
    of Algorithm 1 for one vehicle with no formation (``u = K1 x̂ + K2 x_0``).

    Raises
    ------
    DesignError
        As for a follower, naming the leader.
    """
    from gfmav.core.formation import ExpressionFormation

    spec = FollowerSpec(id=vehicle_id, model=model,
                        formation=ExpressionFormation.parse(["0"] * A0.shape[0]),
                        K1=K1, L0=L0, lqr_Q=lqr_Q, lqr_R=lqr_R, disturbance=disturbance)
    return _design_follower(spec, np.asarray(A0, float), np.asarray(C0, float), 1.0, role="leader")
