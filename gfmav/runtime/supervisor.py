"""``gfmav run``: every agent of a mission on this machine, and what it leaves behind.

Agents run as separate processes by default (``--in-process``: one asyncio loop). The run
listens on ``tcp/127.0.0.1:7447`` (Zenoh's usual port), every agent connects there and
listens on a port of its own (port 0: the kernel picks it), so the agents form a full mesh
and ``gfmav monitor`` (or any Zenoh client) connects to 7447 with no options. No multicast
is used. At the end the agents' tick logs are merged into one run
(:class:`gfmav.run.RunData`), recorded as MCAP, and the metrics, loop statistics and figures
are written beside it.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gfmav.core.design import Design
from gfmav.core.potential import pair_indices
from gfmav.errors import ConfigError, DesignError, GfmavError
from gfmav.mission import Mission
from gfmav.run import LEADER_MEASURED, VERTICAL, RunData
from gfmav.runtime.priority import raised_priority

__all__ = ["free_port", "free_udp_base", "RunResult", "run_mission", "Faults", "merge_logs", "loop_summary",
           "read_tick_log", "DEFAULT_ZENOH_LISTEN"]

DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"



def _ephemeral_low(default: int = 32768) -> int:
    """The first port of the kernel's range for outgoing connections' source ports."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return default


PORT_HOLD_S = 600.0
"""``free_port`` does not hand out a port again within this long (s): it checks that a port is
free and lets it go, and the listener binds it later, seconds later on a slow machine."""
_HANDED_OUT: dict[int, float] = {}


def _port_range(low: int) -> tuple[int, int]:
    """``[low, high)`` for :func:`free_port`: below the kernel's range for outgoing
    connections, or ``GFMAV_TCP_PORTS`` (``LOW-HIGH``, both included) when set, so that jobs
    sharing a machine (the suite's two workers) draw from ranges of their own."""
    high = min(_ephemeral_low(), 65536)
    spec = os.environ.get("GFMAV_TCP_PORTS")
    if spec:
        try:
            a, b = (int(x) for x in spec.split("-"))
        except ValueError:
            raise ConfigError(f"GFMAV_TCP_PORTS={spec!r}: expected LOW-HIGH, e.g. 20000-26000") from None
        if not 1024 <= a <= b < 65536:
            raise ConfigError(f"GFMAV_TCP_PORTS={spec!r}: expected 1024 <= LOW <= HIGH <= 65535")
        return a, b + 1
    return low, high


def free_port(low: int = 20000) -> int:
    """A free TCP port on loopback (for a Zenoh endpoint), below the kernel's range for
    outgoing connections. A port the kernel hands out for binding to port 0 is from that
    range: between its choice and the listener's bind, an outgoing connection (an agent
    connecting to the router) could take it as its source port ("address already in use",
    seen when a slow machine took seconds to start the agent that was to listen). A port
    handed out is not handed out again by this process for :data:`PORT_HOLD_S` (two listeners
    given the same port: the second could not listen). For a listener that can take any port,
    port 0 is better still: the kernel picks at bind time (the agents, :func:`_agent_listen`)."""
    import random

    lo, high = _port_range(low)
    rng = random.Random()
    now = time.monotonic()
    for port, t in list(_HANDED_OUT.items()):
        if now - t > PORT_HOLD_S:
            del _HANDED_OUT[port]
    for _ in range(200):
        port = rng.randrange(lo, high) if high > lo else 0
        if port in _HANDED_OUT:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            port = s.getsockname()[1]
        _HANDED_OUT[port] = now
        return port
    raise GfmavError(f"no free TCP port on 127.0.0.1 in {lo}-{high - 1}")


def free_udp_base(count: int, listen_offset: int = 40, low: int = 21000, high: int = 39000) -> int:
    """A base port ``B`` with ``B+i`` and ``B+listen_offset+i`` free for ``i < count``: room
    for ``count`` stub vehicles in the PX4 layout (``gfmav stub --base-port B``)."""
    import random

    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(low, high)
        ports = [base + i for i in range(count)] + [base + listen_offset + i for i in range(count)]
        if all(_udp_free(p) for p in ports):
            return base
    raise GfmavError(f"no free range of {count} UDP ports found in {low}..{high}")


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


STOP_GRACE_S = 10.0
"""How long stopped agents get to leave their vehicles holding before they are killed."""


@dataclass
class RunResult:
    run: RunData
    loop: dict
    exit_codes: dict[str, int]
    out_dir: Path
    interrupted: bool = False
    """Stopped by Ctrl-C or SIGTERM before the horizon (``run`` holds what was flown)."""


def _agent_argv(mission_path: str, agent_id: str, connect: str, listen: str | None, log: Path,
                safety: bool, t_end: float | None, extra: list[str], clock: str) -> list[str]:
    argv = [sys.executable, "-m", "gfmav", "agent", mission_path, "--id", agent_id,
            "--zenoh-connect", connect, "--log", str(log), "--clock", clock]
    if listen is not None:
        argv += ["--zenoh-listen", listen]
    if not safety:
        argv.append("--no-safety")
    if t_end is not None:
        argv += ["--t-end", repr(float(t_end))]
    return argv + extra


def _router(mission: Mission, listen: str, tls) -> tuple[str, dict]:
    """The run's listen endpoint and extra :func:`gfmav.bus.session.open_session` arguments:
    none on a plain bus; with a key folder ``tls/``, router mode, the supervisor's identity and
    the mission's access control (every agent's identity is checked here, before any starts)."""
    if tls is None:
        return listen, {}
    from gfmav.bus.security import SUPERVISOR, access_control, load_keys

    keys = load_keys(tls, mission.name)
    for a in mission.agents:
        keys.identity(a.id)
    if listen.startswith("tcp/"):
        listen = "tls/" + listen[len("tcp/"):]
    return listen, {"mode": "router", "tls": keys.identity(SUPERVISOR),
                    "access_control": access_control(mission.name, [a.id for a in mission.agents])}


def _agent_listen(connect: str) -> str | None:
    """Where an agent listens: a port of its own on a plain bus (the agents form a full mesh,
    each learning the others' ports through the router's gossip), which the kernel picks when
    the agent binds it (port 0): a port checked free here and bound seconds later by the
    agent could be taken meanwhile (two flights of one CI run failed with "address already in
    use"). Nowhere on a TLS bus, where every message passes the router's access control."""
    return None if connect.startswith("tls/") else "tcp/127.0.0.1:0"


async def _watch_progress(session, mission: Mission, t_end: float, update, done: asyncio.Event):
    from gfmav.bus.telemetry import TelemetryTable

    with TelemetryTable(session, mission.name) as table:
        while not done.is_set():
            snap = table.snapshot()
            ts = [e.msg.stamp_s for e in snap.values() if getattr(e, "msg", None) is not None]
            if ts:
                update(max(0.0, min(ts)), len(snap))
            await asyncio.sleep(0.2)


@dataclass(frozen=True)
class Faults:
    """Faults a run injects on the agents' side (``gfmav demo --zenoh-loss/--stall``; the
    vehicles' MAVLink loss is the stub's, ``gfmav stub --mavlink-loss``)."""

    zenoh_loss: float = 0.0
    """Fraction of the neighbours' states every agent drops on arrival."""
    stalls: tuple[tuple[str, float, float], ...] = ()
    """``(agent, t, duration)``: the agent's process is stopped (SIGSTOP) when the mission
    reaches ``t`` and continued ``duration`` real seconds later."""


async def _stall_agents(stalls, procs: dict, session, mission: Mission, log) -> None:
    """Stop and continue agent processes at mission times (the slowest agent's telemetry)."""
    from gfmav.bus.telemetry import TelemetryTable

    loop = asyncio.get_running_loop()
    pending = sorted(stalls, key=lambda s: s[1])
    with TelemetryTable(session, mission.name) as table:
        while pending:
            ts = [e.msg.stamp_s for e in table.snapshot().values()
                  if getattr(e, "msg", None) is not None]
            now = min(ts) if len(ts) == len(mission.agents) else -math.inf
            while pending and now >= pending[0][1]:
                agent, _, dur = pending.pop(0)
                p = procs.get(agent)
                if p is None or p.returncode is not None:
                    log(f"fault: agent {agent} is not running, not stopped")
                    continue
                p.send_signal(signal.SIGSTOP)
                log(f"fault: agent {agent} stopped (SIGSTOP) at t = {now:.2f} s for {dur:g} s")

                def cont(p=p, agent=agent):
                    if p.returncode is None:
                        p.send_signal(signal.SIGCONT)
                        log(f"fault: agent {agent} continued (SIGCONT)")
                loop.call_later(dur, cont)
            await asyncio.sleep(0.05)


async def run_mission(mission: Mission, d: Design, out_dir: Path, *, safety: bool = True,
                      t_end: float | None = None, in_process: bool = False,
                      zenoh_listen: str = DEFAULT_ZENOH_LISTEN, mavlink_urls: dict | None = None,
                      progress=None, log=print, agent_extra: list[str] | None = None,
                      clock: str = "wall", on_exit: str = "hold",
                      faults: Faults | None = None,
                      zenoh_tls: str | Path | None = None, preflight: bool = True,
                      system_ids: dict[str, int] | None = None,
                      assemble: bool = False) -> RunResult:
    """Run every agent of ``mission`` against the vehicles that answer at their links
    (``clock``: :attr:`gfmav.runtime.agent.AgentOptions.clock`), injecting ``faults``.

    With ``zenoh_tls`` (a ``gfmav keys`` folder) this session is the mission's Zenoh router on
    ``tls/`` (a ``tcp/`` ``zenoh_listen`` becomes ``tls/`` on the same address), requiring a
    certificate of the mission CA and enforcing :func:`gfmav.bus.security.access_control`; every
    agent is its client with its own identity and listens on nothing.

    ``system_ids`` gives an agent's vehicle another MAVLink system id than its instance + 1
    (a PX4 SITL sets ``MAV_SYS_ID`` from its own instance number).

    With ``preflight`` the start waits for :mod:`gfmav.runtime.preflight`'s check from where
    the vehicles are; a refusal stops the agents before the start and raises
    :class:`GfmavError` with its line. With ``assemble`` a refused start is flown to the
    mission's starts first (staggered altitudes) and checked again."""
    from gfmav.bus.session import open_session

    faults = faults or Faults()
    if faults.stalls and in_process:
        raise GfmavError("stalling an agent needs agents in processes of their own "
                         "(not --in-process)")
    unknown = [a for a, _, _ in faults.stalls if a not in {x.id for x in mission.agents}]
    if unknown:
        raise GfmavError(f"--stall: mission {mission.name} has no agent {unknown[0]!r}")
    from gfmav.sampled_sim import vertical_problems

    unsafe = vertical_problems(mission, d)
    if unsafe:
        # never flown: a slot in the ground or at another vehicle's altitude (gfmav design
        # says the same)
        raise DesignError(f"{mission.path}: [safety] vertical: {unsafe[0]}"
                          + (f" (and {len(unsafe) - 1} more)" if len(unsafe) > 1 else ""))

    out_dir.mkdir(parents=True, exist_ok=True)
    logs = out_dir / "agents"
    logs.mkdir(exist_ok=True)
    horizon = mission.horizon_s if t_end is None else float(t_end)
    # what `gfmav report` needs to rebuild the run from the agents' logs, should this
    # process not live to write it (the agents fly on without it)
    (out_dir / STARTED_FILE).write_text(json.dumps(
        {"mission": str(Path(mission.path).resolve()) if mission.path else None,
         "t_end": horizon, "safety": safety, "started_unix": time.time()}) + "\n")
    codes: dict[str, int] = {}
    zenoh_listen, router = _router(mission, zenoh_listen, zenoh_tls)
    # This process routes every state between the agents (its Zenoh session is their
    # router) and may host vehicles (a stub in a thread) or agents (``in_process``): at
    # normal priority beside agents at SCHED_RR it is starved on a busy machine, and the
    # agents with it. So it flies at theirs, and returns to its own to write the run.
    with raised_priority(), open_session(listen=(zenoh_listen,), **router) as session:
        done = asyncio.Event()
        watcher = None
        if progress is not None:
            watcher = asyncio.create_task(_watch_progress(session, mission, horizon, progress, done))
        stopping = asyncio.Event()
        gate = gate_task = None
        if preflight:
            from gfmav.runtime.preflight import PreflightGate

            gate = PreflightGate(session, mission, d, log=log, t_end=horizon, assemble=assemble)
            gate_task = asyncio.create_task(gate.run())
        refusal: dict[str, str] = {}
        try:
            procs: dict = {}
            staller = None
            if in_process:
                work = _run_in_process(mission, d, logs, safety, t_end, zenoh_listen,
                                       mavlink_urls or {}, log, clock, on_exit, stopping,
                                       faults.zenoh_loss, zenoh_tls=zenoh_tls,
                                       preflight=preflight, system_ids=system_ids or {})
            else:
                extra = ["--on-exit", on_exit] + (agent_extra or [])
                if preflight:
                    extra.append("--preflight")
                if zenoh_tls is not None:
                    extra += ["--zenoh-tls", str(zenoh_tls)]
                if faults.zenoh_loss:
                    extra += ["--zenoh-loss", repr(faults.zenoh_loss)]
                work = _run_processes(mission, logs, safety, t_end, zenoh_listen,
                                      mavlink_urls or {}, log, extra, clock, stopping, procs,
                                      system_ids or {},
                                      before_start=lambda: _nothing_ticked(logs),
                                      refusal=refusal)
                if faults.stalls:
                    staller = asyncio.create_task(
                        _stall_agents(faults.stalls, procs, session, mission, log))
            try:
                codes, interrupted = await _until_cancelled(work, stopping, log)
            finally:
                if staller is not None:
                    staller.cancel()
                    for p in procs.values():  # never leave a stopped process behind
                        if p.returncode is None:
                            p.send_signal(signal.SIGCONT)
        finally:
            done.set()
            if watcher is not None:
                await asyncio.gather(watcher, return_exceptions=True)
            if gate_task is not None:
                gate_task.cancel()
                await asyncio.gather(gate_task, return_exceptions=True)
                gate.close()
    if gate is not None and gate.verdict is not None and not gate.verdict.ok:
        raise GfmavError(gate.verdict.line)
    if refusal:
        raise GfmavError(refusal["line"])
    if interrupted:
        # what was flown until the stop, recorded like a whole run
        horizon = min(horizon, _flown(logs, mission.rate_hz))
    run = merge_logs(mission, d, logs, horizon, safety)
    loop = loop_summary(logs)
    return RunResult(run=run, loop=loop, exit_codes=codes, out_dir=out_dir,
                     interrupted=interrupted)


async def _until_cancelled(work, stopping: asyncio.Event, log) -> tuple[dict[str, int], bool]:
    """Run the agents; when this task is cancelled (Ctrl-C, SIGTERM) tell them to stop —
    each leaves its vehicle holding — and wait for them instead of abandoning them."""
    task = asyncio.ensure_future(work)
    try:
        return await asyncio.shield(task), False
    except asyncio.CancelledError:
        if task.done():
            raise
        log("stopping: every agent leaves its vehicle as --on-exit says, then the run is written")
        stopping.set()
        return await task, True


def _flown(logs: Path, rate_hz: float) -> float:
    """The last mission time any agent's log reached (the horizon of an interrupted run)."""
    last = 0.0
    for path in logs.glob("*.jsonl"):
        rows, _ = read_tick_log(path)
        ts = [r["t"] for r in rows if "t" in r and isinstance(r["t"], int | float)]
        if ts:
            last = max(last, max(ts))
    return max(1.0 / rate_hz, math.floor(last * rate_hz) / rate_hz)


def _nothing_ticked(logs: Path) -> bool:
    """No agent has written a tick yet: the start has not happened."""
    return all(p.stat().st_size == 0 for p in logs.glob("*.jsonl"))


async def _run_processes(mission, logs, safety, t_end, connect, urls, log, extra,
                         clock, stopping: asyncio.Event, procs: dict,
                         system_ids: dict[str, int], before_start=None,
                         refusal: dict | None = None) -> dict[str, int]:
    """Each agent in a process of its own (``procs`` gets them as they start). While
    ``before_start()`` (no agent has ticked), an agent that exits with an error stops every
    agent: the start waits for all of them and would wait in vain; ``refusal`` gets its
    line."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for a in mission.agents:
        argv = _agent_argv(mission.path, a.id, connect, _agent_listen(connect),
                           logs / f"{a.id}.jsonl", safety, t_end, extra, clock)
        if a.id in urls:
            argv += ["--mavlink", urls[a.id]]
        if a.id in system_ids:
            argv += ["--sysid", str(system_ids[a.id])]
        procs[a.id] = await asyncio.create_subprocess_exec(
            *argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, env=env)

    async def pump(name, p):
        # every line names its agent: its own log lines do, anything else it writes (a
        # traceback, a library's warning) gets the name here
        own = f"[{name}]"
        error = None
        async for line in p.stdout:
            text = line.decode(errors="replace").rstrip()
            log(text if text.startswith(own) else f"{own} {text}")
            if text.startswith(f"{own} error: "):
                error = text[len(own) + len(" error: "):]
        code = await p.wait()
        if code and before_start is not None and before_start() and not stopping.is_set():
            log(f"agent {name} exited {code} before the start: stopping every agent")
            if refusal is not None:
                refusal["line"] = error or f"agent {name} exited {code} before the start"
            stopping.set()
        return code

    tasks = {n: asyncio.create_task(pump(n, p)) for n, p in procs.items()}
    everyone = asyncio.ensure_future(asyncio.gather(*tasks.values()))
    stop = asyncio.ensure_future(stopping.wait())
    try:
        await asyncio.wait({everyone, stop}, return_when=asyncio.FIRST_COMPLETED)
        if stopping.is_set() and not everyone.done():
            for p in procs.values():
                if p.returncode is None:
                    p.send_signal(signal.SIGTERM)
            _, late = await asyncio.wait({everyone}, timeout=STOP_GRACE_S)
            for p in procs.values():
                if late and p.returncode is None:
                    log(f"an agent did not stop within {STOP_GRACE_S:g} s: killed")
                    p.kill()
        await asyncio.gather(everyone, return_exceptions=True)
    finally:
        stop.cancel()
        for p in procs.values():
            if p.returncode is None:
                p.kill()
    return {n: procs[n].returncode for n in procs}


BATCH_WINDOW_S = 0.002
"""On the vehicles' clock, how long a hosted follower's core step waits for the others'."""


HOSTED_RESEND_S = 0.1
"""On the vehicles' clock, a hosted agent repeats its last setpoint after this long (real s)
without its next sample: a host of many agents takes longer than an agent's own process for
one step, and repeating sooner only adds to what the stub and the host have to read."""


def hosted_barrier_lead_s(agents: int) -> float:
    """The start barrier's lead for ``agents`` agents in one process: the 3 s of an agent of
    its own, plus 40 ms per agent beyond 20 (agreeing, then engaging every vehicle before the
    start takes the one event loop that long)."""
    return 3.0 + 0.04 * max(0, agents - 20)


async def _run_in_process(mission, d, logs, safety, t_end, connect, urls, log,
                          clock, on_exit, stopping: asyncio.Event,
                          zenoh_loss: float = 0.0, zenoh_tls=None,
                          preflight: bool = False, system_ids=None) -> dict[str, int]:
    from gfmav.bus.neighbours import StateFeed
    from gfmav.bus.session import open_session
    from gfmav.runtime.agent import AgentOptions, AgentProcess, HostedStart, TickBatcher

    # one Zenoh session for every agent of the process, their states handed over in it
    # (StateFeed); with mutual TLS each agent's certificate is its identity, so each keeps
    # a session of its own
    session = feed = start = None
    lead = hosted_barrier_lead_s(len(mission.agents))
    if zenoh_tls is None:
        session = open_session((connect,), tuple(filter(None, [_agent_listen(connect)])))
        feed = StateFeed(session, mission.name)
        ids = [a.id for a in mission.agents]
        start = HostedStart(session, mission.name, ids, ids, lead)
    agents = {}
    # on the vehicles' clock the followers tick together: wait up to 2 ms for all of them
    batcher = TickBatcher(len(mission.followers), BATCH_WINDOW_S if clock == "vehicle" else 0.0)
    try:
        for a in mission.agents:
            # an agent on the shared session opens no session: no port of its own to listen on
            listen = () if session is not None else tuple(filter(None, [_agent_listen(connect)]))
            opt = AgentOptions(mavlink_url=urls.get(a.id), zenoh_connect=(connect,),
                               system_id=(system_ids or {}).get(a.id),
                               zenoh_listen=listen,
                               zenoh_tls=zenoh_tls, safety=safety,
                               log_path=logs / f"{a.id}.jsonl", t_end=t_end, clock=clock,
                               on_exit=on_exit, handle_signals=False, zenoh_loss=zenoh_loss,
                               session=session, state_feed=feed, batcher=batcher,
                               # on the vehicles' clock every tick is the sample at its
                               # time: one per tick is all a loop reads (half the datagrams)
                               telemetry_rate_hz=mission.rate_hz if clock == "vehicle" else None,
                               # each TIMESYNC is a datagram each way for the host; on the
                               # vehicles' clock the link's delay is only reported
                               timesync_hz=1.0 if clock == "vehicle" else 4.0,
                               barrier_lead_s=lead, start=start, resend_s=HOSTED_RESEND_S,
                               preflight=preflight,
                               only_read_streams=True)
            agents[a.id] = AgentProcess(mission, a.id, opt, log=log, d=d)
        runs = asyncio.ensure_future(asyncio.gather(*(ag.run() for ag in agents.values())))
        stop = asyncio.ensure_future(stopping.wait())
        await asyncio.wait({runs, stop}, return_when=asyncio.FIRST_COMPLETED)
        if not runs.done():
            for ag in agents.values():
                ag.stop()
        codes = await runs
        stop.cancel()
        if batcher.batches:
            log(f"core steps: {batcher.steps} in {batcher.batches} batches "
                f"({batcher.steps / batcher.batches:.1f} followers per batch)")
    finally:
        if start is not None:
            start.close()
        if feed is not None:
            feed.close()
        if session is not None:
            await asyncio.to_thread(session.close)
    return dict(zip(agents, codes, strict=True))


def read_tick_log(path: Path) -> tuple[list[dict], dict | None]:
    """An agent's tick log (JSON lines): its rows and its final summary (None while it runs);
    a line cut by a killed process is skipped."""
    rows, summary = [], None
    if not path.is_file():
        return rows, summary
    with open(path) as f:
        for line in f:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a killed process
            if "summary" in r:
                summary = r
            else:
                rows.append(r)
    return rows, summary


STARTED_FILE = "started.json"
"""Written in a run folder before any agent starts: the mission file, horizon and safety."""


def rebuild_result(out_dir: Path) -> RunResult:
    """A run whose supervisor ended before writing it (killed), from the agents' tick logs:
    what was flown, every summary an agent wrote; an agent without one counts as failed.
    :class:`GfmavError` when the folder holds neither a started run nor tick logs."""
    from gfmav.core.design import design
    from gfmav.mission import load_mission

    out_dir = Path(out_dir)
    started, logs = out_dir / STARTED_FILE, out_dir / "agents"
    if not started.is_file() or not any(logs.glob("*.jsonl")):
        raise GfmavError(f"{out_dir}: no run to rebuild (needs {STARTED_FILE} and "
                         f"agents/*.jsonl, which gfmav run and gfmav demo write)")
    try:
        info = json.loads(started.read_text())
        mission = load_mission(info["mission"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise GfmavError(f"{started}: cannot read the run's start ({e})") from None
    d = design(mission.problem())
    horizon = min(float(info["t_end"]), _flown(logs, mission.rate_hz))
    run = merge_logs(mission, d, logs, horizon, bool(info["safety"]))
    loop = loop_summary(logs)
    codes = {a.id: 0 if a.id in loop["agents"] else 1 for a in mission.agents}
    return RunResult(run=run, loop=loop, exit_codes=codes, out_dir=out_dir,
                     interrupted=horizon < float(info["t_end"]) - 1.0 / mission.rate_hz)


def merge_logs(mission: Mission, d: Design, logs: Path, t_end: float, safety: bool) -> RunData:
    """The agents' tick logs as one run on the common tick grid (gaps are NaN)."""
    K = int(round(t_end * mission.rate_hz)) + 1
    t = np.arange(K) / mission.rate_hz
    fol, lead = mission.followers, mission.leaders
    M, N, n0, p = len(fol), len(lead), d.A0.shape[0], d.C0.shape[0]
    nmax = max(a.vehicle.model.n for a in fol)
    mmax = max(a.vehicle.model.m for a in fol)
    nan = lambda *s: np.full(s, np.nan)  # noqa: E731
    y, h, eta, x, xhat, u, F = (nan(K, M, p), nan(K, M, n0), nan(K, M, n0), nan(K, M, nmax),
                                nan(K, M, nmax), nan(K, M, mmax), nan(K, M, p))
    falt, x0, lalt, ly = nan(K, M), nan(K, N, n0), nan(K, N), nan(K, N, p)
    for i, a in enumerate(fol):
        rows = [r for r in read_tick_log(logs / f"{a.id}.jsonl")[0] if "y" in r]
        if not rows:
            continue
        # each agent ticks at its own phase and with jitter: put its samples on the grid by
        # interpolating in its measured times, never across a gap of more than three ticks
        tr = np.array([r["t"] for r in rows])
        cols = {"y": y, "h": h, "eta": eta, "xhat": xhat, "x": x, "u": u, "F": F}
        for name, arr in cols.items():
            width = arr.shape[2]
            vals = np.full((len(rows), width), np.nan)
            for j, r in enumerate(rows):
                v = r.get(name)
                if v is not None:
                    vals[j, :len(v)] = v
            arr[:, i, :] = _on_grid(t, tr, vals, 3.0 / mission.rate_hz)
        falt[:, i] = _on_grid(t, tr, np.array([[r["alt"]] for r in rows]), 3.0 / mission.rate_hz)[:, 0]
    for g, a in enumerate(lead):
        rows = [r for r in read_tick_log(logs / f"{a.id}.jsonl")[0] if "x0" in r]
        if not rows:
            continue
        tr = np.array([r["t"] for r in rows])
        lalt[:, g] = _on_grid(t, tr, np.array([[r["alt"]] for r in rows]), 3.0 / mission.rate_hz)[:, 0]
        ly[:, g] = _on_grid(t, tr, np.array([r["y"] for r in rows]), 3.0 / mission.rate_hz)
    # the leaders' reference is known in closed form: x_0(t) = e^{A0 t} x_0(0) on the grid
    from gfmav.core.dynamics import LinearPropagator

    P0 = LinearPropagator(d.A0)
    for g, a in enumerate(lead):
        for k in range(K):
            x0[k, g] = P0.expm(t[k]) @ a.x0
    I, J = pair_indices(d.topology.group, mission.safety.pairs, d.topology.adjacency)
    return RunData(
        mission=mission.name, source="run", safety=safety,
        follower_ids=[a.id for a in fol], leader_ids=[a.id for a in lead],
        follower_group=[a.group for a in fol], leader_group=[a.group for a in lead],
        t=t, y=y, h_y=h @ d.C0.T, x0=x0, y0=x0 @ d.C0.T, eta=eta, x=x, xhat=xhat, u=u, F=F,
        follower_alt_m=falt, leader_alt_m=lalt, pairs=np.stack([I, J], axis=1),
        D_CA_min=mission.safety.params.D_CA_min, D_CM_max=mission.safety.params.D_CM_max,
        # the followers track the leaders' reference (what the leaders publish); where the
        # leader vehicles actually flew is drawn beside it
        extra={"rate_hz": mission.rate_hz, LEADER_MEASURED: ly.tolist(),
               **({VERTICAL: True} if mission.safety.vertical == "slots" else {})},
    )


GRID_ROUNDING_S = 1e-6
"""How far a grid point may lie beyond an agent's last tick and still take it."""


def _on_grid(grid: np.ndarray, t: np.ndarray, vals: np.ndarray, max_gap: float) -> np.ndarray:
    """Linear interpolation of ``vals`` (rows at times ``t``) onto ``grid``; NaN where the
    nearest samples are more than ``max_gap`` apart or the grid is outside them."""
    out = np.full((len(grid), vals.shape[1]), np.nan)
    if len(t) == 0:
        return out
    order = np.argsort(t)
    t, vals = t[order], vals[order]
    j = np.searchsorted(t, grid)
    ok = (j > 0) & (j < len(t))
    jj = np.clip(j, 1, len(t) - 1)
    t0, t1 = t[jj - 1], t[jj]
    ok &= (t1 - t0) <= max_gap
    w = np.where(t1 > t0, (grid - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)[:, None]
    interp = vals[jj - 1] * (1 - w) + vals[jj] * w
    out[ok] = interp[ok]
    # the first grid point may precede an agent's first tick by its phase: take that tick
    first = (grid <= t[0]) & (t[0] - grid <= max_gap)
    out[first] = vals[0]
    # a tick's measured time is a difference of clock readings (t = 3.9999999999999982 for
    # the tick at 4 s): the last grid point may follow the last tick by rounding alone
    last = (grid > t[-1]) & (grid - t[-1] <= GRID_ROUNDING_S)
    out[last] = vals[-1]
    return out


def loop_summary(logs: Path) -> dict:
    """``rate_hz`` (slowest agent), ``period_p99_ms``, ``setpoint_gap_max_ms`` and
    ``neighbour_age_p99_ms`` and ``neighbour_age_max_ms`` (worst agent), plus per-agent
    figures."""
    per = {}
    for path in sorted(logs.glob("*.jsonl")):
        _, s = read_tick_log(path)
        if s is not None:
            per[path.stem] = dict(s["summary"], neighbours=s.get("neighbours") or {},
                                  safety_events=s.get("safety_events"))

    def worst(key, fn):
        vals = [v[key] for v in per.values() if v.get(key) is not None]
        return fn(vals) if vals else None

    return {"rate_hz": worst("rate_hz", min), "period_p99_ms": worst("period_p99_ms", max),
            "setpoint_gap_max_ms": worst("setpoint_gap_max_ms", max),
            "neighbour_age_p99_ms": worst("neighbour_age_p99_ms", max),
            "neighbour_age_max_ms": worst("neighbour_age_max_ms", max),
            "compute_p99_ms": worst("compute_p99_ms", max), "agents": per}


def wait_for_ports(ports: list[int], timeout_s: float) -> None:
    """Wait until something listens on each UDP port (stubs send from them)."""
    deadline = time.time() + timeout_s
    for port in ports:
        while True:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    break  # taken: the stub is up
            if time.time() > deadline:
                raise GfmavError(f"no stub vehicle listening on udp 127.0.0.1:{port} "
                                 f"after {timeout_s:g} s")
            time.sleep(0.1)
