"""How many stub vehicles one process holds at 50 Hz telemetry with setpoints streaming.

For each fleet size N, one process runs N stub vehicles (one asyncio loop, real time,
100 Hz physics) streaming LOCAL_POSITION_NED, GLOBAL_POSITION_INT and ATTITUDE at 50 Hz
each (plus HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION), every vehicle armed
and flying in OFFBOARD; a separate client process streams a velocity setpoint to every
vehicle at 50 Hz and counts what arrives from a sample of 10 vehicles. Printed per N: the
LOCAL_POSITION_NED rate received per sampled vehicle (mean, min), all messages per second
(extrapolated from the sample), setpoints sent per second and the share the vehicles took, the
stub process's CPU (``time.process_time``, % of one core), and how far simulated time
lagged behind real time. N = 1 is the baseline measured in the same run. A fleet size
"holds" when the sampled vehicles receive >= 95 % of the 50 Hz stream, >= 99 % of the
setpoints are taken, no vehicle falls into the offboard-loss failsafe and the stub keeps
real time.

    .venv/bin/python bench/bench_stub.py [--sizes 1,25,50,100,150] [--seconds 5] [--no-sitl]

Then, when an ArduCopter SITL binary is at hand, one SITL instance's CPU with the same three
streams at 50 Hz, beside the stub's CPU per vehicle.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import selectors
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gfmav.mavlink.codec import Codec, mavlink2, position_target_type_mask  # noqa: E402
from gfmav.vehicle import load_vehicle  # noqa: E402
from sim_stub.server import StubServer, StubThread  # noqa: E402
from sim_stub.vehicle import StubVehicle  # noqa: E402

RATE_HZ = 50.0
LPN = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
SAMPLE = 10
"""Vehicles whose telemetry the client counts."""


def _ports_free(base: int, n: int) -> bool:
    for port in [base + i for i in range(n)] + [base + n + i for i in range(n)]:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def _client(base: int, n: int, warmup_s: float, seconds: float, ready, go, results) -> None:
    """Stream setpoints to every vehicle at RATE_HZ; count LOCAL_POSITION_NED per vehicle."""
    sel = selectors.DefaultSelector()
    socks = []
    # Every vehicle gets setpoints from the port it streams to (so that it has no second
    # peer), but only a sample of streams is read: reading them all would make this
    # process, not the stub, the bottleneck. Unread sockets just drop what overflows.
    sampled = set(range(0, n, max(1, n // SAMPLE)))
    for i in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        if i in sampled:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sel.register(s, selectors.EVENT_READ, i)
        socks.append(s)
    mask = position_target_type_mask(vel_ne=True, vel_d=True)
    frames = []
    for i in range(n):
        gcs = Codec(255, 190)
        frames.append([gcs.encode(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, i % 255 + 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
            2.0 * math.cos(k / 8), 2.0 * math.sin(k / 8), 0, 0, 0, 0, 0, 0)) for k in range(50)])
    ready.set()
    go.wait(60)
    counts = [0] * n
    received = 0
    t0 = time.monotonic()
    t_count, t_end = t0 + warmup_s, t0 + warmup_s + seconds
    period = 1.0 / RATE_HZ
    next_send = t0
    k = 0
    round_times = []
    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        if now >= next_send:
            for i, s in enumerate(socks):
                s.sendto(frames[i][k % 50], ("127.0.0.1", base + n + i))
            k += 1
            round_times.append(now)
            next_send += period
        for key, _ in sel.select(timeout=max(0.0, min(next_send, t_end) - time.monotonic())):
            s, i = key.fileobj, key.data
            while True:
                try:
                    data = s.recv(2048)
                except BlockingIOError:
                    break
                if now >= t_count and len(data) > 10 and data[0] == 0xFD:
                    received += 1
                    if int.from_bytes(data[7:10], "little") == LPN:
                        counts[i] += 1
    for s in socks:
        s.close()
    results.put(([counts[i] for i in sorted(sampled)], received, round_times))


EXTRA_FAST = (mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink2.MAVLINK_MSG_ID_ALTITUDE,
              mavlink2.MAVLINK_MSG_ID_VFR_HUD, mavlink2.MAVLINK_MSG_ID_ODOMETRY)
"""The PX4 flavour's other streams at the telemetry rate, off unless ``--all-streams`` (as a
controller's SET_MESSAGE_INTERVAL -1 would turn them off)."""


def run_fleet(n: int, seconds: float, warmup_s: float = 1.5, all_streams: bool = False,
              fleet: bool = True) -> dict:
    prof = load_vehicle(Path(__file__).resolve().parent.parent / "vehicles"
                        / "multirotor_velocity.toml")
    import random
    rng = random.Random(n)
    base = rng.randrange(20000, 39000 - 2 * n)
    while not _ports_free(base, n):
        base = rng.randrange(20000, 39000 - 2 * n)
    ctx = mp.get_context("spawn")
    ready, go, results = ctx.Event(), ctx.Event(), ctx.Queue()
    client = ctx.Process(target=_client, args=(base, n, warmup_s, seconds, ready, go, results),
                         daemon=True)
    client.start()
    ready.wait(30)
    server = StubServer(speedup=1.0, fleet=fleet)
    vehicles = []
    for i in range(n):
        v = StubVehicle(prof, system_id=i % 255 + 1, telemetry_rate_hz=RATE_HZ)
        # Flying in OFFBOARD from the start, so that every step runs the full model.
        v.arm()
        v.alt_m = v.alt_target_m = 10.0
        v.set_mode("OFFBOARD")
        if not all_streams:
            for mid in EXTRA_FAST:
                v.set_stream(mid, 0)
        # its setpoint stream already running: the first setpoint taken before the clock starts
        v.handle(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, v.system_id, 1, mavlink2.MAV_FRAME_LOCAL_NED,
            position_target_type_mask(vel_ne=True, vel_d=True), 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0))
        server.add(v, remote=("127.0.0.1", base + i), local=("127.0.0.1", base + n + i))
        vehicles.append(v)
    with StubThread(server) as stub:
        go.set()
        time.sleep(warmup_s)        # benchmark pacing, not synchronisation
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu1, wall1 = time.process_time(), time.monotonic()
        lag = stub.call(lambda: server.clock.now() - min(v.t for v in server.vehicles))
        # at the end of the window: once the client stops, every vehicle fails safe 1 s later
        failsafes = stub.call(lambda: sum(v.counters.failsafes for v in server.vehicles))
        counts, received, round_times = results.get(timeout=30)
        taken, before = -1, 0
        while taken != before:       # let the loop handle what is still queued
            before = taken
            time.sleep(0.1)
            taken = stub.call(lambda: sum(v.counters.setpoints for v in server.vehicles))
        rows = stub.call(lambda: [(f.fast_steps, f.slow_steps, f.batched_setpoints)
                                  for f in server.fleets])
        overruns = server.overruns
    client.join(10)
    wall = wall1 - wall0
    # monotonic time is shared by the processes: count the rounds inside the stub's window
    sent_per_s = sum(wall0 <= t < wall1 for t in round_times) * n / wall
    rates = sorted(c / seconds for c in counts)
    return {
        "n": n, "cpu_pct": 100.0 * (cpu1 - cpu0) / wall,
        "lpn_hz_mean": sum(rates) / len(rates), "lpn_hz_min": rates[0],
        "msgs_per_s": received / seconds * n / len(rates),
        "taken_pct": 100.0 * taken / (len(round_times) * n),
        "sent_per_s": sent_per_s, "lag_s": lag, "failsafes": failsafes, "overruns": overruns,
        "row_pct": (100.0 * sum(r[0] for r in rows) / max(1, sum(r[0] + r[1] for r in rows))
                    if rows else 0.0),
        "batched_pct": 100.0 * sum(r[2] for r in rows) / max(1, taken),
    }


def sitl_baseline(seconds: float) -> dict | None:
    """One real ArduCopter SITL (``../shared/sitl``, found as ``gfmav sitl`` finds it) at
    ``--speedup 1``, armable and on the ground, streaming LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT and ATTITUDE at 50 Hz to this process: its CPU (``/proc``, % of one
    core) and the rates received. None when no SITL binary is at hand."""
    import tempfile

    from pymavlink import mavutil

    from gfmav.errors import GfmavError
    from gfmav.mavlink.geo import GeoPoint
    from gfmav.sitl import SitlFleet, SitlInstance, find_binary

    try:
        binary = find_binary(None)
    except GfmavError:
        return None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    tick = os.sysconf("SC_CLK_TCK")

    def cpu_s(pid: int) -> float:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / tick

    with tempfile.TemporaryDirectory() as tmp:
        inst = SitlInstance("bench", instance=47, system_id=1,
                            home=GeoPoint(47.397742, 8.545594, 488.0), serial0_port=port,
                            workdir=Path(tmp) / "sitl")
        with SitlFleet([inst], binary=binary, detach=False) as fleet:
            fleet.wait_armable(180.0)
            pid = fleet.pids["bench"]
            conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
            conn.wait_heartbeat(timeout=10)
            for _ in range(3):
                for mid in (LPN, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                            mavlink2.MAVLINK_MSG_ID_ATTITUDE):
                    conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               mid, 1e6 / RATE_HZ, 0, 0, 0, 0, 0)
                time.sleep(0.3)
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                conn.recv_match(blocking=True, timeout=0.1)
            counts: dict[str, int] = {}
            c0, w0 = cpu_s(pid), time.monotonic()
            while time.monotonic() - w0 < seconds:
                m = conn.recv_match(blocking=True, timeout=0.1)
                if m is not None:
                    counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
            c1, w1 = cpu_s(pid), time.monotonic()
            conn.close()
    wall = w1 - w0
    return {"cpu_pct": 100.0 * (c1 - c0) / wall,
            "hz": {k: v / wall for k, v in sorted(counts.items()) if v / wall >= 1.0}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1,25,50,100,150")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--all-streams", action="store_true",
                   help="keep every PX4 stream at 50 Hz (ATTITUDE_QUATERNION, ALTITUDE, VFR_HUD, "
                        "ODOMETRY too: ~365 messages/s per vehicle)")
    p.add_argument("--engine", choices=("fleet", "vehicles"), default="fleet",
                   help="fleet: vehicles in steady flight stepped as array rows (sim_stub.fleet); "
                        "vehicles: one Python step per vehicle")
    p.add_argument("--baseline-n", type=int, default=100,
                   help="also run this many vehicles one Python step each, as the baseline (0: no)")
    p.add_argument("--no-sitl", action="store_true",
                   help="skip the ArduCopter SITL baseline (run when a SITL binary is found)")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    if sizes[0] != 1:
        sizes.insert(0, 1)
    streams = "7 streams (--all-streams)" if args.all_streams else "3 streams"
    print(f"stub fleet benchmark: {os.cpu_count()} CPUs, telemetry {RATE_HZ:g} Hz x {streams}, "
          f"setpoints {RATE_HZ:g} Hz, physics 100 Hz, {args.seconds:g} s per size")
    print(f"{'N':>5} {'CPU %':>7} {'LPN Hz mean':>12} {'LPN Hz min':>11} {'msgs/s':>8} "
          f"{'sent/s':>7} {'taken %':>8} {'lag s':>6} {'fs':>3} {'rows %':>6} {'batch %':>7} holds")
    base = None
    held = 0
    results = []
    runs = [(n, args.engine == "fleet") for n in sizes]
    if args.baseline_n and args.engine == "fleet":
        runs.append((args.baseline_n, False))
    for n, fleet in runs:
        r = run_fleet(n, args.seconds, all_streams=args.all_streams, fleet=fleet)
        if not fleet and args.engine == "fleet":
            print(f"baseline, one Python step per vehicle (StubServer(fleet=False)), N = {n}: "
                  f"{r['cpu_pct']:.1f} % CPU, LPN {r['lpn_hz_min']:.1f} Hz min, "
                  f"{r['failsafes']} failsafes")
            continue
        results.append(r)
        ok = (r["lpn_hz_min"] >= 0.95 * RATE_HZ and r["lag_s"] < 0.5 and r["failsafes"] == 0
              and r["taken_pct"] >= 99.0)
        if ok:
            held = max(held, n)
        print(f"{r['n']:>5} {r['cpu_pct']:>7.1f} {r['lpn_hz_mean']:>12.1f} "
              f"{r['lpn_hz_min']:>11.1f} "
              f"{r['msgs_per_s']:>8.0f} {r['sent_per_s']:>7.0f} {r['taken_pct']:>8.1f} "
              f"{r['lag_s']:>6.2f} "
              f"{r['failsafes']:>3} {r['row_pct']:>6.1f} {r['batched_pct']:>7.1f} "
              f"{'yes' if ok else 'no'}", flush=True)
        if base is None:
            base = r
    print(f"baseline (N=1): {base['cpu_pct']:.1f} % CPU; largest fleet holding 50 Hz: {held}")
    if not args.no_sitl:
        sitl = sitl_baseline(args.seconds)
        if sitl is None:
            print("ArduCopter SITL: no binary at hand (../shared/sitl/arducopter or $GFMAV_SITL)")
        else:
            rates = ", ".join(f"{k} {v:.0f} Hz" for k, v in sitl["hz"].items())
            largest = next((r for r in results if r["n"] == held), None)
            per = "" if largest is None else (f"; the stub: {largest['cpu_pct'] / largest['n']:.2f} % "
                                              f"per vehicle at N = {held}, flying with setpoints")
            print(f"one ArduCopter SITL (--speedup 1, on the ground, streams asked at 50 Hz: "
                  f"{rates}): {sitl['cpu_pct']:.1f} % CPU{per}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
