"""An operator's override on real ArduCopter SITL, against a clean run of the same fleet.

``mission/sitl_quad.toml`` flown as a user flies it (``gfmav sitl`` + ``gfmav run``); in the
second run a ground station on follower A1's SERIAL1 (``tcp:127.0.0.1:5762+10 I``, the
port ArduCopter SITL keeps for a second ground station) switches it to LOITER at mission
time 8 s and back to GUIDED at 16 s. Prints, for both runs, the exit status, safety events,
final tracking error and what A1's agent said (the override, the hand-back).

Not part of the suite: ``gfmav sitl`` starts instances 0-5 of the mission, whose TCP ports
are fixed by the instance number, so it must not run beside another SITL fleet. About 4
minutes (two boots of 45 s, two 30 s missions). Measured 2026-12-25: clean, exit 0, 0
events, final tracking error 0.154 m; override logged at 8.08 s, handed back at 16.18 s,
exit 0, 0 events, final tracking error 0.340 m (A1 flew 8 s under its pilot: in LOITER with
SITL's default throttle it came down to the ground, and climbed back at 1 m/s after).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
GFMAV = [sys.executable, "-m", "gfmav"]
MISSION = "mission/sitl_quad.toml"
LOITER, GUIDED = 5, 4          # ArduCopter custom modes
ml = mavutil.mavlink


def _mission_time(run: Path) -> float:
    path = run / "agents" / "A2.jsonl"
    if not path.exists():
        return -1.0
    t = -1.0
    for line in path.read_text().splitlines()[-3:]:
        try:
            t = json.loads(line).get("t", t)
        except ValueError:
            pass  # a line being written
    return t


def fly(work: Path, override: bool) -> dict:
    sitl = subprocess.Popen([*GFMAV, "sitl", MISSION, "--json", "--workdir", str(work / "sitl"),
                             "--base-port", "15550"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        doc = json.loads(sitl.stdout.readline())
        a1 = next(v for v in doc["vehicles"] if v["agent"] == "A1")
        argv = doc["run"].split()[2:]      # after "gfmav run"
        run = work / "run"
        proc = subprocess.Popen([*GFMAV, "run", *argv, "--out", str(run)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(ln.rstrip() for ln in proc.stdout),
                         daemon=True).start()
        events: dict[str, float] = {}
        if override:
            gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{5762 + 10 * a1['instance']}",
                                             source_system=250)
            gcs.wait_heartbeat(timeout=10)
        while proc.poll() is None:
            t = _mission_time(run)
            if override and "loiter" not in events and t >= 8.0:
                gcs.mav.set_mode_send(a1["sysid"], ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER)
                events["loiter"] = t
            if override and "guided" not in events and t >= 16.0:
                gcs.mav.set_mode_send(a1["sysid"], ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
                events["guided"] = t
            if override:
                gcs.recv_match(blocking=False)
            time.sleep(0.05)
        m = json.loads((run / "metrics.json").read_text())
        said = [ln for ln in lines if ln.startswith("[A1]")
                and ("override" in ln or "handed back" in ln or "re-engag" in ln or "released" in ln)]
        return {"exit": proc.returncode, "events": events, "safety_events": m["safety_violations"],
                "final_m": m["final_tracking_error_max"], "A1": said}
    finally:
        sitl.terminate()
        sitl.wait(60)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        for name, override in (("clean", False), ("override", True)):
            r = fly(Path(tmp) / name, override)
            print(f"{name}: exit {r['exit']}, {r['safety_events']} safety events, final "
                  f"tracking error {r['final_m']:.3f} m, operator at {r['events']}")
            for line in r["A1"]:
                print(f"  {line}")


if __name__ == "__main__":
    main()
