"""A collision barrier that holds through the inner loop's delay and the vehicle's limits.

Law (21)'s field ``−K3 Cᵀ F_CA`` is zero until ``D_CA,max`` and guarantees nothing once the
autopilot answers late or the command is clipped (``docs/barrier.md``). This module filters
the bounded command of law (21) (the nominal term) so that every pair keeps a braking
barrier, the reciprocal control-barrier-function filter of Wang, Ames and Egerstedt (2017,
"Safety barrier certificates for collisions-free multirobot systems") for vehicles whose
acceleration is bounded, evaluated at the *predicted* state, as a predictor-based barrier
for an input delay (Jankovic 2018, "Control barrier functions for constrained control of
linear systems with input delay"):

- the command computed at ``t`` acts from ``t_c = t + lead + delay``; the state at ``t_c`` is
  fully set by the commands already sent, so each follower predicts its own
  (:class:`gfmav.core.plant.InnerLoop`) and publishes it; a neighbour's is taken from its
  published prediction, carried to ``t_c`` at its predicted velocity;
- for a pair at predicted distance ``D``, direction ``e = (y_i − y_j)/D`` and relative
  velocity ``v``, with ``D_s = D_CA,min + margin`` and ``a`` the braking acceleration each
  vehicle can count on: ``h = S(D) + e·v``, ``S = sign(D − D_s) √(4a|D − D_s|)``: ``h ≥ 0``
  says that both braking at ``a`` stop the pair before ``D_s``;
- ``ḣ ≥ −γ h`` is linear in the two accelerations; each follower takes half of it
  (``e·a_i ≥ R/2``, the other ``−e·a_j ≥ R/2``), and its acceleration is affine in its
  command (``y'' = C A² x + C A B u``);
- the command is the point nearest law (21)'s bounded command that meets every pair's
  half-plane, the input bound and the acceleration bound: a quadratic programme in the
  plane, solved exactly by its candidate vertices (:func:`nearest_feasible`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BarrierParams", "BarrierPlan", "pair_constraints", "nearest_feasible"]


@dataclass(frozen=True)
class BarrierParams:
    """One follower's braking barrier."""

    D_safe_m: float
    """``D_s = D_CA,min + margin``: the distance the barrier keeps at the predicted state, m."""
    accel_m_s2: float
    """``a``: the braking acceleration this vehicle takes on for each pair, m/s²."""
    gamma_per_s: float
    """``γ`` of ``ḣ ≥ −γ h``, 1/s."""
    accel_limit_m_s2: float | None
    """The vehicle's own bound on its acceleration (the autopilot's shaping), m/s²; the
    filtered command respects it, so that the acceleration the barrier asks for is the one
    flown."""

    def problems(self) -> list[str]:
        out = []
        if not self.D_safe_m > 0:
            out.append(f"barrier distance D_s must be > 0, got {self.D_safe_m:g}")
        if not self.accel_m_s2 > 0:
            out.append(f"barrier braking acceleration must be > 0, got {self.accel_m_s2:g}")
        if not self.gamma_per_s > 0:
            out.append(f"barrier rate gamma must be > 0, got {self.gamma_per_s:g}")
        return out


@dataclass(frozen=True)
class BarrierPlan:
    """A follower's predicted output at the time its latest command acts (published to the
    neighbours so that both ends of a pair see the same future)."""

    t_s: float
    y: np.ndarray
    vel: np.ndarray

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.y + self.vel * (t - self.t_s), self.vel


def pair_constraints(rel: np.ndarray, vrel: np.ndarray, b: BarrierParams, dt: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """This follower's half of each pair's barrier condition, as ``e_k · a_i ≥ r_k``.

    Parameters
    ----------
    rel, vrel : (K, p) arrays
        Own minus other: predicted positions and velocities at the acting time.
    b : BarrierParams
    dt : float
        Tick period (floors ``|S|`` so that the condition stays finite at ``D = D_s``).

    Returns
    -------
    e : (K, p) unit directions, r : (K,) bounds, h : (K,) barrier values, D : (K,) distances.
    """
    D = np.linalg.norm(rel, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.where(D[:, None] > 1e-9, rel / D[:, None], 0.0)
    a, Ds = b.accel_m_s2, b.D_safe_m
    gap = D - Ds
    S = np.sign(gap) * np.sqrt(4 * a * np.abs(gap))
    ev = np.einsum("kp,kp->k", e, vrel)
    h = S + ev
    perp2 = np.maximum(np.einsum("kp,kp->k", vrel, vrel) - ev * ev, 0.0)
    dS = 2 * a / np.maximum(np.abs(S), a * dt)
    with np.errstate(invalid="ignore", divide="ignore"):
        centripetal = np.where(D > 1e-9, perp2 / D, 0.0)
    R = -b.gamma_per_s * h - dS * ev - centripetal
    return e, 0.5 * R, h, D


def nearest_feasible(u0: np.ndarray, G: np.ndarray, c: np.ndarray,
                     disks: list[tuple[np.ndarray, float]], box: float | None
                     ) -> tuple[np.ndarray, bool]:
    """The point nearest ``u0`` with ``G u ≥ c`` (rows: the barrier's half-planes), inside
    every disk ``(centre, radius)`` and the box ``|u_k| ≤ box``; a 2-D problem solved
    exactly (the optimum is ``u0``, a projection onto one boundary or a vertex of two).

    Returns ``(u, feasible)``; when no point meets every half-plane inside the hard bounds
    (disks and box), the point of the hard bounds with the smallest worst violation of
    the half-planes among the candidates, and False.
    """
    u0 = np.asarray(u0, float)
    G = np.asarray(G, float).reshape(-1, 2)
    c = np.asarray(c, float).reshape(-1)
    lines_g, lines_c = [G], [c]
    if box is not None:
        E = np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]])
        lines_g.append(E)
        lines_c.append(np.full(4, -box))
    Lg, Lc = np.vstack(lines_g), np.concatenate(lines_c)
    nrm = np.linalg.norm(Lg, axis=1)
    keep = nrm > 1e-12
    Lg, Lc, nrm = Lg[keep], Lc[keep], nrm[keep]
    cands = [u0[None, :]]
    # projections onto each line g·u = c
    if len(Lg):
        t = (Lc - Lg @ u0) / (nrm * nrm)
        cands.append(u0[None, :] + t[:, None] * Lg)
        # vertices of two lines
        i, j = np.triu_indices(len(Lg), 1)
        det = Lg[i, 0] * Lg[j, 1] - Lg[i, 1] * Lg[j, 0]
        ok = np.abs(det) > 1e-12
        i, j, det = i[ok], j[ok], det[ok]
        x = (Lc[i] * Lg[j, 1] - Lg[i, 1] * Lc[j]) / det
        y = (Lg[i, 0] * Lc[j] - Lc[i] * Lg[j, 0]) / det
        cands.append(np.stack([x, y], axis=1))
    for ctr, rad in disks:
        ctr = np.asarray(ctr, float)
        w = u0 - ctr
        n = math.hypot(*w)
        cands.append((ctr + (w / n * rad if n > 1e-12 else np.array([rad, 0.0])))[None, :])
        for g, cc, gn in zip(Lg, Lc, nrm, strict=True):
            cands.append(_line_circle(g, cc, gn, ctr, rad))
            # the point of the disk that goes farthest into the half-plane
            cands.append((ctr + g / gn * rad)[None, :])
    for k in range(len(disks)):
        for m in range(k + 1, len(disks)):
            cands.append(_circle_circle(*disks[k], *disks[m]))
    P = np.vstack([q for q in cands if q.size])
    hard_ok = np.ones(len(P), bool)
    for ctr, rad in disks:
        hard_ok &= np.linalg.norm(P - np.asarray(ctr, float), axis=1) <= rad * (1 + 1e-9) + 1e-9
    if box is not None:
        hard_ok &= np.all(np.abs(P) <= box * (1 + 1e-9) + 1e-12, axis=1)
    if len(G):
        gn = np.linalg.norm(G, axis=1)
        gn = np.where(gn > 1e-12, gn, 1.0)
        viol = np.max((c[None, :] - P @ G.T) / gn[None, :], axis=1)
    else:
        viol = np.full(len(P), -np.inf)
    ok = hard_ok & (viol <= 1e-7)
    if ok.any():
        d = np.linalg.norm(P - u0, axis=1)
        d[~ok] = np.inf
        return P[int(np.argmin(d))].copy(), True
    if not hard_ok.any():
        return u0.copy(), False
    v = np.where(hard_ok, viol, np.inf)
    return P[int(np.argmin(v))].copy(), False


def _line_circle(g, cc, gn, ctr, rad) -> np.ndarray:
    """Where ``g·u = cc`` meets the circle (0, 1 or 2 points)."""
    n = g / gn
    dist = (cc - g @ ctr) / gn          # signed distance from the centre to the line along n
    if abs(dist) > rad:
        return np.zeros((0, 2))
    foot = ctr + n * dist
    half = math.sqrt(max(rad * rad - dist * dist, 0.0))
    tang = np.array([-n[1], n[0]])
    return np.stack([foot + tang * half, foot - tang * half])


def _circle_circle(c1, r1, c2, r2) -> np.ndarray:
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    d = float(np.linalg.norm(c2 - c1))
    if d < 1e-12 or d > r1 + r2 or d < abs(r1 - r2):
        return np.zeros((0, 2))
    a = (r1 * r1 - r2 * r2 + d * d) / (2 * d)
    hh = math.sqrt(max(r1 * r1 - a * a, 0.0))
    ex = (c2 - c1) / d
    mid = c1 + ex * a
    tang = np.array([-ex[1], ex[0]])
    return np.stack([mid + tang * hh, mid - tang * hh])
