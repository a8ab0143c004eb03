"""The paper's figures (Figs. 2–8) drawn from any :class:`~gfmav.run.RunData`.

Offline and live runs go through the same code. Figures are built on
:class:`matplotlib.figure.Figure` with an Agg canvas of their own, so nothing here touches
pyplot's global state or the process-wide backend.

Colours follow the paper: group 1 red, group 2 blue (further groups green, purple, ...);
followers of group 1 are squares, of group 2 circles; leaders are ``*``.

Figures stay readable and cheap for large swarms: a group of more than
:data:`LINES_MAX_PAIRS` pairs is drawn as an envelope of its pair distances (minimum,
maximum, 5–95 % band and median at every sample), more than :data:`LINES_MAX_FOLLOWERS`
followers as per-group error envelopes, legends name groups instead of agents, trajectories
of many followers are one line collection per group, and every time series longer than a
figure is wide is reduced to its minimum and maximum per pixel column (:func:`decimate`:
spikes survive). The layout is fixed (no layout engine), and :func:`draw_figures` can draw
in worker processes.
"""

from __future__ import annotations

import os
import re
import threading
import warnings
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from gfmav.run import LEADER_MEASURED, RunData

__all__ = ["draw_figures", "FigureDrawing", "FigureWorkers", "FIGURE_FILES", "distance_figure_name", "decimate",
           "LINES_MAX_PAIRS", "LINES_MAX_FOLLOWERS"]

LINES_MAX_PAIRS = 45
"""A group with more same-group pairs (more than 10 followers) gets a distance envelope."""
LINES_MAX_FOLLOWERS = 12
"""A run with more followers gets per-group error envelopes and group legends."""
COLUMNS = 1000
"""Time series are reduced to min/max pairs over this many columns (about the pixel width)."""

FIGURE_FILES = {
    "fig2": "fig2_trajectories_3d.png",
    "fig3": "fig3_plan_view.png",
    "fig6": "fig6_leader_observer_errors.png",
    "fig7": "fig7_state_observer_errors.png",
    "fig8": "fig8_tracking_errors.png",
}
"""File names of the figures that do not depend on the groups; see :func:`distance_figure_name`."""

_GROUP_COLOURS = ["tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown",
                  "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]
_GROUP_MARKERS = ["s", "o", "^", "D", "v", "P", "X", "<", ">", "h"]
_PAIR_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
                 "tab:pink", "tab:gray", "tab:olive", "tab:cyan"]
_DPI = 120


def distance_figure_name(group: str) -> str:
    """``fig4_distances_group<G>.png`` (the paper's Figs. 4 and 5, one per group)."""
    return f"fig4_distances_group{re.sub(r'[^A-Za-z0-9_-]', '_', str(group))}.png"


def _group_style(run: RunData) -> dict[str, tuple[str, str]]:
    return {g: (_GROUP_COLOURS[k % len(_GROUP_COLOURS)], _GROUP_MARKERS[k % len(_GROUP_MARKERS)])
            for k, g in enumerate(run.groups())}


def _follower_colours(run: RunData) -> list[tuple[float, float, float]]:
    """One colour per follower: a shade of its group's colour, darker for later members."""
    style = _group_style(run)
    out = []
    for i, g in enumerate(run.follower_group):
        members = [k for k, h in enumerate(run.follower_group) if h == g]
        n, pos = len(members), members.index(i)
        base = np.array(to_rgb(style.get(g, ("black", "o"))[0]))
        # from 35 % towards white (first member) to 35 % towards black (last member)
        s = 0.0 if n == 1 else -0.35 + 0.7 * pos / (n - 1)
        c = base + (1 - base) * (-s) if s < 0 else base * (1 - s)
        out.append(tuple(np.clip(c, 0, 1)))
    return out


def _label(run: RunData) -> str:
    law = "law (21), with safety" if run.safety else "law (5), no safety"
    return f"{run.source}: {law}"


def _labels(run: RunData, other: RunData | None) -> tuple[str, str]:
    a = _label(run)
    if other is None:
        return a, ""
    b = _label(other)
    if a == b:
        a, b = f"{a} [A]", f"{b} [B]"
    return a, b


def _new(figsize, right: float = 0.97, bottom: float = 0.09, top: float = 0.9,
         left: float = 0.09, hspace: float = 0.35) -> Figure:
    """A figure with fixed margins: the layout engines cost seconds on large figures."""
    fig = Figure(figsize=figsize)
    fig.subplots_adjust(left=left, right=right, bottom=bottom, top=top, hspace=hspace,
                        wspace=0.22)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI)
    return path


def decimate(t: np.ndarray, Y: np.ndarray, columns: int = COLUMNS) -> tuple[np.ndarray, np.ndarray]:
    """``t`` (T,) and ``Y`` (T, ...) reduced to at most ``2 * columns`` samples: in each of
    ``columns`` equal blocks of samples, the minimum and the maximum of every series (NaN
    ignored; an all-NaN block stays NaN), at the block's first and last time. Drawn as a
    line, this covers the pixels the full series covers; series no longer than
    ``2 * columns`` are returned as they are."""
    t, Y = np.asarray(t, dtype=float), np.asarray(Y, dtype=float)
    T = len(t)
    if T <= 2 * columns:
        return t, Y
    size = -(-T // columns)
    nb = -(-T // size)
    pad = nb * size - T
    Yp = np.concatenate([Y, np.full((pad, *Y.shape[1:]), np.nan)]) if pad else Y
    blocks = Yp.reshape(nb, size, *Y.shape[1:])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks stay NaN
        lo, hi = np.nanmin(blocks, axis=1), np.nanmax(blocks, axis=1)
    first = t[::size]
    last = t[np.minimum(np.arange(1, nb + 1) * size, T) - 1]
    t2 = np.empty(2 * nb)
    t2[0::2], t2[1::2] = first, last
    out = np.empty((2 * nb, *Y.shape[1:]))
    out[0::2], out[1::2] = lo, hi
    return t2, out


def _path_columns(Y: np.ndarray, columns: int = 2 * COLUMNS) -> np.ndarray:
    """A trajectory (T, A, 2) thinned to at most ``columns`` samples (plan and 3-D views:
    a path is smooth at the sample rate, so every k-th sample keeps its shape)."""
    step = max(1, -(-len(Y) // columns))
    return Y if step == 1 else np.concatenate([Y[::step], Y[-1:]])


def _group_members(run: RunData) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {g: [] for g in run.groups()}
    for i, g in enumerate(run.follower_group):
        out.setdefault(g, []).append(i)
    return out


def _fig_trajectories_3d(run: RunData) -> Figure:
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    fig = _new((8.5, 7), left=0.02, right=0.95, bottom=0.04, top=0.9)
    ax = fig.add_subplot(projection="3d")
    style = _group_style(run)
    measured = _leader_measured(run)
    y0s, y_path = _path_columns(run.y0), _path_columns(run.y)
    z0s, z_path = _path_columns(run.leader_alt_m), _path_columns(run.follower_alt_m)
    for j, g in enumerate(run.leader_group):
        c, _ = style[g]
        ax.plot(y0s[:, j, 0], y0s[:, j, 1], z0s[:, j], color=c, lw=1.0, ls="--", alpha=0.8)
        if measured is not None:
            ms = _path_columns(measured)
            ax.plot(ms[:, j, 0], ms[:, j, 1], z0s[:, j], color=c, lw=1.6, alpha=0.5)
        ax.scatter(run.y0[-1, j, 0], run.y0[-1, j, 1], run.leader_alt_m[-1, j], color=c,
                   marker="*", s=180, depthshade=False, edgecolor="k", linewidth=0.5)
    for g, idx in _group_members(run).items():
        c, mk = style[g]
        if not idx:
            continue
        many = len(idx) > LINES_MAX_FOLLOWERS
        segs = np.stack([y_path[:, idx, 0], y_path[:, idx, 1], z_path[:, idx]], axis=2)
        ax.add_collection3d(Line3DCollection(segs.transpose(1, 0, 2), colors=c,
                                             linewidths=0.4 if many else 1.0,
                                             alpha=0.5 if many else 1.0))
        ax.scatter(run.y[-1, idx, 0], run.y[-1, idx, 1], run.follower_alt_m[-1, idx], color=c,
                   marker=mk, s=8 if many else 45, depthshade=False, edgecolor="k",
                   linewidth=0.2 if many else 0.5)
        if 2 < len(idx) <= LINES_MAX_FOLLOWERS:  # the final formation polygon
            ring = idx + idx[:1]
            ax.plot(run.y[-1, ring, 0], run.y[-1, ring, 1], run.follower_alt_m[-1, ring],
                    color=c, lw=0.8, alpha=0.6)
    pts = np.concatenate([run.y.reshape(-1, run.y.shape[2]), run.y0.reshape(-1, run.y0.shape[2])])
    alt = np.concatenate([run.follower_alt_m.ravel(), run.leader_alt_m.ravel()])
    _set_limits(ax.set_xlim, pts[:, 0]), _set_limits(ax.set_ylim, pts[:, 1])
    _set_limits(ax.set_zlim, alt)
    ax.set_xlabel("$p_x$ (north) [m]")
    ax.set_ylabel("$p_y$ (east) [m]")
    ax.set_zlabel("altitude [m]")
    ax.set_title(f"Fig. 2 — 3-D trajectories, {run.mission}\n{_label(run)}, "
                 f"t = {run.t[0]:.3g}–{run.t[-1]:.3g} s")
    ax.legend(handles=_group_handles(run), loc="upper left", fontsize=8)
    return fig


def _set_limits(setter, values: np.ndarray) -> None:
    """Axis limits around the finite values (collections do not autoscale a 3-D axis)."""
    v = values[np.isfinite(values)]
    if v.size:
        lo, hi = float(v.min()), float(v.max())
        pad = 0.05 * (hi - lo) or 1.0
        setter(lo - pad, hi + pad)


def _leader_measured(run: RunData) -> np.ndarray | None:
    """(T, N, p) where the leader vehicles were (a live run), or None (the reference only)."""
    raw = run.extra.get(LEADER_MEASURED)
    if raw is None:
        return None
    a = np.array(raw, dtype=float)
    return a if a.shape == run.y0.shape else None


LEGEND_GROUPS = 8
"""Groups named in a legend; further groups are counted in one entry."""


def _group_handles(run: RunData) -> list[Line2D]:
    style = _group_style(run)
    live = _leader_measured(run) is not None
    h = []
    groups = run.groups()
    for g in groups[:LEGEND_GROUPS]:
        c, mk = style[g]
        h.append(Line2D([], [], color=c, marker=mk, mec="k", mew=0.5, label=f"group {g} followers"))
        h.append(Line2D([], [], color=c, ls="--", marker="*", ms=12, mec="k", mew=0.5,
                        label=f"group {g} leader" + (" (reference)" if live else "")))
        if live:
            h.append(Line2D([], [], color=c, lw=2.0, alpha=0.4, label=f"group {g} leader vehicle"))
    if len(groups) > LEGEND_GROUPS:
        h.append(Line2D([], [], ls="none", label=f"+ {len(groups) - LEGEND_GROUPS} more groups "
                                                  f"({run.M} followers in all)"))
    return h


def _fig_plan_view(run: RunData, compare: RunData | None) -> Figure:
    fig = _new((8, 7.5), top=0.91)
    ax = fig.add_subplot()
    style = _group_style(run)
    a_lab, b_lab = _labels(run, compare)
    for r, ls, alpha, lw in [(run, "-", 1.0, 1.1)] + (
            [(compare, ":", 0.9, 1.4)] if compare is not None else []):
        rstyle = {g: style.get(g, ("black", "o")) for g in r.groups()}
        measured = _leader_measured(r)
        y0s = _path_columns(r.y0)
        for j, g in enumerate(r.leader_group):
            c, _ = rstyle[g]
            ax.plot(y0s[:, j, 0], y0s[:, j, 1], color=c, lw=lw * 0.8, ls="--" if r is run
                    else ":", alpha=0.7 * alpha)
            if measured is not None:
                ms = _path_columns(measured)
                ax.plot(ms[:, j, 0], ms[:, j, 1], color=c, lw=lw * 1.6, alpha=0.35)
            ax.plot(r.y0[-1, j, 0], r.y0[-1, j, 1], marker="*", ms=15, color=c, mec="k",
                    mew=0.5, ls="none", alpha=alpha)
        paths = _path_columns(r.y)
        for g, idx in _group_members(r).items():
            c, mk = rstyle[g]
            if not idx:
                continue
            many = len(idx) > LINES_MAX_FOLLOWERS
            ax.add_collection(LineCollection(paths[:, idx].transpose(1, 0, 2), colors=c,
                                             linestyles=ls, linewidths=0.4 if many else lw,
                                             alpha=0.5 * alpha if many else alpha))
            ax.plot(r.y[-1, idx, 0], r.y[-1, idx, 1], marker=mk, ms=3 if many else 7, color=c,
                    mec="k", mew=0.2 if many else 0.5, ls="none", alpha=alpha)
    ax.autoscale_view()
    handles = _group_handles(run)
    if compare is not None:
        handles += [Line2D([], [], color="0.2", ls="-", label=a_lab),
                    Line2D([], [], color="0.2", ls=":", lw=1.4, label=b_lab)]
    ax.legend(handles=handles, fontsize=8, loc="best" if run.M <= LINES_MAX_FOLLOWERS
              else "upper right")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_xlabel("$p_x$ (north) [m]")
    ax.set_ylabel("$p_y$ (east) [m]")
    ax.set_title(f"Fig. 3 — plan view, {run.mission}\n{_label(run)}")
    return fig


def _pair_distances(run: RunData, ids: tuple[str, str]) -> np.ndarray | None:
    try:
        i, j = run.follower_ids.index(ids[0]), run.follower_ids.index(ids[1])
    except ValueError:
        return None
    # three-dimensional where the followers flew altitude slots (RunData.pair_distance_chunks)
    return next(run.pair_distance_chunks(np.array([[i, j]])))[1][:, 0]


def _group_distances(run: RunData, group: str) -> np.ndarray:
    """(T, P_g) distances of every same-group pair of ``group`` in ``run``."""
    gp = run.group_pairs(group)
    if not len(gp):
        return np.zeros((len(run.t), 0))
    return np.concatenate([D for _, D in run.pair_distance_chunks(gp)], axis=1)


def _envelope(ax, t: np.ndarray, V: np.ndarray, colour, ls: str, label: str | None,
              log: bool = False) -> np.ndarray:
    """The spread of many series ``V`` (T, S) at every sample: minimum and maximum (thin
    lines, exact per pixel column), the 5–95 % band (shaded, on at most :data:`COLUMNS`
    samples) and the median. Returns the values drawn, for the axis limits."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # samples where every series is NaN
        lo, hi = np.nanmin(V, axis=1), np.nanmax(V, axis=1)
        step = max(1, -(-len(t) // COLUMNS))
        tb, Vb = t[::step], V[::step]
        q = (np.percentile(Vb, [5, 50, 95], axis=1) if np.isfinite(Vb).all()
             else np.nanpercentile(Vb, [5, 50, 95], axis=1))
    td, ext = decimate(t, np.stack([lo, hi], axis=1))
    ax.plot(td, ext[:, 0], color=colour, ls=ls, lw=0.8)
    ax.plot(td, ext[:, 1], color=colour, ls=ls, lw=0.8)
    ax.fill_between(tb, q[0], q[2], color=colour, alpha=0.25, lw=0)
    ax.plot(tb, q[1], color=colour, ls=ls, lw=1.4, label=label)
    return ext[np.isfinite(ext) & ((ext > 0) if log else True)]


def _fig_distances(run: RunData, group: str, counterpart: RunData | None,
                   compare: RunData | None) -> Figure:
    fig = _new((9, 5.5), right=0.72, top=0.92)
    ax = fig.add_subplot()
    gp = run.group_pairs(group)
    envelope = len(gp) > LINES_MAX_PAIRS
    pairs = [(run.follower_ids[a], run.follower_ids[b]) for a, b in gp]
    colours = [_PAIR_COLOURS[k % len(_PAIR_COLOURS)] for k in range(len(pairs))]
    a_lab, b_lab = _labels(run, compare)
    series = [(run, "-", 1.3, a_lab, "tab:blue")]
    if counterpart is not None:
        series.append((counterpart, "--", 1.1, _label(counterpart), "tab:orange"))
    if compare is not None:
        series.append((compare, ":", 1.6, b_lab, "tab:green"))
    positive = []
    for r, ls, lw, _, env_colour in series:
        if envelope:
            if group in r.groups():
                positive.append(_envelope(ax, r.t, _group_distances(r, group), env_colour, ls,
                                          None, log=True))
            continue
        for (ids, c) in zip(pairs, colours, strict=True):
            D = _pair_distances(r, ids)
            if D is None:
                continue
            td, Dd = decimate(r.t, D)
            ax.plot(td, Dd, color=c, ls=ls, lw=lw)
            positive.append(Dd[Dd > 0])
    limits = [Line2D([], [], color="k", ls="-.", lw=1.0,
                     label=f"$D_{{CA,\\min}}$ = {run.D_CA_min:g} m, $D_{{CM,\\max}}$ = "
                           f"{run.D_CM_max:g} m")]
    ax.axhline(run.D_CA_min, color="k", ls="-.", lw=1.0)
    ax.axhline(run.D_CM_max, color="k", ls="-.", lw=1.0)
    vals = np.concatenate(positive) if positive else np.array([])
    if vals.size:
        ax.set_yscale("log")  # both limits, 0.65 m and 55 m, stay readable
        lo = min(vals.min(), run.D_CA_min) / 1.5
        hi = max(vals.max(), run.D_CM_max) * 1.5
        ax.set_ylim(lo, hi)
    else:
        ax.text(0.5, 0.5, f"group {group} has fewer than two followers: no pairs",
                ha="center", va="center", transform=ax.transAxes)
    if envelope:
        style_handles = [h for _, ls, _, lab, c in series for h in (
            Line2D([], [], color=c, ls=ls, lw=1.4, label=f"{lab}:\nmedian"),
            Line2D([], [], color=c, lw=6, alpha=0.25, label="5–95 % of pairs"),
            Line2D([], [], color=c, ls=ls, lw=0.8, label="min / max"))] + limits
        ax.text(1.01, 1.0, f"{len(gp)} pairs of {len(np.unique(gp))} followers\n"
                f"(an envelope: more than {LINES_MAX_PAIRS} pairs)", transform=ax.transAxes,
                fontsize=8, va="top")
    else:
        pair_handles = [Line2D([], [], color=c, label=f"{a}–{b}")
                        for (a, b), c in zip(pairs, colours, strict=True)]
        style_handles = [Line2D([], [], color="0.2", ls=ls, lw=lw, label=lab)
                         for _, ls, lw, lab, _ in series] + limits
        if pair_handles:
            first = ax.legend(handles=pair_handles, title="pair", fontsize=8, title_fontsize=8,
                              loc="upper left", bbox_to_anchor=(1.01, 1.0))
            ax.add_artist(first)
    ax.legend(handles=style_handles, fontsize=8, loc="lower left", bbox_to_anchor=(1.01, 0.0))
    ax.grid(alpha=0.3, which="both")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance $\\|y_i - y_j\\|$ [m]")
    # The paper draws group one in its Fig. 4 and group two in its Fig. 5.
    n = {0: "Fig. 4", 1: "Fig. 5"}.get(run.groups().index(group), "Figs. 4–5")
    ax.set_title(f"{n} — distances between the followers of group {group}")
    return fig


def _error_figure(title: str, t_runs, norm_label: str, comp_names: list[str], comp_unit: str,
                  run: RunData, extra_label: str | None) -> Figure:
    """Norm per follower (log scale) on top, one panel per component below; for more than
    :data:`LINES_MAX_FOLLOWERS` followers, one envelope per group instead of a line each.

    ``t_runs`` is a list of ``(run, t, errors, linestyle)`` with errors ``(T, M, K)``."""
    K = len(comp_names)
    cols = 2 if K > 1 else 1
    rows = int(np.ceil(K / cols))
    fig = _new((10, 3.6 + 2.4 * rows), top=0.94, bottom=0.07, left=0.1)
    gs = fig.add_gridspec(rows + 1, cols, height_ratios=[1.5] + [1] * rows)
    ax_n = fig.add_subplot(gs[0, :])
    comp_axes = [fig.add_subplot(gs[1 + k // cols, k % cols], sharex=ax_n) for k in range(K)]
    many = run.M > LINES_MAX_FOLLOWERS
    colours = _follower_colours(run)
    style = _group_style(run)
    positive = False
    for r, t, E, ls in t_runs:
        # a sample a live run does not have stays a gap (nansum alone would draw it as 0)
        norm = np.where(np.isnan(E).all(axis=2), np.nan, np.sqrt(np.nansum(E ** 2, axis=2)))
        if many:
            for g, idx in _group_members(r).items():
                if not idx:
                    continue
                c = style.get(g, ("black", "o"))[0]
                positive |= bool(_envelope(ax_n, t, norm[:, idx], c, ls, None, log=True).size)
                for k, ax in enumerate(comp_axes):
                    if k < E.shape[2] and not np.all(np.isnan(E[:, idx, k])):
                        _envelope(ax, t, E[:, idx, k], c, ls, None)
            continue
        td, nd = decimate(t, norm)
        for i in range(min(r.M, run.M)):
            c = colours[i]
            ax_n.plot(td, nd[:, i], color=c, ls=ls, lw=1.1)
            positive |= bool(np.any(nd[:, i] > 0))
        for k, ax in enumerate(comp_axes):
            if k >= E.shape[2]:
                continue
            te, Ek = decimate(t, E[:, :, k])
            for i in range(min(r.M, run.M)):
                if not np.all(np.isnan(Ek[:, i])):
                    ax.plot(te, Ek[:, i], color=colours[i], ls=ls, lw=0.9)
    if positive:
        ax_n.set_yscale("log")
    ax_n.set_ylabel(norm_label)
    ax_n.grid(alpha=0.3)
    ax_n.set_title(title)
    if many:
        groups = run.groups()
        handles = [Line2D([], [], color=style[g][0], lw=1.4,
                          label=f"group {g}: median, 5–95 % band, min/max")
                   for g in groups[:LEGEND_GROUPS]]
        if len(groups) > LEGEND_GROUPS:
            handles.append(Line2D([], [], ls="none",
                                  label=f"+ {len(groups) - LEGEND_GROUPS} more groups"))
    else:
        handles = [Line2D([], [], color=colours[i], label=f"follower {fid} (group {g})")
                   for i, (fid, g) in enumerate(zip(run.follower_ids, run.follower_group,
                                                     strict=True))]
    if extra_label is not None:
        handles += [Line2D([], [], color="0.2", ls=ls, label=lab) for lab, ls in extra_label]
    ax_n.legend(handles=handles, fontsize=7, ncol=2, loc="upper right")
    for k, ax in enumerate(comp_axes):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"{comp_names[k]} {comp_unit}".strip(), fontsize=9)
        ax.grid(alpha=0.3)
    for ax in comp_axes[-cols:] or [ax_n]:
        ax.set_xlabel("t [s]")
    return fig


def _output_names(p: int) -> list[str]:
    return ["north", "east"] if p == 2 else [f"[{k + 1}]" for k in range(p)]


def _tracking_components(r: RunData) -> np.ndarray:
    return r.y - r.h_y - r.y0[:, r.leader_index()]


def _fig_leader_observer(run: RunData) -> Figure:
    E = run.eta - run.x0[:, run.leader_index()]
    names = [f"$(\\hat\\eta_i - x_{{0g}})_{{{k + 1}}}$" for k in range(E.shape[2])]
    return _error_figure(
        f"Fig. 6 — leader-observer errors, {_label(run)}", [(run, run.t, E, "-")],
        "$\\|\\hat\\eta_i - x_{0g}\\|$ [leader state units]", names, "", run, None)


def _fig_state_observer(run: RunData) -> Figure:
    E = run.xhat - run.x
    names = [f"$(\\hat x_i - x_i)_{{{k + 1}}}$" for k in range(E.shape[2])]
    return _error_figure(
        f"Fig. 7 — state-observer errors, {_label(run)}", [(run, run.t, E, "-")],
        "$\\|\\hat x_i - x_i\\|$ [follower state units]", names, "", run, None)


def _fig_tracking(run: RunData, compare: RunData | None) -> Figure:
    series = [(run, run.t, _tracking_components(run), "-")]
    legend = None
    if compare is not None:
        series.append((compare, compare.t, _tracking_components(compare), ":"))
        a, b = _labels(run, compare)
        legend = [(a, "-"), (b, ":")]
    names = [f"$y_i - h_{{yi}} - y_{{0g}}$, {n}" for n in _output_names(run.y.shape[2])]
    return _error_figure(
        f"Fig. 8 — output formation tracking errors, {_label(run)}", series,
        "$\\|y_i - h_{yi} - y_{0g}\\|$ [m]", names, "[m]", run, legend)


def _jobs(run: RunData, out: Path) -> list[tuple[str, str | None, Path]]:
    """Every figure of ``run`` as ``(kind, group, file)``, in the order they are listed."""
    return ([("fig2", None, out / FIGURE_FILES["fig2"]), ("fig3", None, out / FIGURE_FILES["fig3"])]
            + [("fig4", g, out / distance_figure_name(g)) for g in run.groups()]
            + [(k, None, out / FIGURE_FILES[k]) for k in ("fig6", "fig7", "fig8")])


def _draw(job, runs) -> Path:
    kind, group, path = job
    run, counterpart, compare = runs
    fig = {"fig2": lambda: _fig_trajectories_3d(run),
           "fig3": lambda: _fig_plan_view(run, compare),
           "fig4": lambda: _fig_distances(run, group, counterpart, compare),
           "fig6": lambda: _fig_leader_observer(run),
           "fig7": lambda: _fig_state_observer(run),
           "fig8": lambda: _fig_tracking(run, compare)}[kind]()
    return _save(fig, path)


_FORKED: tuple | None = None
"""The runs a forked figure worker draws from (inherited, never pickled)."""
SEND_LIMIT_BYTES = 64 << 20
"""Runs up to this size are sent to workers started in advance; larger ones are inherited
by workers forked when they are known."""


def _draw_forked(job) -> Path:
    return _draw(job, _FORKED)


def _draw_sent(job, runs) -> Path:
    return _draw(job, runs)


def _warm() -> None:
    """A worker's first figure costs its imports, font loading and the parsing of the
    mathematical labels; pay them while the caller still simulates."""
    import io

    fig = _new((4, 3))
    ax = fig.add_subplot()
    ax.plot([0.0, 1.0], [1e-16, 1e4])
    ax.set_yscale("log")  # every power-of-ten tick label an error figure can show
    ax.set_ylabel("$\\|y_i - y_j\\|$ $\\hat\\eta_i$ $x_{0g}$ $D_{CA,\\min}$")
    fig.savefig(io.BytesIO(), dpi=_DPI)  # the text caches are per resolution


def _fork_ok() -> bool:
    """Forking is only safe while this process runs a single thread."""
    import multiprocessing

    return threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()


class FigureWorkers:
    """Figure-drawing processes started before the run exists (they load matplotlib and
    warm its caches meanwhile); hand them to :class:`FigureDrawing`. A context manager."""

    def __init__(self, workers: int | None = None):
        workers = min(4, os.cpu_count() or 1) if workers is None else workers
        self.pool = None
        if workers > 1 and _fork_ok():
            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("fork"),
                                            initializer=_warm)
            self.pool.submit(int)  # a first task launches the workers (all at once: fork)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None

    def __enter__(self) -> FigureWorkers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _nbytes(runs) -> int:
    return sum(a.nbytes for r in runs if r is not None for a in vars(r).values()
               if isinstance(a, np.ndarray))


class FigureDrawing:
    """Figures being drawn, in worker processes when that pays, while the caller goes on;
    :meth:`result` waits and returns the files. See :func:`draw_figures`."""

    def __init__(self, run: RunData, out_dir: Path, counterpart: RunData | None = None,
                 compare: RunData | None = None, workers: int | None = None,
                 started: FigureWorkers | None = None):
        global _FORKED
        if len(run.t) == 0:
            raise ValueError("run has no samples to draw")
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self._jobs = _jobs(run, self.out)
        self._runs = (run, counterpart, compare)
        workers = min(len(self._jobs), os.cpu_count() or 1) if workers is None else workers
        self._pool, self._own = None, False
        # the slow figures first, so the pool ends together
        order = sorted(range(len(self._jobs)), key=lambda k: self._jobs[k][0] != "fig4")
        if started is not None and started.pool is not None \
                and _nbytes(self._runs) <= SEND_LIMIT_BYTES:
            self._pool = started.pool
            self._futures = {k: self._pool.submit(_draw_sent, self._jobs[k], self._runs)
                             for k in order}
        elif workers > 1 and _fork_ok():
            if started is not None:
                started.close()  # a large run: workers that inherit it instead
            # forked workers share the runs' memory instead of receiving a copy
            _FORKED = self._runs
            self._pool, self._own = ProcessPoolExecutor(
                max_workers=workers, mp_context=get_context("fork")), True
            self._futures = {k: self._pool.submit(_draw_forked, self._jobs[k]) for k in order}

    def result(self) -> list[Path]:
        """The files written, in the documented order; re-raises a worker's error."""
        global _FORKED
        if self._pool is None:
            return [_draw(job, self._runs) for job in self._jobs]
        try:
            return [self._futures[k].result() for k in range(len(self._jobs))]
        finally:
            if self._own:
                self._pool.shutdown(cancel_futures=True)
                _FORKED = None
            self._pool = None


def draw_figures(run: RunData, out_dir: Path, counterpart: RunData | None = None,
                 compare: RunData | None = None, workers: int | None = None) -> list[Path]:
    """Draw the paper's Figs. 2–8 for ``run`` into ``out_dir`` and return the files written.

    Parameters
    ----------
    run : RunData
        The run to draw.
    out_dir : Path
        Created if missing. Files: ``fig2_trajectories_3d.png``, ``fig3_plan_view.png``,
        ``fig4_distances_group<G>.png`` (one per group), ``fig6_leader_observer_errors.png``,
        ``fig7_state_observer_errors.png``, ``fig8_tracking_errors.png``.
    counterpart : RunData, optional
        The same mission under the other law (e.g. law (5) for a law (21) run): drawn
        dashed on the distance figures, as in the paper's Figs. 4 and 5.
    compare : RunData, optional
        A second run of the same mission (e.g. a live run and its offline twin): overlaid
        dotted on the plan view, the distance figures and the tracking errors.
    workers : int, optional
        Processes drawing in parallel (default: one per core, at most one per figure;
        1 draws here). Use :class:`FigureDrawing` to go on while they draw.
    """
    return FigureDrawing(run, out_dir, counterpart, compare, workers).result()
