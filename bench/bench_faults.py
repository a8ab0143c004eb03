"""The fault matrix: the default mission flown by ``gfmav demo`` under each fault the live
chain must survive, in lockstep and free-running, against a clean run of the same kind.

Faults (``gfmav demo`` options): 20 % MAVLink loss on every vehicle link
(``--mavlink-loss 0.2``), 20 % loss of the neighbours' states at every agent
(``--zenoh-loss 0.2``), both together, and one agent's process stopped for 3 s
(``--stall 3@10:3``, SIGSTOP at mission time 10 s, SIGCONT 3 s later), and one vehicle
power-cycled in flight (``--reboot 7@10:2``: off 10 s into its flight for 2 s, back on the
ground at home). Each row: safety
violations, the group minimum and maximum distances (group 1 must stay below 55 m, group 2
above 0.65 m), the final tracking error and the offline twin's, failed agents, the loop
rate, and the wall time. A row passes with 0 violations and no failed agent.

``gfmav demo`` binds the stub layout's fixed ports (14540-14588) and Zenoh's 7447 unless
given one: do not run it beside another demo. About 20 minutes; ``--only NAME`` runs one
fault (``clean``, ``mavlink``, ``zenoh``, ``both``, ``stall``, ``reboot``), ``--clock
lockstep|realtime``
one clock.

    .venv/bin/python bench/bench_faults.py [--only stall] [--clock lockstep]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

FAULTS = {
    "clean": [],
    "mavlink": ["--mavlink-loss", "0.2"],
    "zenoh": ["--zenoh-loss", "0.2"],
    "both": ["--mavlink-loss", "0.2", "--zenoh-loss", "0.2"],
    "stall": ["--stall", "3@10:3"],
    "reboot": ["--reboot", "7@10:2"],
}
REALTIME_ONLY: set[str] = set()
"""Faults flown free-running only (none)."""


def _row(name: str, clock: str, out: Path, wall: float, status: int) -> str:
    m = json.loads((out / "metrics.json").read_text())
    g = m.get("groups", {})
    off = m.get("offline", {})

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)
    failed = m.get("counters", {}).get("agents_failed") or []
    return (f"{name:8} {clock:9} {m.get('safety_violations', '-')!s:>5} "
            f"{f(g.get('1', {}).get('max_distance'), '9.3f')} "
            f"{f(g.get('2', {}).get('min_distance'), '9.4f')} "
            f"{f(m.get('final_tracking_error_max'), '10.4f')} "
            f"{f(off.get('final_tracking_error_max'), '10.4f')} "
            f"{(','.join(failed) if failed else 'none'):>8} "
            f"{f(m.get('loop', {}).get('rate_hz'), '6.1f')} {wall:7.1f} {status:4d}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(FAULTS), action="append")
    ap.add_argument("--clock", choices=["lockstep", "realtime"], action="append")
    ap.add_argument("--t-end", type=float, default=None, help="mission horizon (default 40 s)")
    args = ap.parse_args(argv)
    print(f"{'fault':8} {'clock':9} {'viol':>5} {'g1 max m':>9} {'g2 min m':>9} "
          f"{'track m':>10} {'twin m':>10} {'failed':>8} {'Hz':>6} {'wall s':>7} {'exit':>4}")
    worst = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only or list(FAULTS):
            for clock in args.clock or ["lockstep", "realtime"]:
                if clock == "lockstep" and name in REALTIME_ONLY:
                    continue
                out = Path(tmp) / f"{name}-{clock}"
                cmd = [sys.executable, "-m", "gfmav", "demo", "--json", "--out", str(out),
                       *FAULTS[name], *(["--realtime"] if clock == "realtime" else []),
                       *(["--t-end", str(args.t_end)] if args.t_end else [])]
                t = time.perf_counter()
                p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
                wall = time.perf_counter() - t
                if not (out / "metrics.json").is_file():
                    print(f"{name:8} {clock:9} no metrics (exit {p.returncode}): "
                          f"{p.stderr.strip().splitlines()[-1:]}")
                    worst = 1
                    continue
                print(_row(name, clock, out, wall, p.returncode), flush=True)
                worst = max(worst, p.returncode)
    print("viol: safety violations; g1 max / g2 min: the band's edges (55 m, 0.65 m); track: "
          "final tracking error, twin: the offline twin's from the measured start; failed: "
          "agents that exited with an error; Hz: the slowest agent's tick rate (real time)")
    return worst


if __name__ == "__main__":
    sys.exit(main())
