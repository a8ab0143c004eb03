"""Artificial potential fields for collision avoidance and connectivity maintenance (Eqs. 17-20).

Forces act along ``e = (y_i − y_j)/D``, ``D = ‖y_i − y_j‖``, with magnitude ``f(D)``; ``f > 0``
pushes the pair apart (collision avoidance), ``f < 0`` pulls it together (connectivity).
SPEC §3 items 3 and 4 correct two typos of Eq. (19).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SafetyParams", "force_magnitude", "potential", "pair_indices", "pair_forces", "PAIR_MODES"]

PAIR_MODES = ("group", "all", "edges")


@dataclass(frozen=True)
class SafetyParams:
    """The safe distances and field parameters of Eqs. (17)-(19). Distances in metres."""

    D_CA_min: float
    D_CA_max: float
    D_CA_max_exp: float
    k_CA: float
    v_CA: float
    D_CM_max: float
    D_CM_min: float
    D_CM_min_exp: float
    k_CM: float
    v_CM: float

    def problems(self) -> list[str]:
        """Violated orderings, as ``"name: reason"`` strings (empty when consistent)."""
        out = []
        if not self.D_CA_max_exp > self.D_CA_max > self.D_CA_min > 0:
            out.append(f"D_CA_max_exp > D_CA_max > D_CA_min > 0 is violated "
                       f"({self.D_CA_max_exp:g}, {self.D_CA_max:g}, {self.D_CA_min:g})")
        if not self.D_CM_max > self.D_CM_min > self.D_CM_min_exp > 0:
            out.append(f"D_CM_max > D_CM_min > D_CM_min_exp > 0 is violated "
                       f"({self.D_CM_max:g}, {self.D_CM_min:g}, {self.D_CM_min_exp:g})")
        if not self.D_CM_min_exp > self.D_CA_max_exp:
            out.append(f"the connectivity field must start beyond the collision field: "
                       f"D_CM_min_exp ({self.D_CM_min_exp:g}) > D_CA_max_exp ({self.D_CA_max_exp:g})")
        for name in ("k_CA", "k_CM", "v_CA", "v_CM"):
            if not getattr(self, name) > 0:
                out.append(f"{name} must be > 0, got {getattr(self, name):g}")
        return out

    @property
    def f_bar_CA(self) -> float:
        """``f̄_CA = k_CA D_CA,max / (2 |D_CA,max − D_CA,min|^v_CA)`` (SPEC §3.3)."""
        return self.k_CA * self.D_CA_max / (2 * abs(self.D_CA_max - self.D_CA_min) ** self.v_CA)

    @property
    def omega_CA(self) -> float:
        return math.pi / (self.D_CA_max_exp - self.D_CA_max)

    @property
    def f_bar_CM(self) -> float:
        """``f̄_CM = −k_CM D_CM,min / (2 |D_CM,min − D_CM,max|^v_CM)`` (negative)."""
        return -self.k_CM * self.D_CM_min / (2 * abs(self.D_CM_min - self.D_CM_max) ** self.v_CM)

    @property
    def omega_CM(self) -> float:
        return math.pi / (self.D_CM_min - self.D_CM_min_exp)

    @property
    def breakpoints(self) -> tuple[float, ...]:
        return (self.D_CA_min, self.D_CA_max, self.D_CA_max_exp,
                self.D_CM_min_exp, self.D_CM_min, self.D_CM_max)


def force_magnitude(D: np.ndarray, s: SafetyParams) -> np.ndarray:
    """``f_CA(D) + f_CM(D)`` of Eqs. (17)-(19), elementwise; ``0`` outside the active bands,
    including ``D <= D_CA,min`` and ``D > D_CM,max`` (the definition; leaving the safe band
    is reported by the caller, never hidden here)."""
    D = np.asarray(D, dtype=float)
    bands = _bands(s)
    if bands is None or D.size == 0:
        return _force_magnitude_masks(D, s)
    if D.size > _FEW_DISTANCES:
        # Most pairs sit between the fields, (D_CA,max,exp, D_CM,min,exp]: two comparisons
        # find the others, which are evaluated as a few distances (NaN is in neither field).
        active = np.flatnonzero((D <= bands[2]) | (D > bands[3]))
        f = np.zeros(D.shape)
        if active.size:
            f.reshape(-1)[active] = _few(D.reshape(-1)[active], s, bands)
        return f
    return _few(D, s, bands)


def _few(D: np.ndarray, s: SafetyParams, bands: np.ndarray) -> np.ndarray:
    """:func:`force_magnitude` band by band, for strictly increasing breakpoints."""
    # For a few distances the cost is the number of array operations: one search finds every
    # distance's band (bp[k-1], bp[k]] and only the bands that hold one are evaluated. NaN
    # sorts last, into the band without force.
    Df = D.reshape(-1)
    band = bands.searchsorted(Df)  # side="left": band k is (bp[k-1], bp[k]]
    count = np.bincount(band, minlength=7).tolist()
    f = np.zeros(Df.shape[0])
    if count[1]:
        i = band == 1
        d = Df[i]
        f[i] = s.k_CA * d / np.abs(d - s.D_CA_min) ** s.v_CA
    if count[2]:
        i = band == 2
        f[i] = s.f_bar_CA * (np.cos(s.omega_CA * (Df[i] - s.D_CA_max)) + 1.0)
    if count[4]:
        i = band == 4
        f[i] = s.f_bar_CM * (1.0 - np.cos(s.omega_CM * (Df[i] - s.D_CM_min_exp)))
    if count[5]:
        i = band == 5
        d = Df[i]
        f[i] = -s.k_CM * d / np.abs(d - s.D_CM_max) ** s.v_CM
    return f.reshape(D.shape)


_FEW_DISTANCES = 256
_BANDS: dict[int, tuple[SafetyParams, np.ndarray | None]] = {}


def _bands(s: SafetyParams) -> np.ndarray | None:
    """The six breakpoints as an array when they are strictly increasing (as
    :meth:`SafetyParams.problems` requires; the bands are then disjoint), else None."""
    hit = _BANDS.get(id(s))
    if hit is not None and hit[0] is s:
        return hit[1]
    bp = s.breakpoints
    out = np.array(bp) if all(a < b for a, b in zip(bp, bp[1:], strict=False)) else None
    if len(_BANDS) > 64:
        _BANDS.clear()
    _BANDS[id(s)] = (s, out)
    return out


def _force_magnitude_masks(D: np.ndarray, s: SafetyParams) -> np.ndarray:
    """:func:`force_magnitude` term by term, for any ordering of the distances."""
    f = np.zeros_like(D)
    if D.size == 0:
        return f
    # Most pairs sit between the two fields most of the time: a field whose support
    # (CA: (D_CA,min, D_CA,max,exp], CM: (D_CM,min,exp, D_CM,max]) holds no distance is
    # skipped without building its masks (NaN fails both tests and takes the masks).
    lo, hi = D.min(), D.max()
    if not lo > max(s.D_CA_max, s.D_CA_max_exp):
        ca = (D > s.D_CA_min) & (D <= s.D_CA_max)
        if ca.any():
            d = D[ca]
            f[ca] += s.k_CA * d / np.abs(d - s.D_CA_min) ** s.v_CA
        cax = (D > s.D_CA_max) & (D <= s.D_CA_max_exp)
        if cax.any():
            f[cax] += s.f_bar_CA * (np.cos(s.omega_CA * (D[cax] - s.D_CA_max)) + 1.0)
    if not (hi <= min(s.D_CM_min, s.D_CM_min_exp) or lo > max(s.D_CM_max, s.D_CM_min)):
        cm = (D > s.D_CM_min) & (D <= s.D_CM_max)
        if cm.any():
            d = D[cm]
            f[cm] += -s.k_CM * d / np.abs(d - s.D_CM_max) ** s.v_CM
        cmx = (D > s.D_CM_min_exp) & (D <= s.D_CM_min)
        if cmx.any():
            f[cmx] += s.f_bar_CM * (1.0 - np.cos(s.omega_CM * (D[cmx] - s.D_CM_min_exp)))
    return f


def _power_integral(w: float, q: float) -> float:
    """Antiderivative of ``w**q``."""
    return math.log(w) if abs(q + 1) < 1e-12 else w ** (q + 1) / (q + 1)


def potential(D: float, s: SafetyParams) -> float:
    """The potential ``V`` with ``dV/dD = −f`` (Eq. 20), ``V = 0`` between the two fields.

    Eq. (20) integrates from 0, which diverges for the collision field (``f_CA`` has a
    non-integrable pole at ``D_CA,min``); this ``V_CA`` is integrated from the far side
    instead, ``V_CA(D) = ∫_D^∞ f_CA``, which has the same gradient. ``V → ∞`` at both limits.
    """
    D = float(D)
    if D <= s.D_CA_min or D >= s.D_CM_max:
        return math.inf
    v = 0.0
    # collision avoidance: ∫_D^{D_CA,max,exp} f_CA
    a, fb, w = s.D_CA_min, s.f_bar_CA, s.omega_CA
    def cos_part_ca(x):  # ∫_x^{exp} f̄ (cos(ω(σ − Dmax)) + 1) dσ
        return fb * ((math.sin(w * (s.D_CA_max_exp - s.D_CA_max)) - math.sin(w * (x - s.D_CA_max))) / w
                     + s.D_CA_max_exp - x)
    if D <= s.D_CA_max:
        def g(x):  # antiderivative of k σ/(σ − a)^v, σ − a = x
            return s.k_CA * (_power_integral(x, 1 - s.v_CA) + a * _power_integral(x, -s.v_CA))
        v += cos_part_ca(s.D_CA_max) + g(s.D_CA_max - a) - g(D - a)
    elif D <= s.D_CA_max_exp:
        v += cos_part_ca(D)
    # connectivity maintenance: ∫_0^D −f_CM
    b, fb, w = s.D_CM_max, s.f_bar_CM, s.omega_CM
    def cos_part_cm(x):  # −∫_{exp}^{x} f̄ (1 − cos(ω(σ − exp))) dσ
        return -fb * ((x - s.D_CM_min_exp) - math.sin(w * (x - s.D_CM_min_exp)) / w)
    if D > s.D_CM_min:
        def h(x):  # ∫ (b − x) x^{−v} dx, x = b − σ
            return b * _power_integral(x, -s.v_CM) - _power_integral(x, 1 - s.v_CM)
        v += cos_part_cm(s.D_CM_min) + s.k_CM * (h(b - s.D_CM_min) - h(b - D))
    elif D > s.D_CM_min_exp:
        v += cos_part_cm(D)
    return v


def pair_indices(group: np.ndarray, mode: str = "group",
                 adjacency: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Follower pairs ``(I, J)``, ``I < J``, that carry potential fields.

    ``group``: same-group pairs (the paper's Figs. 4-5); ``all``: every pair of followers;
    ``edges``: pairs joined by a communication edge in either direction.
    """
    group = np.asarray(group)
    M = group.shape[0]
    if mode == "group":
        # group by group, so that memory grows with the pairs kept, not with M²
        I, J = [], []
        for g in np.unique(group):
            idx = np.flatnonzero(group == g)
            a, b = np.triu_indices(idx.size, k=1)
            I.append(idx[a])
            J.append(idx[b])
        I = np.concatenate(I) if I else np.zeros(0, dtype=np.intp)
        J = np.concatenate(J) if J else np.zeros(0, dtype=np.intp)
        order = np.lexsort((J, I))  # the order of the upper triangle, row by row
        return I[order].astype(np.intp), J[order].astype(np.intp)
    I, J = np.triu_indices(M, k=1)
    if mode == "all":
        keep = np.ones(I.shape, dtype=bool)
    elif mode == "edges":
        if adjacency is None:
            raise ValueError("pair mode 'edges' needs the adjacency matrix")
        keep = (adjacency[I, J] != 0) | (adjacency[J, I] != 0)
    else:
        raise ValueError(f"pair mode must be one of {PAIR_MODES}, got {mode!r}")
    return I[keep].astype(np.intp), J[keep].astype(np.intp)


def pair_forces(Y: np.ndarray, I: np.ndarray, J: np.ndarray, s: SafetyParams
                ) -> tuple[np.ndarray, np.ndarray]:
    """``F_i = Σ_j (F_CA,ij + F_CM,ij)`` for every follower (law 21), and the pair distances.

    Parameters
    ----------
    Y : (M, p) array
        Follower outputs.
    I, J : (P,) int arrays
        Pairs from :func:`pair_indices`.

    Returns
    -------
    F : (M, p) array
    D : (P,) array of pair distances
    """
    M, p = Y.shape
    # one coordinate at a time: gathering from a contiguous vector is several times faster
    # than gathering rows of Y
    cols = [np.ascontiguousarray(Y[:, k]) for k in range(p)]
    d = [np.take(c, I) - np.take(c, J) for c in cols]
    D2 = d[0] * d[0]
    for dk in d[1:]:
        D2 += dk * dk
    D = np.sqrt(D2)
    f = force_magnitude(D, s)
    F = np.zeros((M, p))
    nz = np.flatnonzero(f)
    if nz.size == 0:  # no pair in a field: every term of the sums is zero
        return F, D
    if nz.size < D.size:  # most pairs sit between the fields: sum only the others
        I, J, f, Dn, d = I[nz], J[nz], f[nz], D[nz], [dk[nz] for dk in d]
    else:
        Dn = D
    if Dn.min() > 0:
        w = f / Dn
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(Dn > 0, f / Dn, 0.0)
    for k in range(p):
        fe = d[k] * w
        F[:, k] = np.bincount(I, fe, M) - np.bincount(J, fe, M)
    return F, D
    if D.min() > 0:
        fe = d * (f / D)[:, None]
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            fe = np.where(D[:, None] > 0, d * (f / D)[:, None], 0.0)
    for k in range(p):
        F[:, k] = np.bincount(I, fe[:, k], M) - np.bincount(J, fe[:, k], M)
    return F, D
