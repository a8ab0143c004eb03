"""The paper's figures (Figs. 2–8) drawn from any :class:`~gfmav.run.RunData`.

Offline and live runs go through the same code. Figures are built on
:class:`matplotlib.figure.Figure` with an Agg canvas of their own, so nothing here touches
pyplot's global state or the process-wide backend.

Colours follow the paper: group 1 red, group 2 blue (further groups green, purple, ...);
followers of group 1 are squares, of group 2 circles; leaders are ``*``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from gfmav.run import LEADER_MEASURED, RunData

__all__ = ["draw_figures", "FIGURE_FILES", "distance_figure_name"]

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


def _new(figsize) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI)
    return path


def _fig_trajectories_3d(run: RunData) -> Figure:
    fig = _new((8.5, 7))
    ax = fig.add_subplot(projection="3d")
    style = _group_style(run)
    measured = _leader_measured(run)
    for j, g in enumerate(run.leader_group):
        c, _ = style[g]
        y0, z = run.y0[:, j], run.leader_alt_m[:, j]
        ax.plot(y0[:, 0], y0[:, 1], z, color=c, lw=1.0, ls="--", alpha=0.8)
        if measured is not None:
            ax.plot(measured[:, j, 0], measured[:, j, 1], z, color=c, lw=1.6, alpha=0.5)
        ax.scatter(y0[-1, 0], y0[-1, 1], z[-1], color=c, marker="*", s=180, depthshade=False,
                   edgecolor="k", linewidth=0.5)
    for g in run.groups():
        c, mk = style[g]
        idx = [i for i, h in enumerate(run.follower_group) if h == g]
        for i in idx:
            y, z = run.y[:, i], run.follower_alt_m[:, i]
            ax.plot(y[:, 0], y[:, 1], z, color=c, lw=1.0)
            ax.scatter(y[-1, 0], y[-1, 1], z[-1], color=c, marker=mk, s=45, depthshade=False,
                       edgecolor="k", linewidth=0.5)
        if len(idx) > 2:  # the final formation polygon
            ring = idx + idx[:1]
            ax.plot(run.y[-1, ring, 0], run.y[-1, ring, 1], run.follower_alt_m[-1, ring],
                    color=c, lw=0.8, alpha=0.6)
    ax.set_xlabel("$p_x$ (north) [m]")
    ax.set_ylabel("$p_y$ (east) [m]")
    ax.set_zlabel("altitude [m]")
    ax.set_title(f"Fig. 2 — 3-D trajectories, {run.mission}\n{_label(run)}, "
                 f"t = {run.t[0]:.3g}–{run.t[-1]:.3g} s")
    ax.legend(handles=_group_handles(run), loc="upper left", fontsize=8)
    return fig


def _leader_measured(run: RunData) -> np.ndarray | None:
    """(T, N, p) where the leader vehicles were (a live run), or None (the reference only)."""
    raw = run.extra.get(LEADER_MEASURED)
    if raw is None:
        return None
    a = np.array(raw, dtype=float)
    return a if a.shape == run.y0.shape else None


def _group_handles(run: RunData) -> list[Line2D]:
    style = _group_style(run)
    h = []
    for g in run.groups():
        c, mk = style[g]
        h.append(Line2D([], [], color=c, marker=mk, mec="k", mew=0.5, label=f"group {g} followers"))
        h.append(Line2D([], [], color=c, ls="--", marker="*", ms=12, mec="k", mew=0.5,
                        label=f"group {g} leader" + (" (reference)" if _leader_measured(run) is not None
                                                     else "")))
        if _leader_measured(run) is not None:
            h.append(Line2D([], [], color=c, lw=2.0, alpha=0.4, label=f"group {g} leader vehicle"))
    return h


def _fig_plan_view(run: RunData, compare: RunData | None) -> Figure:
    fig = _new((8, 7.5))
    ax = fig.add_subplot()
    style = _group_style(run)
    a_lab, b_lab = _labels(run, compare)
    for r, ls, alpha, lw in [(run, "-", 1.0, 1.1)] + (
            [(compare, ":", 0.9, 1.4)] if compare is not None else []):
        rstyle = {g: style.get(g, ("black", "o")) for g in r.groups()}
        measured = _leader_measured(r)
        for j, g in enumerate(r.leader_group):
            c, _ = rstyle[g]
            ax.plot(r.y0[:, j, 0], r.y0[:, j, 1], color=c, lw=lw * 0.8, ls="--" if r is run
                    else ":", alpha=0.7 * alpha)
            if measured is not None:
                ax.plot(measured[:, j, 0], measured[:, j, 1], color=c, lw=lw * 1.6, alpha=0.35)
            ax.plot(r.y0[-1, j, 0], r.y0[-1, j, 1], marker="*", ms=15, color=c, mec="k",
                    mew=0.5, ls="none", alpha=alpha)
        for i, g in enumerate(r.follower_group):
            c, mk = rstyle[g]
            ax.plot(r.y[:, i, 0], r.y[:, i, 1], color=c, lw=lw, ls=ls, alpha=alpha)
            ax.plot(r.y[-1, i, 0], r.y[-1, i, 1], marker=mk, ms=7, color=c, mec="k", mew=0.5,
                    ls="none", alpha=alpha)
    handles = _group_handles(run)
    if compare is not None:
        handles += [Line2D([], [], color="0.2", ls="-", label=a_lab),
                    Line2D([], [], color="0.2", ls=":", lw=1.4, label=b_lab)]
    ax.legend(handles=handles, fontsize=8, loc="best")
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
    return np.linalg.norm(run.y[:, i] - run.y[:, j], axis=1)


def _fig_distances(run: RunData, group: str, counterpart: RunData | None,
                   compare: RunData | None) -> Figure:
    fig = _new((9, 5.5))
    ax = fig.add_subplot()
    gp = run.group_pairs(group)
    pairs = [(run.follower_ids[a], run.follower_ids[b]) for a, b in gp]
    colours = [_PAIR_COLOURS[k % len(_PAIR_COLOURS)] for k in range(len(pairs))]
    a_lab, b_lab = _labels(run, compare)
    series = [(run, "-", 1.3, a_lab)]
    if counterpart is not None:
        series.append((counterpart, "--", 1.1, _label(counterpart)))
    if compare is not None:
        series.append((compare, ":", 1.6, b_lab))
    positive = []
    for r, ls, lw, _ in series:
        for (ids, c) in zip(pairs, colours, strict=True):
            D = _pair_distances(r, ids)
            if D is None:
                continue
            ax.plot(r.t, D, color=c, ls=ls, lw=lw)
            positive.append(D[D > 0])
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
    pair_handles = [Line2D([], [], color=c, label=f"{a}–{b}")
                    for (a, b), c in zip(pairs, colours, strict=True)]
    style_handles = [Line2D([], [], color="0.2", ls=ls, lw=lw, label=lab)
                     for _, ls, lw, lab in series] + limits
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
    """Norm per follower (log scale) on top, one panel per component below.

    ``t_runs`` is a list of ``(run, t, errors, linestyle)`` with errors ``(T, M, K)``."""
    K = len(comp_names)
    cols = 2 if K > 1 else 1
    rows = int(np.ceil(K / cols))
    fig = _new((10, 3.6 + 2.4 * rows))
    gs = fig.add_gridspec(rows + 1, cols, height_ratios=[1.5] + [1] * rows)
    ax_n = fig.add_subplot(gs[0, :])
    comp_axes = [fig.add_subplot(gs[1 + k // cols, k % cols], sharex=ax_n) for k in range(K)]
    colours = _follower_colours(run)
    positive = False
    for r, t, E, ls in t_runs:
        # a sample a live run does not have stays a gap (nansum alone would draw it as 0)
        norm = np.where(np.isnan(E).all(axis=2), np.nan, np.sqrt(np.nansum(E ** 2, axis=2)))
        for i in range(min(r.M, run.M)):
            c = colours[i]
            ax_n.plot(t, norm[:, i], color=c, ls=ls, lw=1.1)
            positive |= bool(np.any(norm[:, i] > 0))
            for k, ax in enumerate(comp_axes):
                if k < E.shape[2] and not np.all(np.isnan(E[:, i, k])):
                    ax.plot(t, E[:, i, k], color=c, ls=ls, lw=0.9)
    if positive:
        ax_n.set_yscale("log")
    ax_n.set_ylabel(norm_label)
    ax_n.grid(alpha=0.3)
    ax_n.set_title(title)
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


def draw_figures(run: RunData, out_dir: Path, counterpart: RunData | None = None,
                 compare: RunData | None = None) -> list[Path]:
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
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if len(run.t) == 0:
        raise ValueError("run has no samples to draw")
    written = [
        _save(_fig_trajectories_3d(run), out / FIGURE_FILES["fig2"]),
        _save(_fig_plan_view(run, compare), out / FIGURE_FILES["fig3"]),
    ]
    for g in run.groups():
        written.append(_save(_fig_distances(run, g, counterpart, compare),
                             out / distance_figure_name(g)))
    written += [
        _save(_fig_leader_observer(run), out / FIGURE_FILES["fig6"]),
        _save(_fig_state_observer(run), out / FIGURE_FILES["fig7"]),
        _save(_fig_tracking(run, compare), out / FIGURE_FILES["fig8"]),
    ]
    return written
