"""How long an ArduCopter SITL fleet takes to become armable, booted at ``--speedup 1``
(the baseline) and with ``--boot-speedup K`` (then back at 1), and what an idle instance
costs afterwards.

For each of ``--counts`` fleet sizes: a :class:`gfmav.sitl.SitlFleet` of that many instances
(leased instance numbers and free ports, as the test tier takes them), started at the normal
priority, the wall seconds until :meth:`~gfmav.sitl.SitlFleet.wait_armable` returns (with
``boot_speedup``: until every instance echoed ``SIM_SPEEDUP`` 1), then its clock rate over
``--idle`` s (two ``SYSTEM_TIME`` replies) and the CPU its processes took meanwhile, per
instance. Needs the ArduCopter SITL binary (``../shared/sitl/arducopter``).

    .venv/bin/python bench/bench_sitl_boot.py [--boot-speedup 5] [--counts 1,6] [--idle 10]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gfmav.sitl import SitlFleet, SitlInstance, find_binary, find_defaults  # noqa: E402
from tests.sitl.conftest import HOME, lease_instance  # noqa: E402


def _cpu_s(pids) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for p in pids:
        fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])
    return total / tick


def _clock_rate(url: str, sysid: int, seconds: float) -> float:
    from pymavlink import mavutil

    c = mavutil.mavlink_connection(url, source_system=255)
    try:
        c.wait_heartbeat(timeout=10)

        def boot_s():
            for _ in range(5):
                c.mav.command_long_send(sysid, 1, 512, 0, 2, 0, 0, 0, 0, 0, 0)  # SYSTEM_TIME
                m = c.recv_match(type="SYSTEM_TIME", blocking=True, timeout=1)
                if m is not None:
                    return m.time_boot_ms / 1000.0, time.monotonic()
            raise RuntimeError("no SYSTEM_TIME")

        t0, w0 = boot_s()
        time.sleep(seconds)
        t1, w1 = boot_s()
        return (t1 - t0) / (w1 - w0)
    finally:
        c.close()


def _one(count: int, boot_speedup: float | None, idle_s: float) -> dict:
    binary = find_binary()
    with contextlib.ExitStack() as stack:
        insts = []
        for k in range(count):
            i, serial0 = stack.enter_context(lease_instance())
            insts.append(SitlInstance(agent_id=f"v{k}", instance=i, system_id=i + 1, home=HOME,
                                      serial0_port=serial0,
                                      workdir=Path(stack.enter_context(tempfile.TemporaryDirectory()))))
        fleet = stack.enter_context(SitlFleet(
            insts, binary=binary, defaults=find_defaults(binary), speedup=1.0, detach=False,
            priority="normal", boot_speedup=boot_speedup))
        t = time.monotonic()
        fleet.wait_armable(180.0)
        armable = time.monotonic() - t
        pids = list(fleet.pids.values())
        c0 = _cpu_s(pids)
        first = insts[0]
        rate = _clock_rate(first.url, first.system_id, idle_s)
        cpu = (_cpu_s(pids) - c0) / idle_s / count
        return {"armable_s": armable, "rate": rate, "cpu": cpu}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boot-speedup", type=float, default=5.0)
    ap.add_argument("--counts", default="1,6")
    ap.add_argument("--idle", type=float, default=10.0, help="idle seconds measured after boot")
    args = ap.parse_args(argv)
    print(f"{'instances':>9}  {'boot':>14}  {'armable (s)':>11}  {'clock after':>11}  {'CPU idle / inst':>15}")
    for n in (int(c) for c in args.counts.split(",")):
        for label, boot in (("speedup 1", None), (f"boot {args.boot_speedup:g}", args.boot_speedup)):
            r = _one(n, boot, args.idle)
            print(f"{n:9d}  {label:>14}  {r['armable_s']:11.1f}  {r['rate']:10.3f}x  {100 * r['cpu']:14.1f}%",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
