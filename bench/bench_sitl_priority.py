"""Does a loaded host starve its SITL autopilots? The SITL mission (``mission/sitl_quad.toml``,
six ArduCopter SITL instances, every agent its own process at its real-time priority, wall
clock, ``--speedup 1``) flown twice beside a CPU hog, once with SITL at the normal priority
(as started by hand) and once as ``gfmav sitl`` starts it (above the agents). The hog is
``--hogs`` processes (default: one per CPU) busy ``--duty`` of every 50 ms, at the agents'
real-time priority (``--hog-priority rr``, the default: what the agents of a large run on the
same host are) or at the normal one; started once the fleet is armable, stopped after the
run. Normal-priority hogs do not slow SITL (the kernel shares the CPUs fairly); hogs at the
agents' priority do, unless SITL is above them.

Each row: the slowest any vehicle's clock ran against the wall clock over a 5 s window,
the seconds vehicles spent below 0.9x real time (summed over agents), SITL's CPU share, the
final tracking error, the closest approach per group, safety events and the loop rate.
The first row is the baseline of the same run. About 5 minutes.

    .venv/bin/python bench/bench_sitl_priority.py [--hogs 4] [--only normal|above-agents]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

T_END = 30.0


def _hog(policy: str, duty: float) -> None:
    if policy == "rr":
        from gfmav.runtime.priority import RT_PRIORITY
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RT_PRIORITY))
    x = 0
    while True:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.05 * duty:
            x = (x * 1103515245 + 12345) & 0xFFFFFFFF
        time.sleep(0.05 * (1.0 - duty))


def _cpu_s(pids) -> float:
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    for pid in pids:
        with contextlib.suppress(OSError):
            f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
            total += (int(f[11]) + int(f[12])) / tick
    return total


def fly(priority: str, hogs: int, hog_policy: str, duty: float, work: Path) -> dict:
    from gfmav.core.design import design
    from gfmav.metrics import metrics
    from gfmav.mission import load_mission
    from gfmav.runtime.cli import counters
    from gfmav.runtime.supervisor import free_port, run_mission
    from gfmav.sitl import find_binary
    from tests.crossing import closest_by_group
    from tests.sitl.conftest import boot_fleet

    m = load_mission(ROOT / "mission" / "sitl_quad.toml")
    d = design(m.problem())
    with contextlib.ExitStack() as stack:
        fleet = boot_fleet(m, find_binary(), work, stack, priority=priority)
        fleet.wait_armable(180.0)
        procs = [multiprocessing.Process(target=_hog, args=(hog_policy, duty), daemon=True) for _ in range(hogs)]
        for p in procs:
            p.start()
        try:
            cpu0, t0 = _cpu_s(fleet.pids.values()), time.monotonic()
            result = asyncio.run(run_mission(
                m, d, work / "run", t_end=T_END, zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                mavlink_urls=fleet.urls, log=lambda s: None, clock="wall"))
            cpu = (_cpu_s(fleet.pids.values()) - cpu0) / (time.monotonic() - t0)
        finally:
            for p in procs:
                p.kill()
        obtained = fleet.priority_obtained
    c = counters(result)
    live = metrics(result.run)
    return {"priority": f"{priority} ({obtained})", "rate_min": c["vehicle_rate_min"],
            "behind_s": sum(c["vehicles_behind_real_time_s"].values()), "sitl_cpu": cpu,
            "final_m": live["final_tracking_error_max"], "closest": closest_by_group(result.run),
            "events": live["safety_violations"], "loop_hz": result.loop.get("rate_hz")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hogs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--hog-priority", choices=("rr", "normal"), default="rr")
    ap.add_argument("--duty", type=float, default=0.8)
    ap.add_argument("--only", choices=("normal", "above-agents"))
    args = ap.parse_args()
    rows = []
    for priority in ("normal", "above-agents"):
        if args.only and priority != args.only:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(fly(priority, args.hogs, args.hog_priority, args.duty, Path(tmp)))
        r = rows[-1]
        closest = " / ".join(f"{g} {v:.2f}" for g, v in r["closest"].items())
        print(f"{r['priority']:28s} clock min {r['rate_min']:.2f}x, behind {r['behind_s']:.0f} s, "
              f"SITL CPU {r['sitl_cpu']:.2f} cores, final {r['final_m']:.3f} m, closest {closest} m, "
              f"{r['events']} events, loop {r['loop_hz'] or 0:.1f} Hz ({args.hogs} hogs at "
              f"{args.hog_priority}, duty {args.duty:g})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
