"""The summary of a run, the object ``gfmav simulate --json`` and ``gfmav demo --json`` print."""

from __future__ import annotations

import numpy as np

from gfmav.run import RunData

__all__ = ["metrics", "FINAL_WINDOW_S", "safety_events"]

FINAL_WINDOW_S = 5.0
""""Final" errors are maxima over the last 5 s of the horizon."""


def safety_events(run: RunData) -> list[dict]:
    """Every excursion of a safety pair out of ``(D_CA,min, D_CM,max)``: one event per
    entry into the violated region, with the pair, the time and the worst distance.

    The distances are taken in blocks of pairs (:meth:`RunData.pair_distance_chunks`), and
    only pairs that leave the band are walked sample by sample."""
    out = []
    for s, D in run.pair_distance_chunks():
        with np.errstate(invalid="ignore"):
            bad = (D <= run.D_CA_min) | (D >= run.D_CM_max)
        for c in np.flatnonzero(bad.any(axis=0)):
            out += _excursions(run, s + c, D[:, c], bad[:, c])
    return out


def _excursions(run: RunData, k: int, d: np.ndarray, bad: np.ndarray) -> list[dict]:
    i, j = run.pairs[k]
    starts = np.flatnonzero(bad & ~np.concatenate([[False], bad[:-1]]))
    ends = np.flatnonzero(bad & ~np.concatenate([bad[1:], [False]]))
    out = []
    for s, e in zip(starts, ends, strict=True):
        seg = d[s:e + 1]
        worst = float(seg.min() if seg.min() <= run.D_CA_min else seg.max())
        out.append({"pair": [run.follower_ids[i], run.follower_ids[j]],
                    "t_start_s": float(run.t[s]), "t_end_s": float(run.t[e]),
                    "kind": "collision" if worst <= run.D_CA_min else "connectivity",
                    "distance_m": worst})
    return out


def _finite(a: np.ndarray) -> np.ndarray:
    """The finite entries (a live run has gaps where a vehicle was silent)."""
    a = np.asarray(a, dtype=float)
    return a[np.isfinite(a)]


def _nanmax(a: np.ndarray) -> float | None:
    a = _finite(a)
    return float(a.max()) if a.size else None


def _nanmin(a: np.ndarray) -> float | None:
    a = _finite(a)
    return float(a.min()) if a.size else None


def metrics(run: RunData) -> dict:
    """``final_tracking_error_max``, ``leader_observer_error_final_max``,
    ``state_observer_error_final_max``, per-group ``min_distance``/``max_distance`` (same-group
    pairs, whole run), ``safety_violations`` (pair excursions out of the safe band) and
    ``wall_time_s``.

    Every figure is a finite number or None, never NaN; each None has its reason under
    ``missing`` (no finite sample: the agents were degraded or silent), and ``incomplete``
    counts the samples of the final window that had gaps.
    """
    last = run.t >= run.t[-1] - FINAL_WINDOW_S
    missing: dict[str, str] = {}
    groups = {}
    for g in run.groups():
        gp = run.group_pairs(g)
        if len(gp) == 0:
            groups[g] = {"min_distance": None, "max_distance": None}
            continue
        lo, hi = [], []
        for _, D in run.pair_distance_chunks(gp):
            D = _finite(D)
            if D.size:
                lo.append(float(D.min())), hi.append(float(D.max()))
        groups[g] = {"min_distance": min(lo) if lo else None,
                     "max_distance": max(hi) if hi else None}
        if groups[g]["min_distance"] is None:
            missing[f"groups.{g}"] = "no sample with every follower of the group measured"
    out = {}
    for key, series in (("final_tracking_error_max", run.tracking_error()),
                        ("leader_observer_error_final_max", run.leader_observer_error()),
                        ("state_observer_error_final_max", run.state_observer_error())):
        window = np.asarray(series, dtype=float)[last]
        out[key] = _nanmax(window)
        if out[key] is None:
            missing[key] = (f"no finite sample in the final {FINAL_WINDOW_S:g} s "
                            f"(the agents were degraded or silent)")
        gaps = int(np.count_nonzero(~np.isfinite(window)))
        if gaps and out[key] is not None:
            out.setdefault("incomplete", {})[key] = f"{gaps} of {window.size} final samples missing"
    out.update({
        "groups": groups,
        "safety_violations": len(safety_events(run)),
        "wall_time_s": float(run.wall_time_s),
    })
    if missing:
        out["missing"] = missing
    return out
