"""``gfmav report``: figures and metrics of a recorded run, offline or live, and comparisons.

A report reads a recording (:mod:`gfmav.record`), draws the paper's figures with
:func:`gfmav.plots.draw_figures` and computes :func:`gfmav.metrics.metrics` — the same code
for a simulated run and a flown one. With a second recording it also gives the difference
of every metric, so a live run can be held against its offline twin.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from gfmav.metrics import FINAL_WINDOW_S, metrics
from gfmav.record import RUN_FILE, Recording, find_recording, read_recording

__all__ = ["report", "compare_metrics", "flatten_metrics", "format_summary",
           "format_comparison", "find_counterpart", "COUNTERPART_GLOB", "add_subcommands"]

COUNTERPART_GLOB = "counterpart*.mcap"
"""A run folder may hold, beside ``run.mcap``, the same mission under the other law
(``gfmav simulate`` writes ``counterpart-no-safety.mcap`` or ``counterpart-safety.mcap``);
the distance figures then show it dashed, as the paper's Figs. 4 and 5 do."""


def find_counterpart(recording: Path) -> Path | None:
    """The one ``counterpart*.mcap`` beside a ``run.mcap``, or None (none, or several)."""
    if recording.name != RUN_FILE:
        return None
    found = sorted(recording.parent.glob(COUNTERPART_GLOB))
    return found[0] if len(found) == 1 else None


def flatten_metrics(m: dict, prefix: str = "") -> dict[str, object]:
    """``{"groups": {"1": {"min_distance": x}}}`` → ``{"groups.1.min_distance": x}``."""
    out: dict[str, object] = {}
    for k, v in m.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, key + "."))
        else:
            out[key] = v
    return out


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def compare_metrics(a: dict, b: dict) -> dict[str, dict]:
    """Per flattened metric: ``{"a": value in a, "b": value in b, "diff": b − a}``.

    ``diff`` is None where either side is missing or not a number."""
    fa, fb = flatten_metrics(a), flatten_metrics(b)
    out = {}
    for key in list(fa) + [k for k in fb if k not in fa]:
        va, vb = fa.get(key), fb.get(key)
        diff = float(vb) - float(va) if _is_number(va) and _is_number(vb) else None
        out[key] = {"a": va, "b": vb, "diff": diff}
    return out


def _recording_info(rec: Recording) -> dict:
    return {"path": str(rec.path), "samples": rec.samples, "complete": rec.complete,
            "problem": rec.problem}


def report(run_path: str | Path, out_dir: str | Path | None = None,
           compare_path: str | Path | None = None,
           counterpart_path: str | Path | None = None) -> dict:
    """Figures and metrics of a recorded run.

    Parameters
    ----------
    run_path : path
        A recording, or a run folder holding ``run.mcap``.
    out_dir : path, optional
        Where the figures go; default the run folder (the recording's folder).
    compare_path : path, optional
        A second recording to hold the run against: overlaid on the plan view, distances
        and tracking errors, and differenced metric by metric.
    counterpart_path : path, optional
        The same mission under the other law, drawn dashed on the distance figures.
        Default: the one ``counterpart*.mcap`` beside a ``run.mcap``, if there is one.

    Returns
    -------
    dict
        ``run`` (recording info: path, samples, complete, problem), ``out_dir``,
        ``figures`` (paths), ``metrics``; ``warnings`` (one line per incomplete
        recording read); with a comparison, ``compare`` = ``{"run": info, "metrics":
        ..., "diff": {flat key: {"a", "b", "diff"}}}``.

    Raises
    ------
    RecordingError
        A path holds no readable gfmav recording.
    """
    rec = read_recording(run_path)
    folder = rec.path.parent
    out = Path(out_dir) if out_dir is not None else folder
    if counterpart_path is None:
        counterpart_path = find_counterpart(rec.path)
    cp = read_recording(find_recording(counterpart_path)) if counterpart_path else None
    cmp = read_recording(compare_path) if compare_path is not None else None
    warn = [r.warning() for r in (rec, cp, cmp) if r is not None and not r.complete]
    from gfmav.plots import draw_figures  # matplotlib only when figures are drawn

    figures = draw_figures(rec.run, out, counterpart=cp.run if cp else None,
                           compare=cmp.run if cmp else None)
    m = metrics(rec.run)
    result = {"run": _recording_info(rec), "out_dir": str(out),
              "figures": [str(f) for f in figures], "metrics": m, "warnings": warn}
    if cp is not None:
        result["counterpart"] = {"run": _recording_info(cp), "metrics": metrics(cp.run)}
    if cmp is not None:
        mb = metrics(cmp.run)
        result["compare"] = {"run": _recording_info(cmp), "metrics": mb,
                             "diff": compare_metrics(m, mb)}
    return result


def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v}{unit}"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        a = abs(v)
        s = f"{v:.3e}" if a != 0 and (a < 1e-2 or a >= 1e5) else f"{v:.5g}"
        return f"{s}{unit}"
    if isinstance(v, list | tuple):
        return ", ".join(map(str, v)) or "none"
    return f"{v}{unit}"


_LABELS = {
    "final_tracking_error_max": (f"tracking error ‖y−h_y−y_0‖, max over last {FINAL_WINDOW_S:g} s",
                                 " m"),
    "leader_observer_error_final_max": (
        f"leader-observer error ‖η̂−x_0‖, max over last {FINAL_WINDOW_S:g} s", ""),
    "state_observer_error_final_max": (
        f"state-observer error ‖x̂−x‖, max over last {FINAL_WINDOW_S:g} s", ""),
    "safety_violations": ("safety events (pair left (D_CA,min, D_CM,max))", ""),
    "wall_time_s": ("wall time", " s"),
}


SUMMARY_GROUPS = 12
"""A summary lists the groups one by one up to this many, then only the extremes."""


def _groups_overall(groups: dict) -> list[tuple[str, str]]:
    """The smallest and largest same-group distances over many groups, and where."""
    lo = {g: gm["min_distance"] for g, gm in groups.items() if gm["min_distance"] is not None}
    hi = {g: gm["max_distance"] for g, gm in groups.items() if gm["max_distance"] is not None}
    rows = [(f"{len(groups)} groups: same-group pair distance",
             f"min {_fmt(min(lo.values()), ' m')} (group {min(lo, key=lo.get)}), "
             f"max {_fmt(max(hi.values()), ' m')} (group {max(hi, key=hi.get)})"
             if lo and hi else "none measured")]
    if len(lo) < len(groups):
        rows.append(("groups without a measured pair", str(len(groups) - len(lo))))
    return rows


def format_summary(m: dict) -> str:
    """A readable multi-line summary of :func:`gfmav.metrics.metrics` (for the CLI)."""
    rows: list[tuple[str, str]] = []
    for key, v in m.items():
        if key == "groups" and isinstance(v, dict) and len(v) > SUMMARY_GROUPS \
                and all(isinstance(gm, dict) and set(gm) >= {"min_distance", "max_distance"}
                        for gm in v.values()):
            rows += _groups_overall(v)
        elif key == "groups" and isinstance(v, dict):
            for g, gm in v.items():
                if isinstance(gm, dict) and set(gm) >= {"min_distance", "max_distance"}:
                    rows.append((f"group {g}: same-group pair distance",
                                 f"min {_fmt(gm['min_distance'], ' m')}, "
                                 f"max {_fmt(gm['max_distance'], ' m')}"))
                else:
                    rows += [(f"group {g}: {k}", _fmt(x))
                             for k, x in flatten_metrics(gm if isinstance(gm, dict)
                                                         else {"": gm}).items()]
        elif isinstance(v, dict):
            rows += [(f"{key}.{k}", _fmt(x)) for k, x in flatten_metrics(v).items()]
        else:
            label, unit = _LABELS.get(key, (key.replace("_", " "), ""))
            rows.append((label, _fmt(v, unit)))
    width = max((len(r[0]) for r in rows), default=0)
    return "\n".join(f"{label:<{width}}  {value}" for label, value in rows)


def format_comparison(diff: dict[str, dict], a_name: str = "run",
                      b_name: str = "compare") -> str:
    """A table of :func:`compare_metrics`: one line per metric, ``a``, ``b`` and ``b − a``."""
    rows = [("metric", a_name, b_name, f"{b_name} − {a_name}")]
    rows += [(k, _fmt(d["a"]), _fmt(d["b"]), _fmt(d["diff"])) for k, d in diff.items()]
    w = [max(len(r[c]) for r in rows) for c in range(4)]
    return "\n".join(f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}  {r[3]:>{w[3]}}"
                     for r in rows)


def _cmd_report(args) -> int:
    folder = Path(args.run)
    if folder.is_dir() and not (folder / "run.mcap").exists() and (folder / "started.json").exists():
        # a live run whose supervisor was killed: the agents' tick logs hold what was flown
        from gfmav.runtime.run_files import rebuild_run

        rebuilt = rebuild_run(folder)["rebuilt"]
        print(f"gfmav: {folder}: no run.mcap (its supervisor ended first); rebuilt "
              f"{rebuilt['flown_s']:g} s from agents/*.jsonl"
              + (f"; no summary from {', '.join(rebuilt['agents_without_summary'])}"
                 if rebuilt["agents_without_summary"] else ""), file=sys.stderr)
    r = report(args.run, out_dir=args.out, compare_path=args.compare,
               counterpart_path=args.counterpart)
    for w in r["warnings"]:
        print(f"gfmav: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"run {r['run']['path']} ({r['run']['samples']} samples)")
    print(format_summary(r["metrics"]))
    if "compare" in r:
        print(f"\ncompared with {r['compare']['run']['path']} "
              f"({r['compare']['run']['samples']} samples):")
        print(format_comparison(r["compare"]["diff"]))
    print(f"{len(r['figures'])} figures written to {r['out_dir']}/")
    return 0


def add_subcommands(sub) -> None:
    """Register ``gfmav report`` on the CLI's subparsers."""
    p = sub.add_parser("report", help="figures and metrics of a recorded run (offline or live)")
    p.add_argument("run", help="run folder (holding run.mcap) or recording file")
    p.add_argument("--out", metavar="DIR", help="where the figures go (default: the run folder)")
    p.add_argument("--compare", metavar="RUN", help="a second run to compare, metric by metric")
    p.add_argument("--counterpart", metavar="RUN",
                   help="the run under the other law, dashed on the distance figures "
                        "(default: counterpart*.mcap beside run.mcap)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=_cmd_report)
