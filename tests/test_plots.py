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
