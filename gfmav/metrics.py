"""The summary of a run, the object ``gfmav simulate --json`` and ``gfmav demo --json`` print."""

from __future__ import annotations

import numpy as np

from gfmav.run import RunData

__all__ = ["metrics", "FINAL_WINDOW_S", "safety_events"]

FINAL_WINDOW_S = 5.0
""""Final" errors are maxima over the last 5 s of the horizon."""


def safety_events(run: RunData) -> list[dict]:
    """Every excursion of a safety pair out of ``(D_CA,min, D_CM,max)``: one event per
    entry into the violated region, with the pair, the time and the worst distance."""
    D = run.pair_distances()
    out = []
    for k, (i, j) in enumerate(run.pairs):
        with np.errstate(invalid="ignore"):
            bad = (D[:, k] <= run.D_CA_min) | (D[:, k] >= run.D_CM_max)
        starts = np.flatnonzero(bad & ~np.concatenate([[False], bad[:-1]]))
        for s in starts:
            e = s
            while e + 1 < len(bad) and bad[e + 1]:
                e += 1
            seg = D[s:e + 1, k]
            worst = float(seg.min() if seg.min() <= run.D_CA_min else seg.max())
            out.append({"pair": [run.follower_ids[i], run.follower_ids[j]],
                        "t_start_s": float(run.t[s]), "t_end_s": float(run.t[e]),
                        "kind": "collision" if worst <= run.D_CA_min else "connectivity",
                        "distance_m": worst})
    return out


def _nanmax(a: np.ndarray) -> float | None:
    """Maximum over the finite entries (a live run has gaps where a vehicle was silent)."""
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def metrics(run: RunData) -> dict:
    """``final_tracking_error_max``, ``leader_observer_error_final_max``,
    ``state_observer_error_final_max``, per-group ``min_distance``/``max_distance`` (same-group
    pairs, whole run), ``safety_violations`` (pair excursions out of the safe band) and
    ``wall_time_s``."""
    last = run.t >= run.t[-1] - FINAL_WINDOW_S
    groups = {}
    for g in run.groups():
        gp = run.group_pairs(g)
        if len(gp) == 0:
            groups[g] = {"min_distance": None, "max_distance": None}
            continue
        D = np.linalg.norm(run.y[:, gp[:, 0]] - run.y[:, gp[:, 1]], axis=2)
        groups[g] = {"min_distance": float(np.nanmin(D)), "max_distance": float(np.nanmax(D))}
    return {
        "final_tracking_error_max": _nanmax(run.tracking_error()[last]),
        "leader_observer_error_final_max": _nanmax(run.leader_observer_error()[last]),
        "state_observer_error_final_max": _nanmax(run.state_observer_error()[last]),
        "groups": groups,
        "safety_violations": len(safety_events(run)),
        "wall_time_s": float(run.wall_time_s),
    }
