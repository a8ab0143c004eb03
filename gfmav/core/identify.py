"""Least-squares identification of a vehicle's horizontal closed-loop model (SPEC §4).

A vehicle profile's ``(A, B, C)`` is the vehicle *with its autopilot's inner loop closed*:
``u`` is the setpoint streamed (velocity m/s, acceleration m/s² or tilt rad) and ``C x`` the
horizontal position. This module fits that model to a short excitation flight: sample
times ``t``, the input ``u`` held between its own time stamps, and the measured position and
velocity. Per axis (north and east alike, fitted jointly with shared parameters) the
velocity ``v`` responds to the input as

- order 1: ``v' + a v = b u`` — for a velocity input ``v' = (k u − v)/τ`` (``a = 1/τ``,
  ``b = k/τ``, ``k ≈ 1``); for an acceleration or attitude input ``v' = k u − c v``
  (``a = c``, ``b = k``), the structure of the shipped profiles
  ``A = [[0, 1], [0, −c]]``, ``B = [[0], [k]]``;
- order 2: ``v'' + a1 v' + a0 v = b u`` — for a velocity input
  ``v'' + 2ζω v' + ω² v = k ω² u``; for an acceleration or attitude input an acceleration
  lag ``τ a' = k u − c v − a`` (``a1 = 1/τ``, ``a0 = c/τ``, ``b = k/τ``);

optionally behind a pure input delay ``d`` (``0 ≤ d ≤ max_delay_s``, a parameter of the fit:
:data:`MAX_DELAY_S` by default, more for an autopilot that shapes its setpoints, such as
ArduCopter's jerk-limited GUIDED velocity) and with a constant
input offset per axis (a hover trim, a wind; estimated, reported, not part of the profile).

Fitting is output error: the candidate model is simulated over the recorded input with an
exact zero-order hold between the input's time stamps (any sample times, any input times,
a delay shifts the input's steps), and the weighted velocity and position residuals are
minimised with :func:`scipy.optimize.least_squares`. Given the poles and the delay, the
response is linear in the gain, the offsets and the initial states, which are therefore
solved exactly by linear least squares inside each evaluation (variable projection); the
nonlinear search is over the denominator coefficients (and the delay) only, started from an
equation-error estimate (integral form, linear least squares, no differentiation of the
position). The delay is found by a grid over ``[0, max_delay_s]`` followed by a joint
refinement from the best grid points.

The profile's state per axis is ``[p, v]`` (order 1) or ``[p, v, a]`` (order 2); the model
written to a profile is ``A = I₂ ⊗ A_block``, ``B = I₂ ⊗ B_block``, ``C = I₂ ⊗ C_block``
with the state ``[p_n, v_n, (a_n), p_e, v_e, (a_e)]``: the delay-free lag, the delay kept
apart (:attr:`ClosedLoopFit.delay_s`, a profile's top-level ``delay_s``, which the offline
twin applies). Where a profile must hold the delay in its linear model instead, a delay of
at least :data:`DELAY_MIN_S` is represented by its first-order Padé approximant
``e^{−ds} ≈ (1 − ds/2)/(1 + ds/2)``, one more state ``w`` per axis with
``w' = −(2/d) w + u`` and the delayed input ``u_d = (4/d) w − u``
(:meth:`ClosedLoopFit.pade_blocks`, :func:`closed_loop_blocks`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

__all__ = ["ClosedLoopFit", "fit_closed_loop", "closed_loop_blocks", "ShapingFit", "fit_shaping",
           "shaping_residuals", "INPUT_KINDS",
           "DELAY_MIN_S", "MAX_DELAY_S"]

INPUT_KINDS = ("velocity", "acceleration", "attitude")
DELAY_MIN_S = 0.005
"""A fitted delay below this is left out of the profile's model: its Padé pole would be
faster than −400 1/s, beyond what a 20-50 Hz setpoint stream excites or a 50 Hz loop feels."""
MAX_DELAY_S = 0.5
"""Default upper end of the delay search, s."""
_DELAY_GRID_STEP_S = 0.02
_AXIS_NAMES = ("north", "east")
_MIN_SAMPLES = 20


@dataclass(frozen=True, eq=False)
class ClosedLoopFit:
    """A fitted closed-loop model of one vehicle (both axes, or one of them).

    Matrices are for the profile's state layout ``[p_n, v_n, (a_n), p_e, v_e, (a_e)]``:
    ``A = I₂ ⊗ A_block`` and so on (``a`` for order 2), the delay-free lag; the input delay is
    :attr:`delay_s` (:meth:`pade_blocks` folds it into the model as a Padé state).
    """

    input_kind: str
    """What ``u`` is: ``velocity`` (m/s), ``acceleration`` (m/s²) or ``attitude`` (rad)."""
    order: int
    """1 or 2: order of the velocity's response to the input."""
    axes: str
    """``both`` (a joint fit), ``north`` or ``east``."""
    den: np.ndarray
    """Denominator ``[1, a]`` or ``[1, a1, a0]`` of ``v(s)/u(s) = b e^{−ds} / den(s)``."""
    num: float
    """Numerator ``b`` (1/s or 1/s² times the velocity per unit input)."""
    delay_s: float
    """Pure input delay ``d``, s (0 when not estimated)."""
    params: dict[str, float]
    """The physical parameters of the input kind: ``tau_s``, ``gain`` (order 1, velocity);
    ``gain``, ``drag_1_s`` (order 1, acceleration/attitude); ``omega_rad_s``, ``zeta``,
    ``gain`` (order 2, velocity); ``tau_s``, ``gain``, ``drag_1_s`` (order 2, acceleration/
    attitude); and ``delay_s``. ``gain`` is per unit input: 1 for velocity and acceleration
    ideally, ``g`` (m/s² per rad) for attitude."""
    input_offset: np.ndarray
    """Estimated constant input offset per fitted axis, in the input's unit."""
    poles: np.ndarray
    """Poles of the velocity response (the position's integrator and the Padé pole left out), 1/s."""
    A_block: np.ndarray
    """Per-axis state matrix of the delay-free lag: state ``[p, v]`` or ``[p, v, a]``."""
    B_block: np.ndarray
    """Per-axis input matrix (n, 1)."""
    C_block: np.ndarray
    """Per-axis output matrix (1, n): the position."""
    residual_vel_rms_m_s: float
    """RMS of measured minus simulated velocity over the fitted axes, m/s."""
    residual_pos_rms_m: float
    """RMS of measured minus simulated position, m."""
    r2_vel: float
    """``1 − SS_res/SS_tot`` of the velocity (per-axis means removed)."""
    r2_pos: float
    """``1 − SS_res/SS_tot`` of the position."""
    n_samples: int
    """Samples fitted."""
    duration_s: float
    """Time from the first sample to the last, s."""
    at_bound: bool = False
    """The search ended at a bound of the denominator's coefficients (a pole faster than
    −1000 1/s: the data do not support this order) or at ``max_delay_s``."""
    max_delay_s: float = 0.0
    """Upper end of the delay search, s (0 when the delay was not estimated)."""
    per_axis: tuple[ClosedLoopFit, ...] = field(default=())
    """For a joint fit: the same fit for each axis alone (north, east)."""

    @property
    def A(self) -> np.ndarray:
        """``I₂ ⊗ A_block``."""
        return np.kron(np.eye(2), self.A_block)

    @property
    def B(self) -> np.ndarray:
        """``I₂ ⊗ B_block``."""
        return np.kron(np.eye(2), self.B_block)

    @property
    def C(self) -> np.ndarray:
        """``I₂ ⊗ C_block``: the positions."""
        return np.kron(np.eye(2), self.C_block)

    def pade_blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-axis ``(A, B, C)`` with the delay folded in as a first-order Padé state ``w``
        (last, from :data:`DELAY_MIN_S` on; below it the delay-free blocks), see
        :func:`closed_loop_blocks`."""
        return closed_loop_blocks(self.order, self.den, self.num, self.delay_s)


def closed_loop_blocks(order: int, den, num: float, delay_s: float = 0.0):
    """Per-axis ``(A_block, B_block, C_block)`` of a fitted model, in the profile's layout.

    Parameters
    ----------
    order : int
        1 (state ``[p, v]``) or 2 (state ``[p, v, a]``).
    den : array_like
        ``[1, a]`` or ``[1, a1, a0]``.
    num : float
        ``b``.
    delay_s : float
        Input delay; from :data:`DELAY_MIN_S` on, a first-order Padé state ``w`` is appended
        (``w' = −(2/d) w + u``, delayed input ``(4/d) w − u``), else it is left out.

    Returns
    -------
    A_block : (n, n) array
    B_block : (n, 1) array
    C_block : (1, n) array
        ``C_block`` picks the position.

    Raises
    ------
    ValueError
        An order other than 1 or 2, a ``den`` of the wrong length, a negative delay.
    """
    den = np.asarray(den, dtype=float).reshape(-1)
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    if den.shape != (order + 1,) or den[0] != 1.0:
        raise ValueError(f"den must be [1, ...] of length {order + 1}, got {den.tolist()}")
    if not delay_s >= 0:
        raise ValueError(f"delay_s must be >= 0, got {delay_s!r}")
    A, B = _companion(order, den)
    n = order + 1
    B = B * float(num)
    if delay_s >= DELAY_MIN_S:
        Ad = np.zeros((n + 1, n + 1))
        Ad[:n, :n] = A
        Ad[:n, n] = B[:, 0] * (4.0 / delay_s)
        Ad[n, n] = -2.0 / delay_s
        Bd = np.zeros((n + 1, 1))
        Bd[:n, 0] = -B[:, 0]
        Bd[n, 0] = 1.0
        A, B, n = Ad, Bd, n + 1
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    return A + 0.0, B + 0.0, C


def fit_closed_loop(t, u, pos, vel, *, input_kind: str = "velocity", order: int = 1,
                    estimate_delay: bool = False, max_delay_s: float = MAX_DELAY_S, t_u=None,
                    input_offset: bool = True, position_weight: float = 1.0,
                    per_axis: bool = True) -> ClosedLoopFit:
    """Fit the closed-loop model of a vehicle's horizontal motion to a recorded flight.

    Parameters
    ----------
    t : (N,) array
        Sample times, s, strictly increasing (any spacing).
    u : (N, 2) or (M, 2) array
        Input ``[north, east]`` as streamed, held from its time stamp to the next one
        (zero-order hold): at the sample times ``t``, or at ``t_u`` when given. Before its
        first time stamp the first value is taken to hold.
    pos : (N, 2) array
        Measured position ``[north, east]``, m.
    vel : (N, 2) array
        Measured velocity ``[north, east]``, m/s.
    input_kind : str
        ``velocity``, ``acceleration`` or ``attitude``: names the parameters (see module).
    order : int
        1 or 2.
    estimate_delay : bool
        Estimate a pure input delay in ``[0, max_delay_s]``.
    max_delay_s : float
        Upper end of the delay search, s (default :data:`MAX_DELAY_S`). A fit that ends at
        it is reported (``at_bound``): widen it.
    t_u : (M,) array, optional
        Time stamps of the input (non-decreasing), s, on the clock of ``t``.
    input_offset : bool
        Estimate a constant input offset per axis.
    position_weight : float
        Weight of a metre of position residual against a m/s of velocity residual, 1/s.
    per_axis : bool
        Also fit each axis alone (``ClosedLoopFit.per_axis``).

    Returns
    -------
    ClosedLoopFit

    Raises
    ------
    ValueError
        Shapes that disagree, non-finite values, times not increasing, fewer than 20
        samples, an unknown input kind, an order other than 1 or 2, a negative delay bound.
    """
    data = _Data.make(t, u, pos, vel, t_u, position_weight)
    if input_kind not in INPUT_KINDS:
        raise ValueError(f"input_kind must be one of {', '.join(INPUT_KINDS)}, got {input_kind!r}")
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    if not (math.isfinite(max_delay_s) and max_delay_s >= 0):
        raise ValueError(f"max_delay_s must be finite and >= 0, got {max_delay_s!r}")
    max_d = float(max_delay_s) if estimate_delay else 0.0
    theta, d, edge = _search(data, order, input_offset, max_d)
    joint = _result(data, order, theta, d, input_offset, input_kind, "both", edge, max_d)
    if not per_axis:
        return joint
    axes = []
    for j, name in enumerate(_AXIS_NAMES):
        sub = data.axis(j)
        th, dj, edge_j = _refine(sub, order, input_offset, theta, d, max_d)
        axes.append(_result(sub, order, th, dj, input_offset, input_kind, name, edge_j, max_d))
    return replace(joint, per_axis=tuple(axes))


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class _Data:
    t: np.ndarray
    """(N,) sample times, shifted to start at 0."""
    t_u: np.ndarray
    """(M,) input time stamps on the same clock."""
    u: np.ndarray
    """(M, J) input of the J fitted axes."""
    p: np.ndarray
    """(N, J) position."""
    v: np.ndarray
    """(N, J) velocity."""
    w_p: float

    @staticmethod
    def make(t, u, pos, vel, t_u, position_weight) -> _Data:
        t = np.asarray(t, dtype=float)
        if t.ndim != 1:
            raise ValueError(f"t must be 1-D (N,), got shape {t.shape}")
        N = t.shape[0]
        if N < _MIN_SAMPLES:
            raise ValueError(f"need at least {_MIN_SAMPLES} samples, got {N}")
        pos = _array2("pos", pos, N)
        vel = _array2("vel", vel, N)
        if not np.all(np.isfinite(t)):
            raise ValueError("t has a non-finite entry")
        if not np.all(np.diff(t) > 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise ValueError(f"t must be strictly increasing (t[{k + 1}] = {t[k + 1]!r} "
                             f"after t[{k}] = {t[k]!r})")
        if t_u is None:
            u = _array2("u", u, N)
            tu = t.copy()
        else:
            tu = np.asarray(t_u, dtype=float)
            if tu.ndim != 1 or tu.shape[0] < 1:
                raise ValueError(f"t_u must be 1-D (M,) with M >= 1, got shape {tu.shape}")
            u = _array2("u", u, tu.shape[0], "M (the length of t_u)")
            if not np.all(np.isfinite(tu)):
                raise ValueError("t_u has a non-finite entry")
            if np.any(np.diff(tu) < 0):
                raise ValueError("t_u must be non-decreasing")
        if not (math.isfinite(position_weight) and position_weight >= 0):
            raise ValueError(f"position_weight must be finite and >= 0, got {position_weight!r}")
        t0 = t[0]
        return _Data(t - t0, tu - t0, u, pos, vel, float(position_weight))

    def axis(self, j: int) -> _Data:
        return _Data(self.t, self.t_u, self.u[:, j:j + 1], self.p[:, j:j + 1],
                     self.v[:, j:j + 1], self.w_p)

    @property
    def J(self) -> int:
        return self.u.shape[1]


def _array2(name: str, value, rows: int, what: str = "N (the length of t)") -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim != 2 or a.shape != (rows, 2):
        raise ValueError(f"{name} must be ({rows}, 2) [north, east] with {what} rows, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has a non-finite entry")
    return a


# --------------------------------------------------------------------------- simulation


def _companion(order: int, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """State ``[p, v]`` or ``[p, v, v']`` of ``den(s) v = u`` (unit gain)."""
    n = order + 1
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, 1:] = -den[:0:-1]
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    return A, B


def _expm_batch(X: np.ndarray, degree: int = 14) -> np.ndarray:
    """``e^X`` of a stack of small matrices: Taylor series of degree 14 after scaling the
    largest norm below 1/2, then squaring (error far below double precision)."""
    norm = float(np.abs(X).sum(axis=-1).max()) if X.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0 else 0
    Y = X / 2.0 ** s
    eye = np.eye(X.shape[-1])
    E = eye + Y / degree
    for k in range(degree - 1, 0, -1):
        E = eye + (Y @ E) / k
    for _ in range(s):
        E = E @ E
    return E


def _prefix(M: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All prefix compositions of ``x_{k+1} = M_k x_k + c_k``: ``(P_k, s_k)`` with
    ``x_{k+1} = P_k x_0 + s_k`` (a log-depth scan, vectorised over k)."""
    M, c = M.copy(), c.copy()
    K = M.shape[0]
    step = 1
    while step < K:
        M_new = M[step:] @ M[:-step]
        c_new = M[step:] @ c[:-step] + c[step:]
        M[step:], c[step:] = M_new, c_new
        step *= 2
    return M, c


def _responses(data: _Data, order: int, den: np.ndarray, d: float):
    """The model's responses at the sample times, for unit gain.

    Returns ``F`` (N, 2, J) — position and velocity of each axis driven by its own input
    delayed by ``d``; ``F1`` (N, 2) — driven by a constant unit input; ``Phi`` (N, 2, n) —
    the free responses to each unit initial state.
    """
    A, B = _companion(order, den)
    n = order + 1
    t = data.t
    te = data.t_u + d
    inside = te[(te > t[0]) & (te < t[-1])]
    grid = np.union1d(t, inside)
    h = np.diff(grid)
    k_in = np.searchsorted(te, grid[:-1], side="right") - 1
    u_int = data.u[np.clip(k_in, 0, None)]  # before the first stamp: the first value
    aug = np.zeros((h.shape[0], n + 1, n + 1))
    aug[:, :n, :n] = A * h[:, None, None]
    aug[:, :n, n] = B[:, 0] * h[:, None]
    E = _expm_batch(aug)
    Md, Bd = E[:, :n, :n], E[:, :n, n:]
    drive = np.concatenate([u_int, np.ones((h.shape[0], 1))], axis=1)  # (K, J+1)
    P, S = _prefix(Md, Bd @ drive[:, None, :])
    idx = np.searchsorted(grid, t)
    states = np.empty((t.shape[0], n, data.J + 1))
    free = np.empty((t.shape[0], n, n))
    states[0], free[0] = 0.0, np.eye(n)
    states[1:], free[1:] = S[idx[1:] - 1], P[idx[1:] - 1]
    return states[:, :2, :data.J], states[:, :2, data.J], free[:, :2, :]


def _project(data: _Data, order: int, den: np.ndarray, d: float, offset: bool):
    """Variable projection: the linear parameters (gain, offsets, initial states) that
    minimise the weighted residual for the given denominator and delay.

    Returns the weighted residual vector, the simulated ``(p, v)`` (N, 2, J), the gain and
    the offsets (input units).
    """
    F, F1, Phi = _responses(data, order, den, d)
    N, J, n = data.t.shape[0], data.J, order + 1
    w = np.array([data.w_p, 1.0])
    cols = 1 + (J if offset else 0) + J * n
    G = np.zeros((N, 2, J, cols))
    G[..., 0] = F
    for j in range(J):
        if offset:
            G[:, :, j, 1 + j] = F1
        base = 1 + (J if offset else 0) + j * n
        G[:, :, j, base:base + n] = Phi
    y = np.stack([data.p, data.v], axis=1)  # (N, 2, J)
    Gw = (G * w[None, :, None, None]).reshape(-1, cols)
    yw = (y * w[None, :, None]).reshape(-1)
    scale = np.linalg.norm(Gw, axis=0)
    scale[scale == 0] = 1.0
    sol = np.linalg.lstsq(Gw / scale, yw, rcond=None)[0] / scale
    sim = (G.reshape(-1, cols) @ sol).reshape(N, 2, J)
    r = ((sim - y) * w[None, :, None]).reshape(-1)
    b = float(sol[0])
    offsets = sol[1:1 + J] / b if offset and b != 0 else np.zeros(J)
    return r, sim, b, offsets


# --------------------------------------------------------------------------- estimation


def _input_integral(data: _Data, d: float) -> np.ndarray:
    """``∫_0^t u(s − d) ds`` at the sample times (exact for the held input), (N, J)."""
    t = data.t
    te = data.t_u + d
    inside = te[(te > t[0]) & (te < t[-1])]
    grid = np.union1d(t, inside)
    k_in = np.clip(np.searchsorted(te, grid[:-1], side="right") - 1, 0, None)
    cum = np.concatenate([np.zeros((1, data.J)),
                          np.cumsum(data.u[k_in] * np.diff(grid)[:, None], axis=0)])
    return cum[np.searchsorted(grid, t)]


def _equation_error(data: _Data, order: int, d: float, offset: bool) -> np.ndarray:
    """A linear least-squares estimate of the denominator's coefficients from the
    integrated equation over windows ``[t_i, t_j]`` (0.25, 0.5 and 1 s):

    order 1: ``Δv = b ΔU + β Δt − a Δp``;
    order 2: ``Δv' = b ΔU + β Δt − a1 Δv − a0 Δp`` (``v'`` by central differences);
    ``U = ∫u``, ``β`` the offset term per axis.
    """
    t, p, v = data.t, data.p, data.v
    U = _input_integral(data, d)
    J = data.J
    if order == 1:
        lhs_sig, regs = v, [-p]
    else:
        half = max(0.02, 1.5 * float(np.median(np.diff(t))))
        lo = np.searchsorted(t, t - half)
        hi = np.clip(np.searchsorted(t, t + half, side="right") - 1, 0, t.shape[0] - 1)
        dv = (v[hi] - v[lo]) / np.maximum(t[hi] - t[lo], 1e-9)[:, None]
        lhs_sig, regs = dv, [-v, -p]
    rows, rhs = [], []
    for window in (0.25, 0.5, 1.0):
        j = np.searchsorted(t, t + window)
        ok = j < t.shape[0]
        i, j = np.flatnonzero(ok), j[ok]
        if i.size == 0:
            continue
        dt = t[j] - t[i]
        for ax in range(J):
            cols = [r[j, ax] - r[i, ax] for r in regs] + [U[j, ax] - U[i, ax]]
            if offset:
                cols += [dt if k == ax else np.zeros_like(dt) for k in range(J)]
            rows.append(np.stack(cols, axis=1))
            rhs.append(lhs_sig[j, ax] - lhs_sig[i, ax])
    if not rows:
        return _default_den(order, 1.0)
    X, y = np.concatenate(rows), np.concatenate(rhs)
    scale = np.linalg.norm(X, axis=0)
    scale[scale == 0] = 1.0
    sol = np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale
    if order == 1:
        a = float(sol[0])
        return np.array([1.0, a]) if 0 < a < 1e3 else _default_den(1, 1.0)
    a1, a0 = float(sol[0]), float(sol[1])
    if 0 < a1 < 1e3 and 0 < a0 < 1e5:
        return np.array([1.0, a1, a0])
    a = _equation_error(data, 1, d, offset)[1]
    return _default_den(2, a)


def _default_den(order: int, a: float) -> np.ndarray:
    """A start when the equation-error estimate is unusable: pole ``−a`` (order 1), or poles
    ``−a`` and ``−5a`` (order 2)."""
    if order == 1:
        return np.array([1.0, a])
    return np.array([1.0, 6.0 * a, 5.0 * a * a])


def _bounds(order: int, max_d: float):
    lo = [-2.0] if order == 1 else [-2.0, -50.0]
    hi = [1e3] if order == 1 else [1e3, 1e5]
    if max_d > 0:
        lo, hi = lo + [0.0], hi + [max_d]
    return np.array(lo), np.array(hi)


def _refine(data: _Data, order: int, offset: bool, theta0: np.ndarray, d0: float,
            max_d: float) -> tuple[np.ndarray, float, bool]:
    """Output-error least squares over the denominator (and the delay when ``max_d > 0``);
    the coefficients, the delay, and whether the search ended at a bound (a delay of 0 is
    no such bound)."""
    lo, hi = _bounds(order, max_d)
    x0 = np.concatenate([theta0, [d0]]) if max_d > 0 else np.asarray(theta0, float)
    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))

    def fun(x):
        d = float(x[-1]) if max_d > 0 else 0.0
        return _project(data, order, np.concatenate([[1.0], x[:order]]), d, offset)[0]

    res = least_squares(fun, x0, bounds=(lo, hi), x_scale="jac", diff_step=1e-6,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    x = res.x
    edge = bool(np.any(res.active_mask[:order] != 0)) or (max_d > 0 and res.active_mask[-1] > 0)
    return x[:order].copy(), (float(x[-1]) if max_d > 0 else 0.0), edge


def _search(data: _Data, order: int, offset: bool, max_d: float) -> tuple[np.ndarray, float, bool]:
    """The best fit: from the equation-error estimate (at each delay of a grid over
    ``[0, max_d]``, scored by its output error), refined by output-error least squares."""
    if max_d <= 0:
        den = _equation_error(data, order, 0.0, offset)
        return _refine(data, order, offset, den[1:], 0.0, 0.0)
    grid = np.linspace(0.0, max_d, max(2, int(round(max_d / _DELAY_GRID_STEP_S)) + 1))
    scored = []
    for d in grid:
        den = _equation_error(data, order, float(d), offset)
        r = _project(data, order, den, float(d), offset)[0]
        scored.append((float(r @ r), float(d), den[1:]))
    scored.sort(key=lambda s: s[0])
    best = None
    for _, d, theta in scored[:3]:
        th, dd, edge = _refine(data, order, offset, theta, d, max_d)
        r = _project(data, order, np.concatenate([[1.0], th]), dd, offset)[0]
        cost = float(r @ r)
        if best is None or cost < best[0]:
            best = (cost, th, dd, edge)
    return best[1], best[2], best[3]


# --------------------------------------------------------------------------- results


def _physical(kind: str, order: int, den: np.ndarray, b: float, d: float) -> dict[str, float]:
    inf = math.inf
    if order == 1:
        a = den[1]
        if kind == "velocity":
            out = {"tau_s": 1.0 / a if a != 0 else inf, "gain": b / a if a != 0 else inf}
        else:
            out = {"gain": b, "drag_1_s": a}
    else:
        a1, a0 = den[1], den[2]
        if kind == "velocity":
            w = math.sqrt(a0) if a0 > 0 else math.nan
            out = {"omega_rad_s": w, "zeta": a1 / (2 * w) if w > 0 else math.nan,
                   "gain": b / a0 if a0 != 0 else inf}
        else:
            out = {"tau_s": 1.0 / a1 if a1 != 0 else inf, "gain": b / a1 if a1 != 0 else inf,
                   "drag_1_s": a0 / a1 if a1 != 0 else inf}
    out["delay_s"] = d
    return {k: float(v) for k, v in out.items()}


def _r2(res: np.ndarray, y: np.ndarray) -> float:
    tot = float(((y - y.mean(axis=0)) ** 2).sum())
    return 1.0 - float((res ** 2).sum()) / tot if tot > 0 else math.nan


def _result(data: _Data, order: int, theta: np.ndarray, d: float, offset: bool, kind: str,
            axes: str, at_bound: bool, max_d: float) -> ClosedLoopFit:
    den = np.concatenate([[1.0], theta])
    d = d if d >= 1e-6 else 0.0  # the bound at 0, reached to the solver's tolerance
    _, sim, b, offsets = _project(data, order, den, d, offset)
    res_p, res_v = sim[:, 0, :] - data.p, sim[:, 1, :] - data.v
    A, B, C = closed_loop_blocks(order, den, b)
    return ClosedLoopFit(
        input_kind=kind, order=order, axes=axes, den=den, num=b, delay_s=d,
        params=_physical(kind, order, den, b, d), input_offset=np.asarray(offsets, float),
        poles=np.roots(den), A_block=A, B_block=B, C_block=C,
        residual_vel_rms_m_s=float(np.sqrt(np.mean(res_v ** 2))),
        residual_pos_rms_m=float(np.sqrt(np.mean(res_p ** 2))),
        r2_vel=_r2(res_v, data.v), r2_pos=_r2(res_p, data.p),
        n_samples=int(data.t.shape[0]), duration_s=float(data.t[-1] - data.t[0]),
        at_bound=at_bound, max_delay_s=float(max_d))


# --------------------------------------------------------------------------- shaping bounds


SHAPING_WINDOW_S = 3.0
"""Length of one shooting window of :func:`fit_shaping`, s: each starts from the measured state,
so a wrong bound shows as that window's velocity error, not as drift over the flight."""


@dataclass(frozen=True)
class ShapingFit:
    """The autopilot's acceleration and jerk bounds (and optionally its delay) fitted to a
    flight of large reversals, the profile's lag held (:func:`fit_shaping`)."""

    accel_m_s2: float
    jerk_m_s3: float
    delay_s: float
    residual_vel_rms_m_s: float
    """Velocity residual of the fitted bounds, over every window."""
    start_residual_vel_rms_m_s: float
    """The same with the bounds (or none) and delay the profile had."""
    r2_vel: float
    windows: int
    at_bound: bool
    """The search ended at a bound of one of its parameters."""


def shaping_residuals(model, t_u, u, t, pos, vel, delay_s: float, accel_m_s2: float | None,
                      jerk_m_s3: float | None, window_s: float = SHAPING_WINDOW_S):
    """Velocity residuals (measured − simulated, ``(N', 2)``) of the profile's inner loop
    (:class:`gfmav.core.plant.InnerLoop`: ``model``, ``delay_s``, the bounds) flown over the
    recorded commands in windows of ``window_s``, each from the measured position, velocity
    and acceleration at its start."""
    return np.concatenate(_window_residuals(model, t_u, u, t, pos, vel, delay_s, accel_m_s2,
                                            jerk_m_s3, window_s))


def _window_residuals(model, t_u, u, t, pos, vel, delay_s, accel_m_s2, jerk_m_s3, window_s) -> list:
    """:func:`shaping_residuals` per window flown (a window of fewer than 5 samples is not)."""
    from gfmav.core.dynamics import state_from_output
    from gfmav.core.plant import InnerLoop

    P = state_from_output(model)
    if P is None:
        raise ValueError("the profile's state is not its position and velocity ([C; C A] of rank n)")
    t_u, u, t = np.asarray(t_u, float), np.asarray(u, float), np.asarray(t, float)
    pos, vel = np.asarray(pos, float), np.asarray(vel, float)
    CA = model.C @ model.A
    out = []
    starts = np.arange(t[0], t[-1] - 0.5, window_s)
    for t0 in starts:
        i0 = max(int(np.searchsorted(t, t0)), 2)   # two samples either side for the acceleration
        i1 = int(np.searchsorted(t, t0 + window_s))
        if i1 - i0 < 5 or i0 + 2 >= len(t):
            continue
        a0 = (vel[i0 + 2] - vel[i0 - 2]) / (t[i0 + 2] - t[i0 - 2])
        loop = InnerLoop(model, P @ np.concatenate([pos[i0], vel[i0]]), delay_s=delay_s,
                         accel_m_s2=accel_m_s2, t0=t[i0], jerk_m_s3=jerk_m_s3)
        loop.a = a0
        k0 = max(int(np.searchsorted(t_u, t[i0] - delay_s)) - 1, 0)
        k1 = int(np.searchsorted(t_u, t[i1 - 1]))
        for k in range(k0, k1):
            loop.command(t_u[k], u[k])
        out.append(np.array([vel[i] - CA @ loop.advance(t[i]) for i in range(i0 + 1, i1)]))
    if not out:
        raise ValueError(f"the flight is shorter than one {window_s:g} s window")
    return out


def fit_shaping(model, t_u, u, t, pos, vel, *, delay_s: float, accel_m_s2: float | None = None,
                jerk_m_s3: float | None = None, fit_delay: bool = False, max_delay_s: float = 1.0,
                window_s: float = SHAPING_WINDOW_S) -> ShapingFit:
    """Fit the acceleration bound, its jerk bound and (``fit_delay``) the input delay of a
    profile's inner loop to a flight: output error in shooting windows
    (:func:`shaping_residuals`), Nelder-Mead on their logarithms (delay: on itself, within
    ``[0, max_delay_s]``), started from the profile's values (2.5 m/s², 5 m/s³ without)."""
    from scipy.optimize import minimize

    args = (model, t_u, u, t, pos, vel)
    start = shaping_residuals(*args, delay_s, accel_m_s2, jerk_m_s3, window_s)
    a0 = accel_m_s2 if accel_m_s2 is not None else 2.5
    j0 = jerk_m_s3 if jerk_m_s3 is not None else 5.0
    lo = np.log([0.2, 0.5])
    hi = np.log([20.0, 200.0])

    def unpack(z):
        la, lj = np.clip(z[:2], lo, hi)
        d = float(np.clip(z[2], 0.0, max_delay_s)) if fit_delay else delay_s
        return float(np.exp(la)), float(np.exp(lj)), d

    def cost(z):
        a, j, d = unpack(z)
        r = shaping_residuals(*args, d, a, j, window_s)
        return float(np.mean(r * r))

    z0 = np.array([math.log(a0), math.log(j0)] + ([delay_s] if fit_delay else []))
    simplex = np.vstack([z0] + [z0 + np.eye(len(z0))[k] * (0.3 if k < 2 else 0.1) for k in range(len(z0))])
    res = minimize(cost, z0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-7, "maxfev": 400})
    a, j, d = unpack(res.x)
    per_window = _window_residuals(*args, d, a, j, window_s)
    r = np.concatenate(per_window)
    vel_arr = np.asarray(vel, float)
    spread = float(np.mean((vel_arr - vel_arr.mean(axis=0)) ** 2))
    at_bound = bool(np.any(np.isclose(np.log([a, j]), lo, atol=1e-3) | np.isclose(np.log([a, j]), hi, atol=1e-3))
                    or (fit_delay and (d <= 1e-3 or d >= max_delay_s - 1e-3)))
    return ShapingFit(accel_m_s2=a, jerk_m_s3=j, delay_s=d,
                      residual_vel_rms_m_s=float(np.sqrt(np.mean(r * r))),
                      start_residual_vel_rms_m_s=float(np.sqrt(np.mean(start * start))),
                      r2_vel=1.0 - float(np.mean(r * r)) / spread if spread > 0 else float("nan"),
                      windows=len(per_window), at_bound=at_bound)
