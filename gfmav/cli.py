"""The ``gfmav`` command line. Every gfmav error becomes one line and exit status 2."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gfmav import __version__
from gfmav.cli_common import default_out, load_and_design, progress
from gfmav.errors import GfmavError

_load, _progress = load_and_design, progress  # the names the subcommands here use

__all__ = ["main"]


def _matrix(a: np.ndarray) -> list:
    return (np.round(np.asarray(a, dtype=float), 12) + 0.0).tolist()


def design_json(d) -> dict:
    """The JSON object of ``gfmav design --json``."""
    return {
        "lambda_min": d.lambda_min, "mu": d.mu, "P0": _matrix(d.P0), "K0": _matrix(d.K0),
        "followers": {f.id: {
            "X": _matrix(f.X), "U": _matrix(f.U), "K1": _matrix(f.K1), "K2": _matrix(f.K2),
            "K3": _matrix(f.K3), "L0": _matrix(f.L0), "M": _matrix(f.M),
            "feasibility_residual": f.feasibility_residual,
            "K1_designed": f.K1_designed, "L0_designed": f.L0_designed,
            "disturbance": "input" if f.disturbance else "none",
        } for f in d.followers},
    }


def _fmt(a: np.ndarray, indent: str) -> str:
    a = np.where(np.abs(a) < 1e-12, 0.0, a)
    rows = [" ".join(f"{v:9.4f}" for v in row) for row in np.atleast_2d(a)]
    return ("\n" + indent).join(rows)


def design_text(m, d) -> str:
    out = [f"mission {m.name}: {len(m.followers)} followers in {len(m.groups)} groups",
           f"lambda_min = {d.lambda_min:.6f}   (smallest Re λ of L_F)",
           f"mu         = {d.mu:.6f}   (bound 1/(2 lambda_min) = {1 / (2 * d.lambda_min):.6f})",
           "P0 =", "    " + _fmt(d.P0, "    "), "K0 =", "    " + _fmt(d.K0, "    ")]
    for f in d.followers:
        out.append(f"follower {f.id} ({next(a for a in m.followers if a.id == f.id).vehicle.name})")
        for name in ("X", "U", "K1", "K2", "K3", "L0", "M"):
            tag = " (designed)" if (name == "K1" and f.K1_designed) or (name == "L0" and f.L0_designed) else ""
            if name == "L0" and f.disturbance:
                tag += " (state and input disturbance, from position and velocity)"
            out.append(f"  {name}{tag} =")
            out.append("      " + _fmt(getattr(f, name), "      "))
        out.append(f"  feasibility residual (6) = {f.feasibility_residual:.3g}")
    return "\n".join(out)


def cmd_design(args) -> int:
    from gfmav.errors import DesignError
    from gfmav.sampled_sim import barrier_problems, vertical_problems

    m, d = _load(args.mission)
    for key, problems in (("barrier", barrier_problems(m, d)), ("vertical", vertical_problems(m, d))):
        if problems:
            raise DesignError(f"{m.path}: [safety] {key}: {problems[0]}"
                              + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
    if args.json:
        print(json.dumps(design_json(d)))
    else:
        print(design_text(m, d))
    return 0


def cmd_simulate(args) -> int:
    if args.no_figures:
        return _simulate(args, None)
    from gfmav.plots import FigureWorkers

    # figure workers start now and load matplotlib while the mission is simulated
    with FigureWorkers() as workers:
        return _simulate(args, workers)


def _simulate(args, workers) -> int:
    t0 = time.perf_counter()
    phases: dict[str, float] = {}

    def lap(name: str) -> None:
        phases[name] = round(time.perf_counter() - t0 - sum(phases.values()), 4)

    m, d = _load(args.mission)
    from gfmav.metrics import metrics
    from gfmav.record import write_run
    from gfmav.report import format_summary
    from gfmav.sim import simulate

    t_end = args.t_end if args.t_end is not None else m.horizon_s
    if not t_end > 0:
        raise GfmavError(f"--t-end must be > 0, got {t_end:g}")
    lap("design_s")
    show = not args.json and sys.stderr.isatty()
    safety = not args.no_safety
    if args.sampled:
        from gfmav.sampled_sim import simulate_sampled

        def simulate(m, d, safety, t_end, progress=None):  # noqa: F811 - the sampled twin
            return simulate_sampled(m, d, safety=safety, t_end=t_end, progress=progress)
    with _progress(t_end, f"simulate {m.name} ({'law 21' if safety else 'law 5'})", show) as upd:
        run = simulate(m, d, safety=safety, t_end=t_end, progress=upd)
    lap("simulate_s")
    counterpart = (None if args.no_counterpart
                   else simulate(m, d, safety=not safety, t_end=t_end))
    lap("counterpart_s")
    out = Path(args.out) if args.out else default_out("simulate", m.name)
    out.mkdir(parents=True, exist_ok=True)
    # the figures are drawn in worker processes while the recordings and metrics are written
    drawing = None
    if workers is not None:
        from gfmav.plots import FigureDrawing

        drawing = FigureDrawing(run, out, counterpart=counterpart, started=workers)
    lap("figures_start_s")
    try:
        write_run(run, out / "run.mcap")
        if counterpart is not None:
            write_run(counterpart, out / f"counterpart-{'no-safety' if safety else 'safety'}.mcap")
        lap("record_s")
        summary = metrics(run)
        (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
        lap("metrics_s")
    finally:
        figures = drawing.result() if drawing is not None else []
    lap("figures_wait_s")
    phases["total_s"] = round(time.perf_counter() - t0, 4)
    size = (out / "run.mcap").stat().st_size
    (out / "timings.json").write_text(json.dumps({
        **phases, "followers": run.M, "samples": len(run.t),
        "recording_bytes": size,
        "recording_bytes_per_follower_s": round(size / max(run.M, 1) / max(t_end, 1e-9), 1),
    }, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
        drawn = (f"{len(figures)} figures" if drawing is not None
                 else f"no figures: gfmav report {out} draws them")
        print(f"run written to {out}/ (run.mcap, metrics.json, timings.json, {drawn})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gfmav", description=__doc__)
    p.add_argument("--version", action="version", version=f"gfmav {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("design", help="run Algorithm 1 on a mission and print the gains")
    s.add_argument("mission", nargs="?", help="mission file (default: the embedded default mission)")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_design)

    s = sub.add_parser("simulate", help="simulate the closed loop offline, record it and draw the figures")
    s.add_argument("mission", nargs="?", help="mission file (default: the embedded default mission)")
    s.add_argument("--no-safety", action="store_true", help="law (5): no potential fields")
    s.add_argument("--t-end", type=float, default=None, metavar="S", help="horizon in s (default: the mission's)")
    s.add_argument("--out", metavar="DIR", help="run folder (default: runs/<time>-simulate-<mission>)")
    s.add_argument("--sampled", action="store_true",
                   help="the sampled-data loop a live run flies (mission rate, one tick of latency)")
    s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    s.add_argument("--no-figures", action="store_true",
                   help="record only; `gfmav report DIR` draws the figures later")
    s.add_argument("--no-counterpart", action="store_true",
                   help="skip the run under the other law (drawn dashed on Figs. 4-5)")
    s.set_defaults(func=cmd_simulate)

    for _module, add in _EXTRA:
        add(sub)
    return p


_EXTRA: list = []
"""(name, add_parser) of subcommands registered by other modules (stub, agent, run, demo, ...)."""


def _register_extras():
    import importlib

    for module in ("sim_stub.cli", "gfmav.runtime.cli", "gfmav.monitor", "gfmav.report",
                   "gfmav.identify", "gfmav.sitl", "gfmav.bus.security"):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and module.startswith(e.name):
                continue
            raise
        add = getattr(mod, "add_subcommands", None)
        if add is not None:
            _EXTRA.append((module, add))


def main(argv: list[str] | None = None) -> int:
    _EXTRA.clear()
    _register_extras()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except GfmavError as e:
        print(f"gfmav: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gfmav: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
