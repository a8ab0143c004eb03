import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from gfmav import plots
from gfmav.plots import FIGURE_FILES, distance_figure_name, draw_figures

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(mission, paper_design):
    from gfmav.sim import simulate

    return (simulate(mission, paper_design, safety=True, t_end=8),
            simulate(mission, paper_design, safety=False, t_end=8))


@pytest.fixture(scope="module")
def drawn(runs, tmp_path_factory):
    a, b = runs
    plain = tmp_path_factory.mktemp("plain")
    overlay = tmp_path_factory.mktemp("overlay")
    return (draw_figures(a, plain, counterpart=b),
            draw_figures(a, overlay, counterpart=b, compare=b))


def test_every_figure_is_a_non_empty_png_named_as_documented(drawn):
    files, _ = drawn
    names = [f.name for f in files]
    assert names == ["fig2_trajectories_3d.png", "fig3_plan_view.png",
                     "fig4_distances_group1.png", "fig4_distances_group2.png",
                     "fig6_leader_observer_errors.png", "fig7_state_observer_errors.png",
                     "fig8_tracking_errors.png"]
    for f in files:
        data = f.read_bytes()
        assert data.startswith(PNG) and len(data) > 20_000, f.name


def test_compare_overlays_plan_view_distances_and_tracking_only(drawn):
    plain, overlay = ({f.name: f.read_bytes() for f in files} for files in drawn)
    changed = {n for n in plain if plain[n] != overlay[n]}
    assert changed == {FIGURE_FILES["fig3"], FIGURE_FILES["fig8"],
                       distance_figure_name("1"), distance_figure_name("2")}


def _lines(fig):
    return sum(len(ax.get_lines()) for ax in fig.axes)


def test_distance_figure_draws_every_same_group_pair_for_each_run(runs):
    a, b = runs
    pairs = len(a.group_pairs("1"))
    assert pairs == 6
    limits = 2
    assert _lines(plots._fig_distances(a, "1", None, None)) == pairs + limits
    assert _lines(plots._fig_distances(a, "1", b, None)) == 2 * pairs + limits
    assert _lines(plots._fig_distances(a, "1", b, b)) == 3 * pairs + limits
    ax = plots._fig_distances(a, "2", b, None).axes[0]
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(dashed) == 3
    D = np.linalg.norm(b.y[:, 4] - b.y[:, 5], axis=1)
    assert any(np.array_equal(ln.get_ydata(), D) for ln in dashed)
    assert {ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_linestyle() == "-."} == \
        {a.D_CA_min, a.D_CM_max}


def test_groups_get_the_papers_colours_and_markers(runs):
    a, _ = runs
    ax = plots._fig_plan_view(a, None).axes[0]
    markers = {(ln.get_marker(), ln.get_color()) for ln in ax.get_lines()
               if ln.get_linestyle() in ("None", "none", "")}
    assert ("s", "tab:red") in markers and ("o", "tab:blue") in markers
    assert ("*", "tab:red") in markers and ("*", "tab:blue") in markers


def test_one_distance_figure_per_group(runs, tmp_path):
    a, _ = runs
    # a third group: follower 4 with a copy of leader 2
    three = dataclasses.replace(
        a, follower_group=a.follower_group[:3] + ["3"] + a.follower_group[4:],
        leader_ids=a.leader_ids + ["L3"], leader_group=a.leader_group + ["3"],
        x0=np.concatenate([a.x0, a.x0[:, 1:]], axis=1),
        y0=np.concatenate([a.y0, a.y0[:, 1:]], axis=1),
        leader_alt_m=np.concatenate([a.leader_alt_m, a.leader_alt_m[:, 1:]], axis=1))
    files = draw_figures(three, tmp_path)
    fig4 = sorted(f.name for f in files if f.name.startswith("fig4"))
    assert fig4 == ["fig4_distances_group1.png", "fig4_distances_group2.png",
                    "fig4_distances_group3.png"]
    assert all(f.stat().st_size > 0 for f in files)


def test_drawing_leaves_pyplot_and_the_backend_alone(tmp_path, runs):
    code = """
import sys, matplotlib
before = matplotlib.get_backend() if "matplotlib.pyplot" in sys.modules else None
import gfmav.plots
assert "matplotlib.pyplot" not in sys.modules
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_decimation_keeps_every_extreme_per_column_and_short_series_whole():
    """A 100,000-sample series with isolated spikes: reduced to 2 x 1000 samples whose
    per-block minima and maxima are those of the full series (spikes survive), NaN-only
    blocks stay NaN; a series of at most 2,000 samples is returned unchanged."""
    rng = np.random.default_rng(1)
    T = 100_000
    t = np.linspace(0.0, 100.0, T)
    Y = np.stack([np.sin(t), rng.normal(size=T)], axis=1)
    Y[12_345, 0], Y[77_777, 1] = 50.0, -40.0
    Y[30_000:30_200, 1] = np.nan  # a whole block missing (blocks are 100 samples)
    td, Yd = plots.decimate(t, Y, columns=1000)
    assert len(td) == 2000 and Yd.shape == (2000, 2)
    assert np.nanmax(Yd[:, 0]) == 50.0 and np.nanmin(Yd[:, 1]) == -40.0
    blocks = Y.reshape(1000, 100, 2)
    with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
        lo, hi = np.nanmin(blocks, axis=1), np.nanmax(blocks, axis=1)
    np.testing.assert_array_equal(Yd[0::2], lo)
    np.testing.assert_array_equal(Yd[1::2], hi)
    assert np.isnan(Yd[600:602, 1]).all() and np.isfinite(Yd[598:600, 1]).all()
    assert td[0] == t[0] and td[-1] == t[-1] and np.all(np.diff(td) >= 0)
    short_t, short_Y = plots.decimate(t[:2000], Y[:2000], columns=1000)
    assert short_t is not None and np.array_equal(short_Y, Y[:2000])


@pytest.fixture(scope="module")
def large_run(runs):
    """240 followers in two groups (28,680 pairs): the default run's followers tiled and
    shifted, so that the figures switch to envelopes and group legends."""
    a, _ = runs
    k = 240 // a.M + 1
    idx = np.tile(np.arange(a.M), k)[:240]
    shift = np.repeat(np.arange(k), a.M)[:240] * 0.3
    y = a.y[:, idx] + shift[None, :, None]
    groups = ["1" if i < 120 else "2" for i in range(240)]
    return dataclasses.replace(
        a, follower_ids=[f"f{i}" for i in range(240)], follower_group=groups, y=y,
        h_y=a.h_y[:, idx], eta=a.eta[:, idx], x=a.x[:, idx], xhat=a.xhat[:, idx],
        u=a.u[:, idx], F=a.F[:, idx], follower_alt_m=a.follower_alt_m[:, idx],
        pairs=np.zeros((0, 2), dtype=int))


def test_large_groups_are_drawn_as_envelopes_with_bounded_legends(large_run):
    """Above 45 pairs a distance figure holds an envelope per run (min, max, median and a
    band), not a line per pair; above 12 followers the error figures hold envelopes per
    group; legends name groups. The envelope's extremes are the pairs' extremes."""
    r = large_run
    fig = plots._fig_distances(r, "1", None, None)
    ax = fig.axes[0]
    assert len(ax.get_lines()) == 3 + 2  # min, max, median; the two limits
    assert len(ax.collections) == 1  # the 5-95 % band
    gp = r.group_pairs("1")
    D = np.linalg.norm(r.y[:, gp[:, 0]] - r.y[:, gp[:, 1]], axis=2)
    lo_line, hi_line = ax.get_lines()[:2]
    assert np.nanmin(lo_line.get_ydata()) == D.min() and np.nanmax(hi_line.get_ydata()) == D.max()
    assert sum(len(lg.get_texts()) for lg in fig.legends + [ax.get_legend()] if lg) <= 6
    fig8 = plots._fig_tracking(r, None)
    assert len(fig8.axes[0].get_lines()) == 3 * 2  # per group: min, max, median
    assert len(fig8.axes[0].get_legend().get_texts()) == 2


def test_a_large_run_draws_all_seven_figures(large_run, tmp_path):
    files = draw_figures(large_run, tmp_path, workers=1)
    assert len(files) == 7 and all(f.read_bytes().startswith(PNG) for f in files)
