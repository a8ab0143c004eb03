"""What a live run leaves in its folder, written by whoever has the run: the supervisor at
its end, or ``gfmav report`` rebuilding one whose supervisor died (from the agents' tick
logs)."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["counters", "finish_run", "rebuild_run"]


def finish_run(result, offline=None) -> dict:
    """Record, draw and summarise a live run (``run.mcap``, ``metrics.json``, ``loop.json``,
    the figures; ``offline``: its twin beside it); returns the metrics object."""
    from gfmav.metrics import metrics
    from gfmav.plots import draw_figures
    from gfmav.record import write_run

    out = result.out_dir
    run = result.run
    run.extra["loop"] = result.loop
    run.wall_time_s = float(result.loop.get("wall_time_s") or 0.0)
    write_run(run, out / "run.mcap")
    summary = metrics(run)
    summary["loop"] = {k: result.loop.get(k) for k in
                       ("rate_hz", "period_p99_ms", "setpoint_gap_max_ms", "neighbour_age_p99_ms")}
    summary["counters"] = counters(result)
    if result.interrupted:
        summary["interrupted"] = {"flown_s": float(run.t[-1]),
                                  "reason": "stopped by Ctrl-C or SIGTERM; figures cover what was flown"}
    if offline is not None:
        write_run(offline, out / "offline.mcap")
        summary["offline"] = metrics(offline)
    (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "loop.json").write_text(json.dumps(result.loop, indent=2) + "\n")
    draw_figures(run, out, compare=offline)
    return summary


def rebuild_run(folder: Path) -> dict:
    """Write ``run.mcap``, ``metrics.json``, ``loop.json`` and the figures of a run whose
    supervisor ended first (:func:`gfmav.runtime.supervisor.rebuild_result`); the metrics
    say ``rebuilt``. Returns them."""
    from gfmav.runtime.supervisor import rebuild_result

    result = rebuild_result(folder)
    summary = finish_run(result)
    summary["rebuilt"] = {
        "flown_s": float(result.run.t[-1]),
        "agents_without_summary": summary["counters"]["agents_without_summary"],
        "reason": "the run's supervisor ended before writing it; rebuilt from the agents' "
                  "tick logs (agents/*.jsonl) by gfmav report"}
    (Path(folder) / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def counters(result) -> dict:
    """Every agent's counters summed over the run (and who failed), for ``metrics.json``."""
    per = result.loop.get("agents", {})
    out = {k: int(sum(a.get(k) or 0 for a in per.values()))
           for k in ("degraded_ticks", "clipped_ticks", "skipped_ticks", "barrier_ticks",
                     "barrier_infeasible_ticks", "vertical_escapes")}
    for k in ("malformed", "refused", "lost"):
        out[f"neighbour_states_{k}"] = int(sum(n.get(k) or 0 for a in per.values()
                                               for n in (a.get("neighbours") or {}).values()))
    out["safety_events_reported"] = int(sum(a.get("safety_events") or 0 for a in per.values()))
    behind = {k: a["behind_real_time_s"] for k, a in per.items() if a.get("behind_real_time_s")}
    out["vehicles_behind_real_time_s"] = dict(sorted(behind.items()))
    rates = [a["vehicle_rate_min"] for a in per.values() if a.get("vehicle_rate_min") is not None]
    out["vehicle_rate_min"] = round(min(rates), 3) if rates else None
    out["agents_failed"] = sorted(k for k, c in result.exit_codes.items() if c != 0)
    out["agents_without_summary"] = sorted(set(result.exit_codes) - set(per))
    return out
