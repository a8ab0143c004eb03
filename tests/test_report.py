import json
from pathlib import Path

import pytest

from gfmav.errors import RecordingError
from gfmav.metrics import metrics
from gfmav.record import RUN_FILE, write_run
from gfmav.report import (
    compare_metrics,
    flatten_metrics,
    format_comparison,
    format_summary,
    report,
)


@pytest.fixture(scope="module")
def runs(mission, paper_design):
    from gfmav.sim import simulate

    return (simulate(mission, paper_design, safety=True, t_end=10),
            simulate(mission, paper_design, safety=False, t_end=10),
            simulate(mission, paper_design, safety=True, t_end=10))


@pytest.fixture(scope="module")
def folders(runs, tmp_path_factory):
    safe, unsafe, twin = runs
    out = {}
    for name, run in [("safe", safe), ("unsafe", unsafe), ("twin", twin)]:
        d = tmp_path_factory.mktemp(name)
        write_run(run, d / RUN_FILE)
        out[name] = d
    return out


@pytest.fixture(scope="module")
def safe_report(runs, folders):
    write_run(runs[1], folders["safe"] / "counterpart-no-safety.mcap")
    return report(folders["safe"], compare_path=folders["safe"] / RUN_FILE)


def test_report_draws_into_the_run_folder_and_gives_the_runs_metrics(runs, folders,
                                                                    safe_report):
    r = safe_report
    assert r["out_dir"] == str(folders["safe"])
    names = sorted(p.rsplit("/", 1)[1] for p in r["figures"])
    assert names == sorted(["fig2_trajectories_3d.png", "fig3_plan_view.png",
                            "fig4_distances_group1.png", "fig4_distances_group2.png",
                            "fig6_leader_observer_errors.png",
                            "fig7_state_observer_errors.png", "fig8_tracking_errors.png"])
    assert all((folders["safe"] / n).stat().st_size > 0 for n in names)
    assert r["metrics"] == metrics(runs[0])
    assert r["run"]["complete"] and r["warnings"] == []


def test_comparing_a_recording_with_itself_gives_zero_differences(safe_report):
    diff = safe_report["compare"]["diff"]
    assert "groups.1.min_distance" in diff and "safety_violations" in diff
    assert all(d["diff"] == 0.0 for d in diff.values()), diff


def test_two_simulations_of_the_same_run_differ_only_in_wall_time(runs):
    diff = compare_metrics(metrics(runs[0]), metrics(runs[2]))
    assert {k for k, d in diff.items() if d["diff"] != 0.0} <= {"wall_time_s"}


def test_safety_against_no_safety_gives_the_papers_differences(runs):
    safe, unsafe = metrics(runs[0]), metrics(runs[1])
    diff = compare_metrics(safe, unsafe)
    assert diff["safety_violations"]["a"] == 0 and diff["safety_violations"]["diff"] > 0
    assert diff["groups.1.max_distance"]["diff"] > 0  # law (5) loses connectivity
    assert diff["groups.2.min_distance"]["diff"] < 0  # law (5) collides
    assert diff["groups.2.min_distance"]["b"] < runs[1].D_CA_min
    d = diff["groups.1.max_distance"]
    assert d["diff"] == d["b"] - d["a"]


def test_report_uses_the_counterpart_beside_the_recording(runs, safe_report):
    assert safe_report["counterpart"]["run"]["path"].endswith("counterpart-no-safety.mcap")
    assert safe_report["counterpart"]["metrics"] == metrics(runs[1])


def test_report_of_a_folder_without_recording_is_a_recording_error(tmp_path):
    with pytest.raises(RecordingError, match="no recording"):
        report(tmp_path)


def test_flatten_joins_nested_keys():
    assert flatten_metrics({"a": 1, "groups": {"1": {"min": 2.0}}}) == \
        {"a": 1, "groups.1.min": 2.0}
    diff = compare_metrics({"x": 1.0, "g": {"1": None}}, {"x": 3.0, "y": 2})
    assert diff == {"x": {"a": 1.0, "b": 3.0, "diff": 2.0},
                    "g.1": {"a": None, "b": None, "diff": None},
                    "y": {"a": None, "b": 2, "diff": None}}


def test_summary_reads_as_text(runs):
    m = metrics(runs[1])
    text = format_summary(m)
    lines = text.splitlines()
    assert len(lines) == 7
    assert any(ln.startswith("tracking error") and ln.endswith(" m") for ln in lines)
    g2 = next(ln for ln in lines if ln.startswith("group 2"))
    assert f"min {m['groups']['2']['min_distance']:.5g} m" in g2
    assert any(ln.startswith("safety events") and ln.endswith(str(m["safety_violations"]))
               for ln in lines)
    m["groups"]["3"] = {"min_distance": None, "max_distance": None}
    assert "group 3: same-group pair distance" in format_summary(m)
    assert "min —, max —" in format_summary(m)


def test_comparison_table_has_one_line_per_metric(runs):
    diff = compare_metrics(metrics(runs[0]), metrics(runs[1]))
    table = format_comparison(diff, "law 21", "law 5").splitlines()
    assert table[0].split()[0] == "metric" and len(table) == len(diff) + 1


def test_gfmav_report_command_on_a_cut_off_run_warns_and_compares(folders, tmp_path,
                                                                  capsys):
    from gfmav.cli import main

    data = (folders["safe"] / RUN_FILE).read_bytes()
    (tmp_path / RUN_FILE).write_bytes(data[: len(data) * 2 // 3])
    assert main(["report", str(tmp_path), "--compare", str(folders["unsafe"]),
                 "--out", str(tmp_path / "figs")]) == 0
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and err.startswith("gfmav: warning: ")
    assert "recording is incomplete" in err and "read the first" in err
    assert "group 2: same-group pair distance" in out
    assert "groups.2.min_distance" in out and "figures written to" in out
    assert (tmp_path / "figs" / "fig8_tracking_errors.png").is_file()
    assert main(["report", str(folders["safe"] / "missing")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_simulate_without_figures_then_report_draws_them(tmp_path, capsys):
    """`gfmav simulate --no-figures` records and measures only; `gfmav report` draws the
    figures later from the recording and its counterpart, with the same metrics."""
    from gfmav.cli import main

    out = tmp_path / "run"
    assert main(["simulate", "--t-end", "3", "--no-figures", "--json", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not list(out.glob("*.png"))
    assert {p.name for p in out.iterdir()} == {"run.mcap", "counterpart-no-safety.mcap",
                                               "metrics.json", "timings.json"}
    tm = json.loads((out / "timings.json").read_text())
    assert tm["followers"] == 7 and tm["samples"] == 151
    assert tm["recording_bytes"] == (out / "run.mcap").stat().st_size
    phases = [tm[k] for k in ("design_s", "simulate_s", "counterpart_s", "record_s",
                              "metrics_s")]
    assert all(v >= 0 for v in phases) and sum(phases) <= tm["total_s"] + 1e-3
    result = report(out)
    assert len(result["figures"]) == 7 and all(Path(f).is_file() for f in result["figures"])
    assert result["metrics"]["final_tracking_error_max"] == printed["final_tracking_error_max"]


def test_simulate_without_counterpart_writes_one_recording(tmp_path):
    from gfmav.cli import main

    out = tmp_path / "run"
    assert main(["simulate", "--t-end", "1", "--no-counterpart", "--no-figures", "--json",
                 "--out", str(out)]) == 0
    assert not list(out.glob("counterpart*"))


def test_summary_of_many_groups_gives_the_extremes_and_where():
    from gfmav.report import format_summary

    groups = {f"g{k}": {"min_distance": 1.0 + k, "max_distance": 40.0 - k} for k in range(30)}
    groups["g7"]["min_distance"] = 0.7
    text = format_summary({"groups": groups, "safety_violations": 0})
    lines = text.splitlines()
    assert len(lines) == 2
    assert "30 groups" in lines[0] and "min 0.7 m (group g7)" in lines[0] \
        and "max 40 m (group g0)" in lines[0]
