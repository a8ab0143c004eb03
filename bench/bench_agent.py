"""What one live agent costs per tick, and how many agents a machine drives at 50 Hz.

1. One follower's tick, split into the core step and the I/O around it, in µs (median and
   p99 over ``--iterations`` calls each), against an empty call timed the same way:
   (a) ``SampledFollower.tick`` of follower 5 of the default mission on inputs replayed from
   its offline sampled twin: four communication peers with ``η̂`` and velocity, its leader and
   its two field partners, ``t`` advanced by the period with ±1 ms of jitter and a lead of
   1.5 ms (what live runs measure); also with its own neighbourhood (two peers);
   (b) the setpoint out: ``Autopilot.setpoint`` + encode + ``sendto`` through a
   ``VehicleClient`` to a UDP sink on loopback; (c) telemetry in: one LOCAL_POSITION_NED and
   one GLOBAL_POSITION_INT datagram through ``Codec.decode`` (and through the
   ``VehicleClient``, sample update included); (d) state out: a ``StateMsg`` built and put by
   ``StatePublisher`` on a real Zenoh session (tcp on loopback, scouting off), a second
   session subscribed, each put on an idle link as in a live loop; (e) neighbours in:
   ``NeighbourTable.snapshot`` after each of four neighbours has published one new state
   from the other session (and the agent's conversion of the snapshot to core ``Peer`` objects).
2. A live run of the default mission: ``gfmav stub`` in a process, every agent in a process
   of its own (``run_mission``), ``--t-end`` s of mission: loop figures per agent from their
   tick logs; neighbour ages (the agents' own p99, and p50/p99 reconstructed from every state
   message as a tap session on the same bus received it); CPU per simulated second, as the
   agents' ``cpu_s`` less an agent's start-up (imports and design, measured in a process of
   its own in this run) and as the CPU the processes used during the ticks (from /proc).
   Baseline: the agents' tick timing with nothing in the tick (an empty asyncio loop in a
   process of its own, alone, before the run): what the machine's timers and scheduler allow.
3. How many agents one process drives at 50 Hz: ``run_mission(in_process=True)`` (all agents
   in one asyncio loop) on generated missions of ``--agents`` agents (groups of up to 9
   followers on rotating rings, each group with its own leader, the paper's two follower
   models alternating, same-group fields) against as many stub vehicles, ``--t-end-scale`` s
   each. Baselines: the empty loop again, and the default mission (9 agents). A size holds
   when its slowest agent ticks at >= 49 Hz, its worst p99 period is <= 30 ms and every
   agent exits cleanly.

4. Lockstep against free-running: the default mission, ``--t-end-fidelity`` s (default its
   40 s horizon), once with ``gfmav stub --lockstep`` and agents on the vehicles' clock (what
   ``gfmav demo`` runs), once free-running on the wall clock (the baseline, same run): each
   against its offline twin started from the run's measured states (the final tracking error
   of the fidelity criterion, the largest ``η̂`` deviation), and the real-time factor (mission
   seconds per wall second over the ticks, slowest agent).

5. Many agents hosted in one process (``run_mission(in_process=True)``, what ``gfmav run
   --in-process`` runs: one Zenoh session whose agents hand their states to each other in the
   process, the followers' core steps batched by :class:`gfmav.runtime.agent.TickBatcher`), in
   lockstep against one ``gfmav stub --lockstep``: the core step's CPU per follower-tick for 1,
   10 and 100 followers (batched, against each follower ticked alone in the same twin run),
   then live runs of ``--hosted`` agents (the default mission, and generated ones): the
   real-time factor while every agent ticks, the process's CPU per agent-tick, the followers
   per batch, agents that started late, and the final tracking error against the offline twin.

UDP ranges and TCP ports are picked free at run time (never 14540 or 7447), so a running demo
is not disturbed. A part that fails is reported and the next one runs; the exit status is 0.
About four minutes; ``--quick`` (500 calls, 3-5 s runs, part 3 with 20 agents) about two.

    .venv/bin/python bench/bench_agent.py [--quick] [--t-end 8] [--agents 9,20,38] [--out DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gfmav.bus.keys import all_state_key, state_key
from gfmav.bus.neighbours import NeighbourTable, StatePublisher
from gfmav.bus.payload import PayloadError, StateMsg, decode, encode
from gfmav.bus.session import open_session
from gfmav.core.design import design
from gfmav.mavlink.codec import Codec, mavlink2
from gfmav.mavlink.geo import GeoPoint
from gfmav.mission import load_mission
from gfmav.runtime.agent import FREE_RUNNING_HOLD_S, AgentOptions, AgentProcess
from gfmav.runtime.autopilot import strategy_for
from gfmav.runtime.supervisor import free_port, free_udp_base, loop_summary, read_tick_log, run_mission
from gfmav.runtime.vehicle import VehicleClient
from gfmav.sampled_sim import follower_controllers, simulate_sampled

ROOT = Path(__file__).resolve().parent.parent
FOLLOWER = "5"
LEAD_S = 1.5e-3
"""Lead the core step compensates (live runs of the default mission measure 1-2 ms)."""
JITTER_S = 1e-3
STUB_LISTEN_OFFSET = 40
"""The PX4 port layout of ``gfmav stub``: instance i streams to base+i from base+40+i."""
HOLD_RATE_HZ = 49.0
HOLD_P99_MS = 30.0
PER_GROUP = 9


def _pct(a, q) -> float:
    a = np.asarray(a, float)
    return float(np.percentile(a, q)) if a.size else math.nan


def _f(x, spec: str = ".1f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _failed(part: str, exc: BaseException) -> str:
    last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
    msg = f"{part} failed: {type(exc).__name__}: {exc}{where}"
    print(msg)
    return msg



def _timed(fn, n: int, arg=lambda k: (), prep=None, warmup: int = 100) -> np.ndarray:
    """µs per call of ``fn(*arg(k))`` for k = warmup..warmup+n-1 (the first ``warmup``
    calls are not kept); ``prep(k)`` runs untimed before each call."""
    pc = time.perf_counter_ns
    out = np.empty(n)
    gc.collect()
    for k in range(warmup + n):
        a = arg(k)
        if prep is not None:
            prep(k)
        t0 = pc()
        fn(*a)
        dt = pc() - t0
        if k >= warmup:
            out[k - warmup] = dt
    return out * 1e-3


def _noop(*args) -> None:
    return None


@dataclass
class _Replay:
    """The default mission's sampled twin, one row per tick, cycled for longer benches."""

    t: np.ndarray
    y: np.ndarray
    vel: np.ndarray
    eta: np.ndarray
    x0: np.ndarray
    u: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


def _replay(mission, d, ticks: int) -> _Replay:
    run = simulate_sampled(mission, d, t_end=ticks / mission.rate_hz)
    vel = np.stack([run.x[:, i, :a.vehicle.model.n] @ (a.vehicle.model.C @ a.vehicle.model.A).T
                    for i, a in enumerate(mission.followers)], axis=1)
    return _Replay(t=run.t, y=run.y, vel=vel, eta=run.eta, x0=run.x0, u=run.u)


def _wait(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not within {timeout_s:g} s")
        time.sleep(1e-4)


def bench_costs(n: int) -> None:
    from gfmav.core.sampled import Peer

    mission = load_mission()
    d = design(mission.problem())
    fids = [a.id for a in mission.followers]
    i5 = fids.index(FOLLOWER)
    a5 = mission.followers[i5]
    peer_ids = ["6", "7", "1", "2"]
    own_ids = [fids[j] for j in np.flatnonzero(d.topology.adjacency[i5])]
    partners = ["6", "7"]
    g5 = [g.id for g in mission.groups].index(a5.group)
    period = 1.0 / mission.rate_hz
    warm = 100
    total = n + warm
    rep = _replay(mission, d, min(total, 500))
    rng = np.random.default_rng(1)
    jitter = rng.uniform(-JITTER_S, JITTER_S, total)
    age = rng.uniform(0.0, period, (total, 8))
    C0, A0 = d.C0, d.A0
    print(f"Part 1: per-tick cost of follower {FOLLOWER} of the default mission, µs over {n} "
          f"calls each ({warm} warm-up calls first)")

    def peer(k: int, fid: str, slot: int) -> Peer:
        r, j = k % len(rep), fids.index(fid)
        return Peer(y=rep.y[r, j].copy(), vel=rep.vel[r, j].copy(), eta=rep.eta[r, j].copy(),
                    yhat=C0 @ rep.eta[r, j], stamp_s=k * period - age[k, slot])

    def leader(k: int) -> Peer:
        x0 = rep.x0[k % len(rep), g5]
        return Peer(y=C0 @ x0, vel=C0 @ A0 @ x0, eta=x0.copy(), yhat=C0 @ x0,
                    stamp_s=k * period - age[k, 7])

    def core_args(ids):
        out = []
        for k in range(total):
            r = k % len(rep)
            by_id = {f: peer(k, f, s) for s, f in enumerate(dict.fromkeys(ids + partners))}
            out.append((k * period + jitter[k], rep.y[r, i5].copy(), rep.vel[r, i5].copy(),
                        [(1.0, by_id[f]) for f in ids], leader(k), [by_id[f] for f in partners]))
        return out

    rows: dict[str, np.ndarray] = {}
    args4 = core_args(peer_ids)
    rows["baseline"] = _timed(_noop, n, lambda k: args4[k], warmup=warm)
    ctl = follower_controllers(mission, d, period, True, lead_s=LEAD_S)[i5]
    rows["a"] = _timed(ctl.tick, n, lambda k: args4[k], warmup=warm)
    argso = core_args(own_ids)
    ctl = follower_controllers(mission, d, period, True, lead_s=LEAD_S)[i5]
    rows["a_own"] = _timed(ctl.tick, n, lambda k: argso[k], warmup=warm)

    asyncio.run(_mavlink_costs(mission, a5, rep, i5, n, warm, rows))
    _zenoh_costs(mission, d, rep, i5, n, warm, rows)

    def line(key: str, label: str) -> None:
        a = rows.get(key)
        if a is None:
            print(f"  {label:64} {'-':>8} {'-':>8}")
        else:
            print(f"  {label:64} {np.median(a):8.1f} {_pct(a, 99):8.1f}")

    print(f"  {'':64} {'median':>8} {'p99':>8}")
    line("baseline", "baseline: an empty call between two perf_counter_ns")
    line("a", "(a) core: SampledFollower.tick (4 peers, leader, 2 fields)")
    line("a_own", "    its own neighbourhood (2 peers, leader, 2 fields)")
    line("b", "(b) MAVLink out: Autopilot.setpoint + encode + sendto")
    line("b_build", "    Autopilot.setpoint alone (the message built)")
    line("b_encode", "    Codec.encode alone")
    line("c", "(c) MAVLink in: decode LOCAL_POSITION_NED + GLOBAL_POSITION_INT")
    line("c_client", "    through VehicleClient (+ the sample in the mission frame)")
    line("d", "(d) Zenoh out: StateMsg built + StatePublisher.publish")
    line("d_build", "    StateMsg built alone")
    line("d_encode", "    payload encode alone")
    line("e", "(e) Zenoh in: NeighbourTable.snapshot, 4 new states")
    line("e_peers", "    + conversion to core Peers (AgentProcess._peers)")
    parts = ["a", "b", "c", "d", "e"]
    if all(k in rows for k in parts):
        med = {k: float(np.median(rows[k])) for k in parts}
        tot = sum(med.values())
        io = tot - med["a"]
        print(f"  per tick (a)+(b)+(c)+(d)+(e), medians: {tot:.1f} µs, of which core "
              f"{med['a']:.1f} µs ({100 * med['a'] / tot:.0f} %), I/O {io:.1f} µs "
              f"({100 * io / tot:.0f} %); sum of p99s {sum(_pct(rows[k], 99) for k in parts):.1f} µs")
        print("  the same with the agent's own paths (c) -> VehicleClient, (e) -> _peers: "
              + (f"{tot - med['c'] - med['e'] + np.median(rows['c_client']) + np.median(rows['e_peers']):.1f} µs"
                 if "c_client" in rows and "e_peers" in rows else "-"))
    else:
        print("  per tick: not all parts measured, no total")
    print("  every row includes the baseline (not subtracted); a live agent also receives "
          "LOCAL_POSITION_NED at 100 Hz (2 per tick), GLOBAL_POSITION_INT at 5 Hz, and writes "
          "a JSON log line and every 5th tick a telemetry message")


async def _mavlink_costs(mission, a5, rep, i5, n, warm, rows) -> None:
    total = n + warm
    profile = a5.vehicle
    strategy = strategy_for(profile.autopilot, profile.frame, log=lambda s: None)
    o = mission.origin
    origin = GeoPoint(o.lat_deg, o.lon_deg, o.alt_m)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sink.bind(("127.0.0.1", 0))
    v = None
    try:
        v = await VehicleClient(f"udpout:127.0.0.1:{sink.getsockname()[1]}", origin,
                                a5.instance + 1).open()
        v.sysid = a5.instance + 1
        us = [rep.u[k % len(rep), i5, :profile.model.m].copy() for k in range(total)]

        def send(u):
            v.send(strategy.setpoint(v, profile.input, u, a5.altitude_m))

        try:
            rows["b"] = _timed(send, n, lambda k: (us[k],), warmup=warm)
            rows["b_build"] = _timed(strategy.setpoint, n, lambda k: (
                v, profile.input, us[k], a5.altitude_m), warmup=warm)
            msg = strategy.setpoint(v, profile.input, us[0], a5.altitude_m)
            rows["b_encode"] = _timed(v.link.codec.encode, n, lambda k: (msg,), warmup=warm)
        except Exception as e:
            _failed("(b) MAVLink out", e)
    finally:
        if v is not None:
            v.close()
        sink.close()
    try:
        _mavlink_in(a5, origin, rep, i5, n, warm, rows)
    except Exception as e:
        _failed("(c) MAVLink in", e)


def _mavlink_in(a5, origin, rep, i5, n, warm, rows) -> None:
    from gfmav.mavlink.geo import LocalTangentPlane

    total = n + warm
    sysid = a5.instance + 1
    vehicle = Codec(sysid)
    plane = LocalTangentPlane(origin)
    lpn, gpi = [], []
    for k in range(total):
        r = k % len(rep)
        (pn, pe), (vn, ve) = rep.y[r, i5], rep.vel[r, i5]
        tb = 20 * k + 1000
        lat, lon, alt = plane.to_geodetic(float(pn), float(pe), -a5.altitude_m)
        lpn.append(vehicle.encode(mavlink2.MAVLink_local_position_ned_message(
            tb, float(pn), float(pe), -a5.altitude_m, float(vn), float(ve), 0.0)))
        gpi.append(vehicle.encode(mavlink2.MAVLink_global_position_int_message(
            tb, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), int(a5.altitude_m * 1e3),
            int(vn * 100), int(ve * 100), 0, 0)))
    gcs = Codec(255, 190)
    dec = gcs.decode(lpn[0]).messages + gcs.decode(gpi[0]).messages
    if [m.get_type() for m in dec] != ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"]:
        raise RuntimeError(f"decoded {[m.get_type() for m in dec]}")
    rows["c"] = _timed(lambda a, b: (gcs.decode(a), gcs.decode(b)), n,
                       lambda k: (lpn[k], gpi[k]), warmup=warm)
    client = VehicleClient("udpin:127.0.0.1:1", origin, sysid)
    client.sysid = sysid
    addr = ("127.0.0.1", 2)

    def through(a, b):
        client.link._received(b, addr, True)
        client.link._received(a, addr, True)

    rows["c_client"] = _timed(through, n, lambda k: (lpn[k], gpi[k]), warmup=warm)
    if client.sample is None or client.samples < n:
        raise RuntimeError(f"VehicleClient made {client.samples} samples of {n + warm} datagrams")


def _zenoh_costs(mission, d, rep, i5, n, warm, rows) -> None:
    total = n + warm
    port = free_port()
    received: deque = deque()
    try:
        a = open_session(listen=(f"tcp/127.0.0.1:{port}",))
    except Exception as e:
        _failed("(d, e) Zenoh sessions", e)
        return
    b = None
    try:
        b = open_session(connect=(f"tcp/127.0.0.1:{port}",),
                         listen=(f"tcp/127.0.0.1:{free_port()}",))
        sub = b.declare_subscriber(state_key(mission.name, FOLLOWER),
                                   lambda s: received.append(1))
        pub = StatePublisher(a, mission.name, FOLLOWER)
        _wait(lambda: pub.matched, 10.0, "the subscriber of the state key")
        C0 = d.C0
        data = [(rep.y[k % len(rep), i5], rep.vel[k % len(rep), i5], rep.eta[k % len(rep), i5])
                for k in range(total)]

        def build(k, y, vel, eta):
            return StateMsg(agent=FOLLOWER, seq=k, stamp_s=0.02 * k, wall_s=time.time(),
                            y=tuple(map(float, y)), yhat=tuple(map(float, C0 @ eta)),
                            degraded=False, leader=False, vel=tuple(map(float, vel)),
                            eta=tuple(map(float, eta)))

        published = [0]

        def idle_link(k):
            # a live agent publishes once a period: each put starts on an idle session
            try:
                _wait(lambda: len(received) >= published[0], 0.05, "the previous state")
            except TimeoutError:
                pass
            published[0] += 1

        try:
            rows["d"] = _timed(lambda *x: pub.publish(build(*x)), n, lambda k: (k, *data[k]),
                               prep=idle_link, warmup=warm)
            rows["d_build"] = _timed(build, n, lambda k: (k, *data[k]), warmup=warm)
            msg = build(0, *data[0])
            rows["d_encode"] = _timed(encode, n, lambda k: (msg,), warmup=warm)
            try:
                _wait(lambda: len(received) >= total, 1.0, "every state")
            except TimeoutError:
                print(f"  (d): {len(received)} of {total} published states arrived")
        except Exception as e:
            _failed("(d) Zenoh out", e)
        sub.undeclare()
        pub.close()
        try:
            _neighbours_in(mission, d, a, b, data, n, warm, rows)
        except Exception as e:
            _failed("(e) Zenoh in", e)
    finally:
        if b is not None:
            b.close()
        a.close()


def _neighbours_in(mission, d, a, b, data, n, warm, rows) -> None:
    names = ["6", "7", "L2", "4"]
    pubs = [StatePublisher(a, mission.name, x) for x in names]
    table = NeighbourTable(b, mission.name, names)
    try:
        _wait(lambda: all(p.matched for p in pubs), 10.0, "the neighbour table's subscribers")
        C0 = d.C0
        seq, resent, sent = [0], [0], [0]

        def publish_all(k):
            y, vel, eta = data[k % len(data)]
            todo = list(range(len(names)))
            for attempt in range(50):
                seq[0] += 1
                for i in todo:
                    pubs[i].publish(StateMsg(
                        agent=names[i], seq=seq[0], stamp_s=0.02 * seq[0], wall_s=time.time(),
                        y=tuple(map(float, y)), yhat=tuple(map(float, C0 @ eta)),
                        vel=tuple(map(float, vel)), eta=tuple(map(float, eta))))
                sent[0] += len(todo)
                resent[0] += len(todo) if attempt else 0
                # the table's inbox is where its Zenoh callback hands each payload over
                try:
                    _wait(lambda todo=todo: all(table._inbox[names[i]] for i in todo), 0.05,
                          "new states")
                    return
                except TimeoutError:
                    todo = [i for i in todo if not table._inbox[names[i]]]
            raise TimeoutError(f"states of {[names[i] for i in todo]} do not arrive")

        publish_all(0)
        if len(table.snapshot()) != len(names):
            raise RuntimeError("the table does not see the four neighbours")
        agent = AgentProcess(mission, FOLLOWER, AgentOptions(priority=False), log=lambda s: None,
                             d=d)
        agent._table = table
        # interleaved, so that both rows see the same machine
        calls = (table.snapshot, lambda: agent._peers(time.monotonic(), 0.0))
        both = _timed(lambda k: calls[k % 2](), 2 * n, arg=lambda k: (k,), prep=publish_all,
                      warmup=warm)
        rows["e"], rows["e_peers"] = both[warm % 2::2], both[(warm + 1) % 2::2]
        if resent[0]:
            print(f"  (e): {resent[0]} of {sent[0]} states had not arrived after 50 ms "
                  "and were published again")
    finally:
        table.close()
        for p in pubs:
            p.close()





class _Stub:
    """``gfmav stub MISSION --base-port B`` in a process of its own."""

    def __init__(self, mission, out: Path, lockstep: bool = False):
        n = len(mission.agents)
        # more vehicles than the 40 ports of the gap: they listen after the block of stream
        # ports (sim_stub.cli.private_local_offset)
        listen = STUB_LISTEN_OFFSET if n <= STUB_LISTEN_OFFSET else n
        self.base = free_udp_base(n, listen)
        self.log_path = out / "stub.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gfmav", "stub", str(mission.path), "--base-port", str(self.base)]
            + (["--lockstep"] if lockstep else []),
            stdout=self._log, stderr=subprocess.STDOUT, cwd=ROOT)
        self.urls = {a.id: f"udpin:127.0.0.1:{self.base + a.instance}" for a in mission.agents}
        self._ports = [self.base + listen + a.instance for a in mission.agents]

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        for port in self._ports:
            while True:
                if self.proc.poll() is not None:
                    tail = self.log_path.read_text().strip().splitlines()[-1:]
                    raise RuntimeError(f"gfmav stub exited ({self.proc.returncode}): "
                                       f"{tail[0] if tail else 'no output'}")
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    try:
                        s.bind(("127.0.0.1", port))
                    except OSError:
                        break  # the stub holds it
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no stub vehicle on udp {port} after {timeout_s:g} s")
                time.sleep(0.05)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


def _proc_cpu_s(pid: int | str) -> float | None:
    """utime + stime of a process from /proc, s."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _steal_s() -> float:
    """CPU time the hypervisor gave to others while this machine wanted it (all cores), s."""
    vals = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    return int(vals[7]) / os.sysconf("SC_CLK_TCK") if len(vals) > 7 else 0.0


class _CpuSampler(threading.Thread):
    """CPU seconds of this process, of its children (by role), of each one's main thread
    (where its asyncio loop runs), of every other process and the hypervisor's steal,
    sampled every ``period_s`` (other processes every 5th time) so that any window can be
    read afterwards. Per-process times are used, not /proc/stat's busy time: that one is
    sampled at timer ticks and misses most of a load that wakes at 50 Hz."""

    def __init__(self, period_s: float = 0.1):
        super().__init__(daemon=True)
        self.period_s = period_s
        self.samples: list[tuple[float, dict[str, float], dict[int, tuple[float, float]]]] = []
        self.roles: dict[int, str] = {}
        self._stop_event = threading.Event()
        self._main = threading.main_thread().native_id
        self._children = Path(f"/proc/{os.getpid()}/task/{self._main}/children")
        self._others: dict[int, float] | None = None
        self._others_s = 0.0
        self._n = 0

    def _role(self, pid: int) -> str:
        if pid not in self.roles:
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                argv = []
            self.roles[pid] = ("stub" if b"stub" in argv else "agent" if b"agent" in argv
                               else "other")
        return self.roles[pid]

    def sample(self) -> None:
        try:
            pids = [int(p) for p in self._children.read_text().split()]
        except OSError:
            pids = []
        kids = {}
        for pid in pids:
            self._role(pid)
            c, m = _proc_cpu_s(pid), _proc_cpu_s(f"{pid}/task/{pid}")
            if c is not None and m is not None:
                kids[pid] = (c, m)
        if self._n % 5 == 0:
            self._scan_others(set(pids) | {os.getpid()})
        self._n += 1
        own = {"self": _proc_cpu_s("self") or 0.0,
               "self_loop": _proc_cpu_s(f"self/task/{self._main}") or 0.0,
               "others": self._others_s, "steal": _steal_s()}
        self.samples.append((time.time(), own, kids))

    def _scan_others(self, ours: set[int]) -> None:
        """Add what every other process used since the last scan (a new one: all of it)."""
        now = {}
        for name in os.listdir("/proc"):
            if name.isdigit() and int(name) not in ours and int(name) not in self.roles:
                c = _proc_cpu_s(name)
                if c is not None:
                    now[int(name)] = c
        if self._others is not None:
            self._others_s += sum(max(c - self._others.get(pid, 0.0), 0.0)
                                  for pid, c in now.items())
        self._others = now

    def run(self) -> None:
        while not self._stop_event.wait(self.period_s):
            self.sample()

    def stop(self) -> None:
        self._stop_event.set()
        self.join(2.0)
        self.sample()

    def window(self, t0: float, t1: float) -> dict[str, float] | None:
        """CPU seconds used in [t0, t1]: ``self``, ``self_loop`` (its main thread),
        ``others``, ``steal``, and per child role (``agent``, ``stub``) with ``<role>_loop``."""
        if len(self.samples) < 2 or not (self.samples[0][0] <= t0 < t1 <= self.samples[-1][0]):
            return None
        ts = np.array([s[0] for s in self.samples])

        def used(tt, cc) -> float:
            return float(np.diff(np.interp([t0, t1], tt, cc))[0])

        out = {k: used(ts, [s[1][k] for s in self.samples]) for k in self.samples[0][1]}
        for pid, role in self.roles.items():
            pts = [(s[0], *s[2][pid]) for s in self.samples if pid in s[2]]
            if len(pts) < 2 or not (pts[0][0] <= t0 and t1 <= pts[-1][0]):
                continue
            tt, cc, mm = zip(*pts, strict=True)
            out[role] = out.get(role, 0.0) + used(tt, cc)
            out[f"{role}_loop"] = out.get(f"{role}_loop", 0.0) + used(tt, mm)
        return out


class _StateTap:
    """Every state message of a mission, with the time this process received it."""

    def __init__(self, connect: str, mission_name: str):
        self.rx: deque = deque()
        self.session = open_session(connect=(connect,), listen=(f"tcp/127.0.0.1:{free_port()}",))
        self.sub = self.session.declare_subscriber(
            all_state_key(mission_name), lambda s: self.rx.append((s.payload.to_bytes(), time.time())))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()

    def messages(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per agent: (arrival wall time, stamp_s, wall_s), in arrival order."""
        per: dict[str, list] = {}
        for data, t_rx in list(self.rx):
            try:
                m = decode(data)
            except PayloadError:
                continue
            per.setdefault(m.agent, []).append((t_rx, m.stamp_s, m.wall_s))
        return {k: tuple(np.array(c) for c in zip(*v, strict=True)) for k, v in per.items()}


@dataclass
class _Live:
    mission: object
    t_end: float
    loop: dict = field(default_factory=dict)
    codes: dict = field(default_factory=dict)
    rows: dict = field(default_factory=dict)
    lines: list = field(default_factory=list)
    epoch: float | None = None
    cpu: dict | None = None
    sampler: object = None
    """The run's :class:`_CpuSampler` (its windows: :meth:`_CpuSampler.window`)."""
    wall_s: float = 0.0
    tap: dict | None = None
    error: str | None = None

    def errors(self) -> list[str]:
        return [s for _, s in self.lines if " error: " in s]


async def _run_live(mission, d, out: Path, t_end: float, in_process: bool, stub: _Stub,
                    timeout_s: float, tap: bool, live: _Live, clock: str = "wall") -> None:
    listen = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.time()
    the_tap = _StateTap(listen, mission.name) if tap else None

    def log(s: str) -> None:
        live.lines.append((time.time(), s))

    # what an agent's task leaves unretrieved when the run is cut short goes to the run's log
    asyncio.get_running_loop().set_exception_handler(
        lambda loop, ctx: log(f"asyncio: {ctx.get('message')}: {ctx.get('exception')!r}"))

    try:
        result = await asyncio.wait_for(run_mission(
            mission, d, out, t_end=t_end, in_process=in_process, zenoh_listen=listen,
            mavlink_urls=stub.urls, log=log, clock=clock), timeout_s)
        live.loop, live.codes = result.loop, result.exit_codes
    except TimeoutError:
        live.error = f"run did not finish within {timeout_s:g} s"
        live.loop = loop_summary(out / "agents")
    finally:
        live.wall_s = time.time() - t0
        if the_tap is not None:
            live.tap = the_tap.messages()
            await asyncio.to_thread(the_tap.close)


def live_run(mission, d, out: Path, t_end: float, in_process: bool, timeout_s: float,
             tap: bool = False, clock: str = "wall") -> _Live:
    """One run of ``mission`` on stub vehicles (in lockstep with agents on the vehicles'
    clock when ``clock`` is ``vehicle``); never raises (``error`` says what failed)."""
    out.mkdir(parents=True, exist_ok=True)
    live = _Live(mission=mission, t_end=t_end)
    stub = None
    sampler = _CpuSampler()
    try:
        stub = _Stub(mission, out, lockstep=clock == "vehicle")
        stub.wait_ready()
        sampler.start()
        asyncio.run(_run_live(mission, d, out, t_end, in_process, stub, timeout_s, tap, live,
                              clock))
    except Exception as e:
        live.error = f"{type(e).__name__}: {e}"
    finally:
        if sampler.is_alive():
            sampler.stop()
        if stub is not None:
            stub.close()
    (out / "run.log").write_text("".join(f"{t:.3f} {s}\n" for t, s in live.lines))
    for a in mission.agents:
        live.rows[a.id] = read_tick_log(out / "agents" / f"{a.id}.jsonl")[0]
    live.epoch = _epoch(live)
    live.sampler = sampler
    if live.epoch is not None:
        live.cpu = sampler.window(live.epoch, live.epoch + t_end)
    return live


def _epoch(live: _Live) -> float | None:
    """Start of the mission (unix s): from the state messages (``wall_s - stamp_s``) or the
    agents' ``mission starts in X s`` lines."""
    if live.tap:
        e = [w - s for _, s, w in (v for v in live.tap.values()) for s, w in zip(s, w, strict=True)
             if s > 0.05]
        if e:
            return float(np.median(e))
    for t, s in live.lines:
        if "mission starts in " in s:
            try:
                return t + float(s.split("mission starts in ")[1].split()[0])
            except ValueError:
                continue
    return None


def _series(rows: list[dict], key: str) -> np.ndarray:
    return np.array([r[key] for r in rows if r.get(key) is not None], float)


def _periods_ms(rows: list[dict]) -> np.ndarray:
    t = np.sort(_series(rows, "t"))
    return np.diff(t) * 1e3


def _reconstructed_ages_ms(live: _Live, watch: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Per agent, neighbour ages (tick time minus the stamp of the newest state received by
    then, fresh ones only) with the tap's receive times standing in for the agent's own."""
    if not live.tap or live.epoch is None:
        return {}
    out = {}
    for aid, names in watch.items():
        ages = []
        t = np.array([r["t"] for r in live.rows.get(aid, []) if "y" in r])
        if not t.size:
            continue
        wall = live.epoch + t
        for n in names:
            if n not in live.tap:
                continue
            rx, stamp, _ = live.tap[n]
            # the newest by sequence is the newest by stamp (stamps grow with seq)
            newest = np.maximum.accumulate(stamp)
            j = np.searchsorted(rx, wall, side="right") - 1
            ok = j >= 0
            jj = np.clip(j, 0, None)
            fresh = ok & (wall - rx[jj] <= 0.5)
            ages.append((t - newest[jj])[fresh] * 1e3)
        if ages:
            out[aid] = np.concatenate(ages)
    return out


_EMPTY_LOOP = r"""
import asyncio, json, sys, time

async def main(t_end, period):
    # the agents' tick timing (AgentProcess._ticks) with nothing in the tick
    epoch = time.time() + 0.2
    K = int(round(t_end / period))
    periods, late, skipped, k, prev, first, ticks = [], [], 0, 0, None, None, 0
    while k <= K:
        t = k * period
        delay = epoch + t - time.time()
        if delay > 0:
            await asyncio.sleep(delay)
        wall = time.time()
        behind = int((wall - epoch - t) / period)
        if behind >= 1 and k + behind <= K:
            skipped += behind
            k += behind
            t = k * period
        late.append((wall - epoch - t) * 1e3)
        if prev is not None:
            periods.append((wall - prev) * 1e3)
        prev, first, ticks, k = wall, first or wall, ticks + 1, k + 1
    print(json.dumps({"rate_hz": (ticks - 1) / (prev - first), "periods_ms": periods,
                      "late_ms": late, "skipped": skipped}))

asyncio.run(main(float(sys.argv[1]), float(sys.argv[2])))
"""


def empty_loop(t_end: float, rate_hz: float) -> dict | None:
    """The agents' tick timing with nothing in the tick, in a process of its own: what the
    machine's timers and scheduler allow before any agent work."""
    try:
        res = subprocess.run([sys.executable, "-c", _EMPTY_LOOP, repr(t_end), repr(1 / rate_hz)],
                             capture_output=True, text=True, timeout=t_end + 30)
        return json.loads(res.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError) as e:
        print(f"  the empty loop failed: {type(e).__name__}: {e}")
        return None


def _startup_cpu_s(mission_path: str) -> float | None:
    """CPU of a process that starts like ``gfmav agent`` up to its loop: interpreter, CLI and
    runtime imports, the mission and its design."""
    code = ("import time\n"
            "from gfmav import cli\n"
            "cli._register_extras()\n"
            "import gfmav.runtime.agent\n"
            f"cli._load({mission_path!r})\n"
            "print(time.process_time())\n")
    try:
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=60, cwd=ROOT)
        return float(res.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError):
        return None



def bench_live(t_end: float, out: Path, timeout_s: float) -> None:
    mission = load_mission()
    d = design(mission.problem())
    n = len(mission.agents)
    print(f"\nPart 2: live run of the default mission ({n} agents, each a process; gfmav stub in a "
          f"process), {t_end:g} s of mission")
    startup = [_startup_cpu_s(mission.path) for _ in range(2)]
    startup = min((s for s in startup if s is not None), default=None)
    probe = empty_loop(t_end, mission.rate_hz)
    if probe is not None:
        p = np.array(probe["periods_ms"])
        print(f"  baseline, an empty {mission.rate_hz:g} Hz asyncio loop alone in its own process "
              f"({t_end:g} s, the agents' tick timing): rate {probe['rate_hz']:.1f} Hz, period "
              f"p50 {_pct(p, 50):.1f} ms, p99 {_pct(p, 99):.1f} ms, max {p.max():.1f} ms, late "
              f"p99 {_pct(probe['late_ms'], 99):.1f} ms, skipped ticks {probe['skipped']}")
    load0 = os.getloadavg()
    live = live_run(mission, d, out, t_end, in_process=False, timeout_s=timeout_s, tap=True)
    if live.error:
        print(f"  run failed: {live.error}")
    bad = {k: c for k, c in live.codes.items() if c != 0}
    if bad:
        print(f"  agents that failed: {', '.join(f'{k} (exit {c})' for k, c in bad.items())}")
    for s in live.errors()[:5]:
        print(f"  {s}")
    per = live.loop.get("agents", {})
    if not per:
        print("  no agent summaries: no loop figures")
        return
    watch = {a.id: AgentProcess(mission, a.id, AgentOptions(priority=False), log=lambda s: None,
                                d=d).watch for a in mission.followers}
    print(f"  {'agent':6} {'ticks':>5} {'rate Hz':>7} {'period ms p50':>13} {'p99':>6} "
          f"{'max':>6} {'gap max':>7} {'late p99':>8} {'compute p50':>11} {'p99':>6} "
          f"{'nb age p99':>10} {'skipped':>7} {'cpu_s':>6}")
    for a in mission.agents:
        s = per.get(a.id)
        rows = live.rows.get(a.id, [])
        if s is None:
            print(f"  {a.id:6} no summary (exit {live.codes.get(a.id)})")
            continue
        p = _periods_ms(rows)
        c = _series(rows, "compute_ms")
        print(f"  {a.id:6} {s['ticks']:5d} {_f(s['rate_hz']):>7} {_f(_pct(p, 50)):>13} "
              f"{_f(_pct(p, 99)):>6} {_f(p.max() if p.size else None):>6} "
              f"{_f(s['setpoint_gap_max_ms']):>7} {_f(s['late_p99_ms']):>8} "
              f"{_f(_pct(c, 50), '.2f'):>11} {_f(_pct(c, 99), '.2f'):>6} "
              f"{_f(s['neighbour_age_p99_ms']):>10} {s['skipped_ticks']:7d} {s['cpu_s']:6.2f}")
    allrows = [r for rs in live.rows.values() for r in rs]
    periods = np.concatenate([_periods_ms(rs) for rs in live.rows.values() if rs] or [[]])
    rates = [s["rate_hz"] for s in per.values() if s.get("rate_hz") is not None]
    own = [s["neighbour_age_p99_ms"] for s in per.values() if s.get("neighbour_age_p99_ms")]
    rec_per = _reconstructed_ages_ms(live, watch)
    rec = np.concatenate(list(rec_per.values()) or [[]])
    rec_p99 = [_pct(v, 99) for v in rec_per.values()]
    lo = live.loop
    print(f"  all agents: rate {_f(min(rates) if rates else None)} Hz (slowest), "
          f"{_f(float(np.median(rates)) if rates else None)} Hz (median); period p50 "
          f"{_f(_pct(periods, 50))} ms, p99 {_f(_pct(periods, 99))} ms, max "
          f"{_f(periods.max() if periods.size else None)} ms; setpoint gap max "
          f"{_f(lo.get('setpoint_gap_max_ms'))} ms; skipped ticks "
          f"{sum(s['skipped_ticks'] for s in per.values())}")
    print(f"  late p50 {_f(_pct(_series(allrows, 'late_ms'), 50))} ms, p99 "
          f"{_f(_pct(_series(allrows, 'late_ms'), 99))} ms; compute p50 "
          f"{_f(_pct(_series(allrows, 'compute_ms'), 50), '.2f')} ms, p99 "
          f"{_f(_pct(_series(allrows, 'compute_ms'), 99), '.2f')} ms; vehicle sample age p50 "
          f"{_f(_pct(_series(allrows, 'sample_age_ms'), 50))} ms, p99 "
          f"{_f(_pct(_series(allrows, 'sample_age_ms'), 99))} ms; lead p50 "
          f"{_f(_pct(_series(allrows, 'lead_ms'), 50), '.2f')} ms")
    print(f"  neighbour age: the agents' own p99 {_f(max(own) if own else None)} ms (worst), "
          f"{_f(float(np.median(own)) if own else None)} ms (median agent); reconstructed from "
          f"{sum(len(v[0]) for v in (live.tap or {}).values())} tapped states: p50 "
          f"{_f(_pct(rec, 50))} ms, p99 {_f(_pct(rec, 99))} ms (median agent's p99 "
          f"{_f(float(np.median(rec_p99)) if rec_p99 else None)} ms)")
    cpu_total = sum(s["cpu_s"] for s in per.values())
    if startup is not None:
        net = cpu_total - len(per) * startup
        print(f"  CPU: sum of the agents' cpu_s {cpu_total:.2f} s; start-up of one agent "
              f"(interpreter, imports, design; measured alone) {startup:.2f} s; the rest "
              f"{net:.2f} s = {net / t_end:.2f} CPU-s per simulated second, which also holds "
              f"the pre-start phase (take-off, hold stream, barrier: "
              f"{_prestart_s(live):.1f} s of wall time)")
    else:
        print(f"  CPU: sum of the agents' cpu_s {cpu_total:.2f} s (start-up included: its "
              f"baseline could not be measured)")
    if live.cpu is not None:
        w = live.cpu
        agents = w.get("agent", 0.0)
        print(f"  CPU during the ticks (/proc, the {t_end:g} s window): agents {agents / t_end:.2f} "
              f"CPU-s per s ({agents / t_end / n * 1e3:.0f} ms per agent per s, of which its "
              f"asyncio thread {w.get('agent_loop', 0.0) / t_end / n * 1e3:.0f} ms), stub "
              f"{w.get('stub', 0.0) / t_end:.2f}, supervisor + tap {w['self'] / t_end:.2f}; other "
              f"processes {w['others'] / t_end:.2f}, hypervisor steal {w['steal'] / t_end:.2f} "
              f"(of {os.cpu_count()} cores)")
    print(f"  load average before the run {load0[0]:.2f}; run wall time {live.wall_s:.1f} s")


def bench_fidelity(t_end: float, out: Path, timeout_s: float) -> None:
    from gfmav.metrics import metrics
    from gfmav.runtime.cli import initial_states
    from gfmav.runtime.supervisor import merge_logs

    mission = load_mission()
    d = design(mission.problem())
    print(f"\nPart 4: lockstep against free-running, the default mission, {t_end:g} s each, "
          f"each against its offline twin")
    print(f"  {'clock':22} {'tracking m (twin)':>18} {'max |eta - twin|':>16} {'rate Hz':>7} "
          f"{'real-time factor':>16} {'skipped':>7}")
    for clock, label in (("vehicle", "lockstep (gfmav demo)"), ("wall", "free-running")):
        live = live_run(mission, d, out / clock, t_end, in_process=False, timeout_s=timeout_s,
                        clock=clock)
        if live.error or any(c != 0 for c in live.codes.values()):
            print(f"  {label:22} failed: {live.error or live.codes}")
            continue
        run = merge_logs(mission, d, out / clock / "agents", t_end, True)
        twin = simulate_sampled(mission, d, t_end=t_end, initial_states=initial_states(mission, run),
                                hold_s=None if clock == "vehicle" else FREE_RUNNING_HOLD_S)
        te = metrics(run)["final_tracking_error_max"]
        te_twin = metrics(twin)["final_tracking_error_max"]
        eta = float(np.nanmax(np.linalg.norm(run.eta - twin.eta, axis=2)))
        spans = []
        for rows in live.rows.values():
            ticks = [r for r in rows if "wall" in r]
            if len(ticks) > 1 and ticks[-1]["wall"] > ticks[0]["wall"]:
                spans.append((ticks[-1]["t"] - ticks[0]["t"]) / (ticks[-1]["wall"] - ticks[0]["wall"]))
        rates = [v["rate_hz"] for v in live.loop.get("agents", {}).values() if v.get("rate_hz")]
        skipped = sum(v["skipped_ticks"] for v in live.loop.get("agents", {}).values())
        print(f"  {label:22} {te:8.4f} ({te_twin:.4f}) {eta:16.4f} "
              f"{_f(min(rates) if rates else None):>7} {_f(min(spans) if spans else None, '.3f'):>16} "
              f"{skipped:7d}")


def _fleet_mission(n: int, out: Path):
    """The generated mission of ``n`` agents (:func:`fleet_toml`), written under ``out``."""
    folder = out / f"fleet_{n}"
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "vehicles").exists():
        (folder / "vehicles").symlink_to(ROOT / "vehicles")
    path = folder / f"fleet_{n}.toml"
    path.write_text(fleet_toml(n))
    return load_mission(path)


def _core_cost_us(m, d, t_end: float) -> tuple[float, float]:
    """µs of CPU per follower-tick of the core step on the inputs of the offline twin of
    ``m``: the followers stepped as one stack (``tick_many``, as a hosting process and the
    twin step them) and each ticked alone (as an agent of its own process), both on copies
    of the followers at each tick, in alternating order (neither runs on warmer caches)."""
    import copy

    import gfmav.sampled_sim as twin_mod
    from gfmav.core.sampled import tick_many

    spent = {"batched": 0.0, "alone": 0.0, "steps": 0, "k": 0}

    def clones(items):
        out = []
        for f, x in items:
            c = copy.copy(f)
            c.xhat, c.eta, c.u, c.u_old = c.xhat.copy(), c.eta.copy(), c.u.copy(), c.u_old.copy()
            out.append((c, x))
        return out

    def batched(items):
        t0 = time.process_time()
        tick_many(items)
        spent["batched"] += time.process_time() - t0

    def alone(items):
        t0 = time.process_time()
        for c, x in items:
            c.tick(x.t, x.y, x.v, x.peers, x.leader, x.others)
        spent["alone"] += time.process_time() - t0

    def timed(items):
        first, second = (batched, alone) if spent["k"] % 2 == 0 else (alone, batched)
        first(clones(items))
        second(clones(items))
        spent["k"] += 1
        spent["steps"] += len(items)
        return tick_many(items)  # the run goes on

    twin_mod.tick_many, saved = timed, twin_mod.tick_many
    try:
        simulate_sampled(m, d, t_end=t_end)
    finally:
        twin_mod.tick_many = saved
    n = max(spent["steps"], 1)
    return 1e6 * spent["batched"] / n, 1e6 * spent["alone"] / n


def bench_hosted(sizes: list[int], t_end: float, out: Path, timeout_s: float) -> None:
    """Part 5: many agents in one process (``gfmav run --in-process``) in lockstep."""
    from gfmav.metrics import metrics
    from gfmav.runtime.cli import initial_states
    from gfmav.runtime.supervisor import merge_logs

    print(f"\nPart 5: agents hosted in one process (one Zenoh session, the followers' core "
          f"steps batched), in lockstep against one gfmav stub --lockstep, {t_end:g} s each")
    print("  core step, CPU per follower-tick inside the offline twin (20 s / followers, at "
          "least 2 s), batched against "
          "each follower alone (baseline, same run):")
    print(f"  {'followers':>9} {'batched us':>10} {'alone us':>9} {'ratio':>6}")
    for n in (1, 10, 100):
        try:
            m = _fleet_mission(n + math.ceil(n / PER_GROUP), out)
            d = design(m.problem())
            # long enough that a follower's first ticks (its propagators made) do not count
            b, a = _core_cost_us(m, d, max(2.0, 20.0 / n))
            print(f"  {len(m.followers):9d} {b:10.1f} {a:9.1f} {a / b:6.2f}")
        except Exception as e:
            _failed(f"core step of {n} followers", e)
    print(f"  live, hosted: {'agents':>6} {'followers':>9} {'real-time factor':>16} "
          f"{'CPU us/agent-tick':>17} {'stub us':>10} {'per batch':>9} {'late starts':>11} {'skipped':>7} "
          f"{'resent/1000':>11} "
          f"{'tracking m (twin)':>18} {'max |eta - twin|':>16}  exit")
    for n in sizes:
        try:
            m = load_mission() if n == len(load_mission().agents) else _fleet_mission(n, out)
            d = design(m.problem())
            live = live_run(m, d, out / f"hosted_{n}", t_end, in_process=True,
                            timeout_s=timeout_s, clock="vehicle")
        except Exception as e:
            _failed(f"hosted run of {n} agents", e)
            continue
        rows = {a: [r for r in rs if "wall" in r] for a, rs in live.rows.items()}
        rows = {a: rs for a, rs in rows.items() if rs}
        rtf = cpu_tick = None
        late = sum(1 for rs in rows.values() if rs[0]["k"] > 0)
        if len(rows) == len(m.agents):
            w0 = max(rs[0]["wall"] for rs in rows.values())
            w1 = min(rs[-1]["wall"] for rs in rows.values())
            ref = next(iter(rows.values()))
            ts = [r["t"] for r in ref if w0 <= r["wall"] <= w1]
            if w1 > w0 and len(ts) > 1:
                rtf = (ts[-1] - ts[0]) / (w1 - w0)
        stub_tick = None
        if rtf is not None:
            # over the ticks (a lockstep run slower than real time ticks past the mission's
            # length of wall time): the CPU and the ticks of that one window
            cpu = live.sampler.window(w0, w1)
            in_window = sum(1 for rs in rows.values() for r in rs if w0 <= r["wall"] <= w1)
            if cpu is not None and in_window:
                cpu_tick = 1e6 * cpu.get("self", 0.0) / in_window
                stub_tick = 1e6 * cpu.get("stub", 0.0) / in_window
        batch = next((s.split("(")[1].split()[0] for _, s in live.lines
                      if s.startswith("core steps:")), "-")
        per_agent = live.loop.get("agents", {}).values()
        skipped = sum(v["skipped_ticks"] for v in per_agent)
        # setpoints sent again after 0.1 s without the next sample (the wait at the start
        # included): a run whose steps take longer than that (the slow regime of the
        # docs/performance.md's hosted figures) resends many more
        all_ticks = sum(v.get("ticks", 0) for v in per_agent)
        resent = (1e3 * sum(v.get("resent_setpoints", 0) for v in per_agent) / all_ticks
                  if all_ticks else None)
        te = eta = te_twin = None
        clean = live.error is None and live.codes and all(c == 0 for c in live.codes.values())
        if clean and not late:
            run = merge_logs(m, d, out / f"hosted_{n}" / "agents", t_end, True)
            twin = simulate_sampled(m, d, t_end=t_end, initial_states=initial_states(m, run))
            te, te_twin = (metrics(run)["final_tracking_error_max"],
                           metrics(twin)["final_tracking_error_max"])
            eta = float(np.nanmax(np.linalg.norm(run.eta - twin.eta, axis=2)))
        print(f"  {'':13} {len(m.agents):6d} {len(m.followers):9d} {_f(rtf, '.3f'):>16} "
              f"{_f(cpu_tick, '.0f'):>17} {_f(stub_tick, '.0f'):>10} {batch:>9} {late:11d} {skipped:7d} "
              f"{_f(resent, '.1f'):>11} "
              f"{_f(te, '.4f'):>9} ({_f(te_twin, '.4f')}) {_f(eta, '.4f'):>16}  "
              f"{'ok' if clean else live.error or live.codes}")
    print("  real-time factor: mission seconds per wall second while every agent ticks; CPU: "
          "this process (all agents, Zenoh's threads) during the ticks per agent-tick, and the "
          "gfmav stub process's per agent-tick (its vehicle's step); resent: setpoints sent "
          "again per 1000 agent-ticks after 0.1 s without the next sample (the start's wait "
          "included); late "
          "starts: agents whose first tick came after the start; tracking: the final tracking "
          "error against the offline twin started from the run's measured states")


def _prestart_s(live: _Live) -> float:
    firsts = [t for t, s in live.lines if " on udpin:" in s]
    return (live.epoch - min(firsts)) if firsts and live.epoch is not None else math.nan



def fleet_toml(agents: int, radius_m: float = 15.0, leader_radius_m: float = 10.0) -> str:
    """A mission of ``agents`` agents: followers in groups of up to 9 (as even as possible),
    each group on a rotating ring of ``radius_m`` around its own leader; leaders fly circles
    of ``leader_radius_m`` at 1 rad/s (the default mission's leader model) at spread phases,
    groups 5 m apart in altitude; followers start on their ring slots; undirected rings,
    the first follower of each group pinned; same-group fields with the default safety
    distances."""
    followers, groups = _split(agents)
    sizes = [followers // groups + (1 if g < followers % groups else 0) for g in range(groups)]
    out = [f'name = "fleet_{agents}"', "horizon_s = 60.0", "rate_hz = 50.0", "[leader_model]",
           "A0 = { kron_eye = 2, block = [[0, 1], [-1, 0]] }",
           "C0 = { kron_eye = 2, block = [[1, 0]] }"]
    for g, n in enumerate(sizes):
        out += ["[[groups]]", f'id = "g{g}"', f"altitude_m = {10 + 5 * g}",
                f'formation = {{ kind = "rotating_polygon", radius_m = {radius_m}, '
                f"phase_step_rad = {2 * math.pi / n!r} }}"]
    leaders = []
    for g in range(groups):
        phi, r = 2 * math.pi * g / groups, leader_radius_m
        x0 = np.array([r * math.sin(phi), r * math.cos(phi), r * math.cos(phi), -r * math.sin(phi)])
        leaders.append(x0)
        out += ["[[leaders]]", f'id = "L{g}"', f'group = "g{g}"',
                f"x0 = [{', '.join(f'{v:.6f}' for v in x0)}]", f"altitude_m = {8 + 5 * g}",
                'vehicle = "paper_leader"']
    edges, pins = [], []
    for g, n in enumerate(sizes):
        for k in range(n):
            phi = 2 * math.pi * k / n
            h = radius_m * np.array([math.sin(phi), math.cos(phi), math.cos(phi), -math.sin(phi)])
            vehicle = "paper_follower_a" if k % 2 == 0 else "paper_follower_b"
            out += ["[[followers]]", f'id = "f{g}_{k}"', f'group = "g{g}"',
                    f'vehicle = "{vehicle}"',
                    f"x0 = [{', '.join(f'{v:.6f}' for v in leaders[g] + h)}]"]
            if n > 2 or k == 0 and n == 2:
                edges.append(f'["f{g}_{k}", "f{g}_{(k + 1) % n}"]')
        pins.append(f'"f{g}_0" = 1.0')
    out += ["[topology]", f"edges = [{', '.join(edges)}]", "[topology.pinning]", *pins]
    out += ["[safety]", 'pairs = "group"', "D_CA_min = 0.65", "D_CA_max = 1.0",
            "D_CA_max_exp = 1.1", "k_CA = 3e-6", "v_CA = 5", "D_CM_max = 55.0",
            "D_CM_min = 50.0", "D_CM_min_exp = 40.0", "k_CM = 0.01", "v_CM = 3"]
    return "\n".join(out) + "\n"


def _cpu_percent(window: dict | None, t_end: float):
    """``role -> "N %"`` of one core over the tick window."""
    def cell(role: str) -> str:
        return "-" if window is None else f"{100 * window.get(role, 0.0) / t_end:.0f} %"
    return cell


def _split(agents: int) -> tuple[int, int]:
    """(followers, groups) with followers + groups = agents and groups of at most 9."""
    for followers in range(agents - 1, 0, -1):
        groups = math.ceil(followers / PER_GROUP)
        if followers + groups == agents:
            return followers, groups
    raise ValueError(f"no mission of groups of up to {PER_GROUP} followers has {agents} agents")


def _min_start_distance(mission) -> float:
    pts = np.array([[*(a.vehicle.model.C @ a.x0), a.altitude_m] for a in mission.agents])
    D = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    return float(D[np.triu_indices(len(pts), 1)].min())


def bench_scale(sizes: list[int], t_end: float, out: Path, timeout_s: float) -> None:
    print(f"\nPart 3: agents in one process (run_mission in_process=True) against as many stub "
          f"vehicles (one gfmav stub process), {t_end:g} s each; holds = slowest agent >= "
          f"{HOLD_RATE_HZ:g} Hz, worst p99 period <= {HOLD_P99_MS:g} ms, every agent exits 0")
    cases = [("default mission (baseline)", load_mission())]
    for n in sizes:
        try:
            m = _fleet_mission(n, out)
            dmin = _min_start_distance(m)
            if dmin < 2.0:
                raise ValueError(f"two agents start {dmin:.2f} m apart")
            f, g = _split(n)
            cases.append((f"generated: {f} followers, {g} group{'s' if g > 1 else ''}", m))
        except Exception as e:
            _failed(f"mission of {n} agents", e)
    header = (f"  {'mission':34} {'agents':>6} {'rate Hz':>7} {'p99 ms':>7} {'max ms':>7} "
              f"{'skipped':>7} {'late p99':>8} {'compute p50':>11} {'p99':>6} "
              f"{'process':>7} {'loop':>5} {'stub':>5} {'others':>6} {'steal':>5}  holds")
    print(header)
    probe = empty_loop(t_end, cases[0][1].rate_hz)
    if probe is not None:
        p = np.array(probe["periods_ms"])
        ok = probe["rate_hz"] >= HOLD_RATE_HZ and _pct(p, 99) <= HOLD_P99_MS
        print(f"  {'empty asyncio loop, own process':34} {0:6d} {probe['rate_hz']:7.1f} "
              f"{_pct(p, 99):7.1f} {p.max():7.1f} {probe['skipped']:7d} "
              f"{_pct(probe['late_ms'], 99):8.1f} {'-':>11} {'-':>6} {'-':>7} {'-':>5} {'-':>5} "
              f"{'-':>6} {'-':>5}  {'yes' if ok else 'no'}")
    notes = []
    for name, m in cases:
        try:
            d = design(m.problem())
            live = live_run(m, d, out / f"inproc_{m.name}", t_end, in_process=True,
                            timeout_s=timeout_s)
        except Exception as e:
            notes.append(_failed(name, e))
            continue
        lo, per = live.loop, live.loop.get("agents", {})
        expected = len(m.agents)
        skipped = sum(s["skipped_ticks"] for s in per.values())
        rate, p99 = lo.get("rate_hz"), lo.get("period_p99_ms")
        late = max((s["late_p99_ms"] for s in per.values() if s.get("late_p99_ms") is not None),
                   default=None)
        periods = np.concatenate([_periods_ms(rs) for rs in live.rows.values() if rs] or [[]])
        clean = (len(per) == expected and all(c == 0 for c in live.codes.values())
                 and len(live.codes) == expected and live.error is None)
        holds = (clean and rate is not None and rate >= HOLD_RATE_HZ and p99 is not None
                 and p99 <= HOLD_P99_MS)
        cpu = _cpu_percent(live.cpu, t_end)
        compute = np.concatenate([_series(rs, "compute_ms") for rs in live.rows.values()] or [[]])
        print(f"  {name:34} {expected:6d} {_f(rate):>7} {_f(p99):>7} "
              f"{_f(periods.max() if periods.size else None):>7} {skipped:7d} {_f(late):>8} "
              f"{_f(_pct(compute, 50), '.2f'):>11} {_f(lo.get('compute_p99_ms'), '.2f'):>6} "
              f"{cpu('self'):>7} {cpu('self_loop'):>5} {cpu('stub'):>5} {cpu('others'):>6} "
              f"{cpu('steal'):>5}  {'yes' if holds else 'no'}")
        why = []
        if live.error:
            why.append(live.error)
        if len(per) < expected:
            why.append(f"{expected - len(per)} agents left no summary")
        bad = {k: c for k, c in live.codes.items() if c != 0}
        if bad:
            why.append(f"{len(bad)} agents exited non-zero")
        errs = live.errors()
        if errs:
            why.append(f"first error: {errs[0]}")
        lost = sum(1 for _, s in live.lines if " lost (heartbeat age" in s)
        if lost:
            why.append(f"{lost} vehicle-lost events")
        if why:
            notes.append(f"{name}: " + "; ".join(why))
    print(f"  empty asyncio loop: the agents' tick timing with nothing in the tick, run alone "
          f"before the missions; rate: slowest agent; p99: worst agent's p99 period; max: longest period of any "
          f"agent; late p99: worst agent; compute: the tick's own time (all agents' ticks, worst "
          f"agent's p99), ms; CPU in % of one core during the ticks: process = this process "
          f"(every agent and Zenoh's threads), loop = its asyncio thread, stub = the gfmav stub "
          f"process, others = every other process of the machine, steal = the hypervisor's "
          f"({os.cpu_count()} cores in all)")
    for s in notes:
        print(f"  note: {s}")



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=5000, help="calls per part 1 row")
    ap.add_argument("--t-end", type=float, default=8.0, help="part 2 mission time, s")
    ap.add_argument("--t-end-scale", type=float, default=6.0, help="part 3 mission time, s")
    ap.add_argument("--agents", default=None,
                    help="part 3: agents of the generated missions, comma-separated "
                         "(default 9,20,38; --quick: 20)")
    ap.add_argument("--t-end-fidelity", type=float, default=40.0, help="part 4 mission time, s")
    ap.add_argument("--parts", default="1,2,3,4,5", help="which parts to run")
    ap.add_argument("--hosted", default="9,20,56,112",
                    help="part 5: agents of the hosted runs, comma-separated (9: the default "
                         "mission; others generated: groups of up to 9 followers and a leader)")
    ap.add_argument("--t-end-hosted", type=float, default=8.0, help="part 5 mission time, s")
    ap.add_argument("--timeout", type=float, default=None,
                    help="limit of one live run, s (default: its mission time + 40 s)")
    ap.add_argument("--out", default=None, help="keep the runs' logs in this folder")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 500 calls, 3 s horizons, part 3 with 20 agents")
    args = ap.parse_args(argv)
    if args.quick:
        args.iterations, args.t_end, args.t_end_scale, args.t_end_fidelity = 500, 3.0, 3.0, 5.0
        args.hosted, args.t_end_hosted = "9", 3.0
    if args.agents is None:
        args.agents = "20" if args.quick else "9,20,38"
    parts = {p.strip() for p in args.parts.split(",")}
    t0 = time.time()
    print(f"gfmav agent benchmark: python {sys.version.split()[0]}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}")
    failures = []
    with tempfile.TemporaryDirectory(prefix="bench_agent_") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        for key, label, fn in (
                ("1", "part 1", lambda: bench_costs(args.iterations)),
                ("2", "part 2", lambda: bench_live(args.t_end, out / "live", args.timeout or args.t_end + 40)),
                ("3", "part 3", lambda: bench_scale(
                    [int(v) for v in args.agents.split(",") if v.strip()], args.t_end_scale,
                    out / "scale", args.timeout or args.t_end_scale + 40)),
                ("4", "part 4", lambda: bench_fidelity(
                    args.t_end_fidelity, out / "fidelity", args.timeout or args.t_end_fidelity + 40)),
                ("5", "part 5", lambda: bench_hosted(
                    [int(v) for v in args.hosted.split(",") if v.strip()], args.t_end_hosted,
                    out / "hosted", args.timeout or 4 * args.t_end_hosted + 120))):
            if key not in parts:
                continue
            try:
                fn()
            except Exception as e:
                failures.append(_failed(label, e))
    print(f"\ntotal wall time {time.time() - t0:.0f} s" + (f"; out: {args.out}" if args.out else ""))
    for f in failures:
        print(f"FAILED: {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
