"""Subcommands of the live system: ``gfmav stub``, ``gfmav agent``, ``gfmav run``, ``gfmav demo``."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gfmav.argtypes import fraction, positive
from gfmav.errors import GfmavError
from gfmav.runtime.run_files import counters, finish_run

__all__ = ["add_subcommands", "counters", "initial_states"]



def _mission_and_design(path):
    from gfmav.cli_common import load_and_design as _load

    return _load(path)


_positive = positive("s")


def cmd_stub(args) -> int:
    from gfmav.mission import load_mission
    from gfmav.runtime.priority import raise_priority
    from sim_stub.cli import run_mission_stubs

    key = _link_key(args)
    m = load_mission(args.mission)
    raise_priority(lambda s: print(s, flush=True))
    run_mission_stubs(m, base_port=args.base_port, speedup=args.speedup, lockstep=args.lockstep,
                      boot_delay_s=args.boot_delay, duration_s=args.duration,
                      mavlink_key=None if key is None else key.key, gcs_port=args.gcs_port,
                      tcp_base_port=args.tcp_base_port, mavlink_loss=args.mavlink_loss,
                      reboots=tuple(args.reboot), exit_with_parent=args.exit_with_parent)
    return 0


def _link_key(args):
    """The ``--mavlink-key`` of a command as a :class:`gfmav.runtime.link.LinkKey` (or None)."""
    from gfmav.mavlink.signing import load_key
    from gfmav.runtime.link import LinkKey

    if args.mavlink_key is None:
        return None
    return LinkKey(load_key(args.mavlink_key), log=lambda s: print(s, file=sys.stderr, flush=True))


def cmd_agent(args) -> int:
    from gfmav.runtime.agent import AgentOptions, AgentProcess
    from gfmav.runtime.link import link_signing

    key = _link_key(args)
    m, d = _mission_and_design(args.mission)
    m.agent(args.id)  # a one-line error for an unknown id
    if args.zenoh_tls is not None:
        if args.zenoh_listen:
            raise GfmavError("--zenoh-listen: with --zenoh-tls an agent is a client of the "
                             "mission router and listens on nothing")
        plain = [e for e in args.zenoh_connect if not e.startswith("tls/")]
        if plain or not args.zenoh_connect:
            raise GfmavError(f"--zenoh-connect {plain[0] if plain else '(none)'}: with "
                             "--zenoh-tls connect to the mission router's tls/<host>:<port>")
        check_tls(m, args.zenoh_tls, [args.id])
    opt = AgentOptions(
        mavlink_url=args.mavlink, system_id=args.sysid, zenoh_connect=tuple(args.zenoh_connect),
        zenoh_listen=tuple(args.zenoh_listen), zenoh_config=args.zenoh_config,
        safety=not args.no_safety, on_exit=args.on_exit,
        log_path=Path(args.log) if args.log else None, t_end=args.t_end, clock=args.clock,
        barrier_hold_s=args.barrier_hold, plausibility=not args.no_plausibility,
        zenoh_loss=args.zenoh_loss, zenoh_tls=args.zenoh_tls, preflight=args.preflight)
    say = OutliveStdout(Path(args.log).with_suffix(".out") if args.log else None)
    agent = AgentProcess(m, args.id, opt, log=say, d=d)
    with link_signing(key):
        rc = asyncio.run(agent.run())
    # the run is over and said so (tick log closed, summary written, vehicle released): leave
    # without the interpreter's finalization, where a native runtime's thread can still abort
    # the process (a leader released in GUIDED, its summary written, then exit -6 in a CI run)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


class OutliveStdout:
    """An agent's log lines on stdout, and once stdout is gone (the supervisor that reads
    it was killed: the pipe breaks) in ``fallback`` (the tick log's ``.out``), stderr with
    them, so that the agent flies on to its end and says what it did instead of dying of a
    broken pipe."""

    def __init__(self, fallback: Path | None) -> None:
        self.fallback = fallback
        self.switched = False

    def __call__(self, line: str) -> None:
        try:
            print(line, flush=True)
        except (BrokenPipeError, OSError) as e:
            if self.switched:
                return
            self._switch(e)
            print(line, flush=True)

    def _switch(self, e: OSError) -> None:
        self.switched = True
        target = os.open(self.fallback if self.fallback is not None else os.devnull,
                         os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        for fd in (1, 2):
            os.dup2(target, fd)
        os.close(target)
        # fresh streams on the new descriptors (the old ones hold what the pipe refused)
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        print(f"stdout gone ({e.strerror or e}: the supervisor stopped reading); this "
              f"agent's lines go on here", flush=True)


def run_until_stopped(coro):
    """``asyncio.run(coro)`` where Ctrl-C and SIGTERM cancel it (the supervisor then stops
    the agents, which leave their vehicles holding, and writes what was flown)."""
    import signal

    async def main():
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        return await coro

    return asyncio.run(main())


def check_tls(m, folder, agent_ids=None) -> None:
    """One-line errors, before anything starts, for a ``--zenoh-tls`` folder that is missing,
    for another mission, or holds a missing, expired, foreign or misnamed identity."""
    from gfmav.bus.security import SUPERVISOR, load_keys

    keys = load_keys(folder, m.name)
    for name in agent_ids if agent_ids is not None else [a.id for a in m.agents] + [SUPERVISOR]:
        keys.identity(name)


_TLS_HELP = ("key folder of gfmav keys: Zenoh over mutual TLS with the mission's certificates "
             "and access control (each agent may put on its own keys only)")

INSECURE_WARNING = ("warning: --insecure: the agents' Zenoh bus is plain TCP without access "
                    "control; any process that reaches {listen} can read every state and "
                    "publish forged ones (a leader's position, a neighbour's, a start epoch)")
"""The one line ``gfmav run --insecure`` and ``gfmav demo --insecure`` print."""


def bus_keys(args, m, *, out: Path | None = None) -> str | None:
    """The key folder a run's bus is secured with, or None on ``--insecure`` (after its
    warning line). ``--secure DIR`` first, then ``gfmav keys`` output beside the mission
    (:func:`gfmav.bus.security.keys_beside`); with neither, the demo makes throw-away keys in
    its run folder ``out`` and ``gfmav run`` refuses in one line saying how to make them."""
    from gfmav.bus.security import keys_beside, write_mission_keys

    if args.insecure:
        if args.zenoh_tls is not None:
            raise GfmavError("--insecure and --secure contradict each other: choose one")
        print(INSECURE_WARNING.format(listen=args.zenoh_listen), file=sys.stderr)
        return None
    folder = args.zenoh_tls
    if folder is None:
        beside = keys_beside(args.mission, m.name)
        if beside.is_dir():
            folder = str(beside)
        elif out is not None:
            folder = str(out / "keys")
            write_mission_keys(m.name, [a.id for a in m.agents], Path(folder), days=1.0)
        else:
            made = "gfmav keys" + (f" {args.mission}" if args.mission else "")
            raise GfmavError(f"mission {m.name} flies on a secure bus and has no keys at {beside}: "
                             f"make them with `{made}`, or give --secure DIR, or fly the plain "
                             f"bus with --insecure")
    check_tls(m, folder)
    return folder


def _progress_bar(total: float, enabled: bool):
    from gfmav.cli_common import progress as _progress

    return _progress(total, "mission", enabled)


def cmd_run(args) -> int:
    from gfmav.cli_common import default_out
    from gfmav.runtime.link import link_signing
    from gfmav.runtime.supervisor import run_mission

    key = _link_key(args)  # a bad key file fails here, before any agent starts
    m, d = _mission_and_design(args.mission)
    tls = bus_keys(args, m)
    out = Path(args.out) if args.out else default_out("run", m.name)
    t_end = args.t_end if args.t_end is not None else m.horizon_s
    quiet = args.json
    log = (lambda s: None) if quiet and not args.verbose else (lambda s: print(s, file=sys.stderr))
    show = sys.stderr.isatty() and not args.verbose
    t0 = time.time()
    urls = mavlink_urls(m, args.mavlink)
    with _progress_bar(t_end, show) as bar, link_signing(key):
        result = run_until_stopped(run_mission(
            m, d, out, safety=not args.no_safety, t_end=args.t_end, in_process=args.in_process,
            zenoh_listen=args.zenoh_listen, progress=lambda t, n: bar(t),
            log=log if not show else (lambda s: None), clock=args.clock, mavlink_urls=urls,
            on_exit=args.on_exit, zenoh_tls=tls, preflight=not args.no_preflight,
            assemble=args.assemble,
            agent_extra=["--mavlink-key", args.mavlink_key] if args.mavlink_key else None))
    result.loop["wall_time_s"] = time.time() - t0
    summary = finish_run(result)
    _report(summary, result, out, args.json)
    return outcome(summary, result, safety=not args.no_safety)


ON_EXIT = ("hold", "brake", "land", "rtl")


def _agent_at(form: str, example: str):
    """A parser of ``AGENT@T:DURATION`` options (``form`` and ``example`` for its error)."""
    def parse(text: str) -> tuple[str, float, float]:
        m = re.fullmatch(r"([^@]+)@([0-9.]+):([0-9.]+)", text)
        if m is None:
            raise argparse.ArgumentTypeError(f"{text!r} is not {form} (e.g. {example})")
        return m.group(1), float(m.group(2)), float(m.group(3))
    return parse


_reboot = _agent_at("AGENT@T:DOWN", "7@10:2")
"""``AGENT@T:DOWN``: power-cycle agent AGENT's vehicle T s into its flight, off for DOWN s."""
_stall = _agent_at("AGENT@T:DURATION", "3@10:3")
"""``AGENT@T:DUR``: stop agent AGENT's process at mission time T for DUR s."""
_KEY_HELP = ("MAVLink 2 signing key (64 hex digits, mode 0600; python -m gfmav.mavlink.signing "
             "new FILE writes one): sign every message and accept only signed ones")


def mavlink_urls(m, specs: list[str]) -> dict[str, str]:
    """``ID=URL`` options of ``gfmav run --mavlink`` as a map (one-line errors)."""
    urls = {}
    for spec in specs or []:
        agent_id, sep, url = spec.partition("=")
        if not sep or not url:
            raise GfmavError(f"--mavlink {spec!r}: expected ID=URL, e.g. F1=udpin:127.0.0.1:14560")
        m.agent(agent_id)  # a one-line error for an unknown id
        if agent_id in urls:
            raise GfmavError(f"--mavlink: agent {agent_id} given twice")
        urls[agent_id] = url
    return urls


def outcome(summary: dict, result, safety: bool = True) -> int:
    """Exit status of a live run: 130 when it was stopped before its end (what was flown is
    written); 1 when an agent failed, a figure could not be computed (``missing``: the final
    window was degraded) or, with safety on, a pair left the band."""
    if result.interrupted:
        return 130
    failed = any(c != 0 for c in result.exit_codes.values())
    unsafe = safety and summary.get("safety_violations", 0) > 0
    return 1 if failed or unsafe or summary.get("missing") else 0


def _report(summary, result, out, as_json) -> None:
    from gfmav.report import format_summary

    if as_json:
        print(json.dumps({k: v for k, v in summary.items() if k != "offline"}))
        return
    print(format_summary(summary))
    lp = summary["loop"]
    print(f"loop: {lp['rate_hz'] or 0:.1f} Hz, period p99 {lp['period_p99_ms'] or 0:.1f} ms, "
          f"setpoint gap max {lp['setpoint_gap_max_ms'] or 0:.1f} ms, "
          f"neighbour age p99 {lp['neighbour_age_p99_ms'] or 0:.1f} ms")
    behind = summary["counters"].get("vehicles_behind_real_time_s") or {}
    if behind:
        print(f"vehicles behind real time (their commands acted late): "
              f"{', '.join(f'{k} {s:.0f} s' for k, s in behind.items())}; slowest clock "
              f"{summary['counters']['vehicle_rate_min']:.2f}x")
    bad = {k: c for k, c in result.exit_codes.items() if c != 0}
    if bad:
        print(f"agents that failed: {', '.join(f'{k} (exit {c})' for k, c in bad.items())}")
    print(f"run written to {out}/ (run.mcap, metrics.json, loop.json, figures, agents/*.jsonl)")


def fidelity(summary: dict, mission) -> list[str]:
    """The demo's fidelity criteria; returns what failed."""
    fails = []
    s = mission.safety.params
    te = summary.get("final_tracking_error_max")
    if te is None or te > 0.1:
        fails.append(f"final tracking error {te} m > 0.1 m")
    for g, v in summary["groups"].items():
        if v["max_distance"] is not None and v["max_distance"] >= s.D_CM_max:
            fails.append(f"group {g} max distance {v['max_distance']:.3f} m >= {s.D_CM_max:g} m")
        if v["min_distance"] is not None and v["min_distance"] <= s.D_CA_min:
            fails.append(f"group {g} min distance {v['min_distance']:.3f} m <= {s.D_CA_min:g} m")
    if summary.get("safety_violations"):
        fails.append(f"{summary['safety_violations']} safety violations")
    lo = summary.get("leader_observer_error_final_max")
    if lo is None or lo > 0.2:
        fails.append(f"leader observers not converged ({lo})")
    so = summary.get("state_observer_error_final_max")
    if so is None or so > 0.2:
        fails.append(f"state observers not converged ({so})")
    return fails


def initial_states(mission, run) -> list | None:
    """The followers' measured states at their first ticks of a live run (for its offline
    twin), or None when a follower has none. Free-running, a follower whose loop stalled at the
    start ticks first a few ticks late; its vehicle held its start until then (the hold
    setpoints it streamed before the start)."""
    out = []
    for i, a in enumerate(mission.followers):
        x = run.x[:, i, :a.vehicle.model.n]
        ticked = np.flatnonzero(np.isfinite(x).all(axis=1))
        if not len(ticked):
            return None
        out.append(x[ticked[0]])
    return out


def cmd_demo(args) -> int:
    from gfmav.cli_common import default_out
    from gfmav.runtime.agent import FREE_RUNNING_HOLD_S
    from gfmav.runtime.supervisor import Faults, run_mission, wait_for_ports
    from gfmav.sampled_sim import simulate_sampled

    m, d = _mission_and_design(args.mission)
    for n, _, _ in args.reboot:
        if n not in {a.id for a in m.agents}:
            raise GfmavError(f"--reboot: mission {m.name} has no agent {n!r}")
    out = Path(args.out) if args.out else default_out("demo", m.name)
    out.mkdir(parents=True, exist_ok=True)
    tls = bus_keys(args, m, out=out)  # before the stubs start
    t_end = args.t_end if args.t_end is not None else m.horizon_s
    say = (lambda s: print(s, file=sys.stderr)) if not args.json else (lambda s: None)
    clock = "wall" if args.realtime else "vehicle"
    say(f"demo: {len(m.agents)} stub vehicles and {len(m.agents)} agents for mission {m.name}, "
        f"{t_end:g} s in real time ({'free-running' if args.realtime else 'lockstep'}); "
        f"run folder {out}/")
    if tls is not None:
        say(f"demo: secure bus (mutual TLS and access control, keys in {tls}/); watch it with "
            f"`gfmav monitor --secure {tls}`")
    stub_log = open(out / "stubs.log", "w")
    argv = [sys.executable, "-m", "gfmav", "stub", "--exit-with-parent"] \
        + ([args.mission] if args.mission else []) \
        + ([] if args.realtime else ["--lockstep"]) \
        + (["--mavlink-loss", repr(args.mavlink_loss)] if args.mavlink_loss else []) \
        + [a for n, t, dn in args.reboot for a in ("--reboot", f"{n}@{t:g}:{dn:g}")]
    for n, t, dn in args.reboot:
        say(f"fault injection: agent {n}'s vehicle power-cycled {t:g} s into its flight, "
            f"off for {dn:g} s")
    faults = Faults(zenoh_loss=args.zenoh_loss, stalls=tuple(args.stall))
    for name, value in (("MAVLink loss", args.mavlink_loss), ("Zenoh loss", args.zenoh_loss)):
        if value:
            say(f"fault injection: {name} {value:.0%}")
    for agent, t, dur in faults.stalls:
        say(f"fault injection: agent {agent} stopped at t = {t:g} s for {dur:g} s")
    # its own session: a Ctrl-C at the terminal reaches the agents (which leave their
    # vehicles holding) but not the vehicles, which this process stops once the agents are done
    stubs = subprocess.Popen(argv, stdout=stub_log, stderr=subprocess.STDOUT,
                             start_new_session=True)
    try:
        wait_for_ports([14580 + a.instance for a in m.agents], 30.0)
        if stubs.poll() is not None:
            raise GfmavError(f"the stub vehicles exited (see {out / 'stubs.log'})")
        t0 = time.time()
        show = sys.stderr.isatty() and not args.json and not args.verbose
        agent_log = open(out / "agents.log", "w")

        def log(s):
            agent_log.write(s + "\n")
            if args.verbose:
                print(s, file=sys.stderr)

        with _progress_bar(t_end, show) as bar:
            result = run_until_stopped(run_mission(
                m, d, out, safety=not args.no_safety, t_end=args.t_end, in_process=args.in_process,
                zenoh_listen=args.zenoh_listen, progress=lambda t, n: bar(t), log=log,
                clock=clock, faults=faults, zenoh_tls=tls,
                preflight=not args.no_preflight, assemble=args.assemble))
        agent_log.close()
        result.loop["wall_time_s"] = time.time() - t0
        # the twin predicts the barrier over the horizon the agents used
        offline = simulate_sampled(m, d, safety=not args.no_safety,
                                   t_end=float(result.run.t[-1]) if result.interrupted else t_end,
                                   initial_states=initial_states(m, result.run),
                                   hold_s=FREE_RUNNING_HOLD_S if args.realtime else None)
        summary = finish_run(result, offline=offline)
    finally:
        stubs.terminate()
        try:
            stubs.wait(10)
        except subprocess.TimeoutExpired:
            stubs.kill()
        stub_log.close()
    _report(summary, result, out, args.json)
    fails = fidelity(summary, m) if not args.no_safety else []
    if not args.json:
        print("fidelity: " + ("all criteria hold" if not fails else "not met: " + "; ".join(fails)))
    status = outcome(summary, result, safety=not args.no_safety)
    return 1 if status or (args.strict and fails) else 0


def add_subcommands(sub) -> None:
    from gfmav.runtime.supervisor import DEFAULT_ZENOH_LISTEN

    s = sub.add_parser("stub", help="start one stub MAVLink vehicle per agent of a mission")
    s.add_argument("mission", nargs="?", help="mission file (default: the embedded default)")
    s.add_argument("--base-port", type=int, default=None, help="first stream port (default 14540)")
    s.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per real second")
    s.add_argument("--boot-delay", type=float, default=None, metavar="S",
                   help="seconds before the vehicles are armable")
    s.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S s")
    s.add_argument("--lockstep", action="store_true",
                   help="simulated time waits for every controller's stamped setpoint (one per "
                        "tick of the mission's rate) and never runs ahead of real time; for "
                        "agents with --clock vehicle")
    s.add_argument("--mavlink-key", metavar="FILE", help=_KEY_HELP)
    s.add_argument("--mavlink-loss", type=fraction, default=0.0, metavar="P",
                   help="fault injection: every vehicle drops this fraction of its datagrams "
                        "in each direction")
    s.add_argument("--gcs-port", type=int, default=None, metavar="PORT",
                   help="PX4 vehicles also stream to PORT (e.g. 14550, QGroundControl) from a "
                        "GCS link on udp 18570+instance, as PX4 SITL")
    s.add_argument("--tcp-base-port", type=int, default=None, metavar="PORT",
                   help="ArduPilot vehicles also serve MAVLink on tcp PORT+10*instance (e.g. "
                        "5760, as ArduPilot SITL's SERIAL0)")
    s.add_argument("--exit-with-parent", action="store_true",
                   help="stop (and free the ports) once the process that started this one is "
                        "gone (gfmav demo starts its stubs so)")
    s.add_argument("--reboot", type=_reboot, action="append", default=[], metavar="AGENT@T:DOWN",
                   help="fault injection: power-cycle agent AGENT's vehicle T s after it entered "
                        "its external mode, off for DOWN s; repeatable")
    s.set_defaults(func=cmd_stub)

    s = sub.add_parser("agent", help="run one agent (follower or leader) against its vehicle")
    s.add_argument("mission", help="mission file")
    s.add_argument("--id", required=True, help="agent id in the mission")
    s.add_argument("--mavlink", metavar="URL",
                   help="pymavlink connection string (default: udpin:127.0.0.1:14540+instance)")
    s.add_argument("--sysid", type=int, default=None, help="expected system id (default instance+1)")
    s.add_argument("--mavlink-key", metavar="FILE", help=_KEY_HELP)
    s.add_argument("--zenoh-connect", action="append", default=[], metavar="EP")
    s.add_argument("--zenoh-listen", action="append", default=[], metavar="EP")
    s.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    s.add_argument("--zenoh-tls", "--secure", metavar="DIR",
                   help=_TLS_HELP + "; connect as this agent's identity (tls/ endpoints)")
    s.add_argument("--no-safety", action="store_true", help="law (5)")
    s.add_argument("--no-plausibility", action="store_true",
                   help="take neighbours' states as they come (default: refuse impossible ones)")
    s.add_argument("--zenoh-loss", type=fraction, default=0.0, metavar="P",
                   help="fault injection: drop this fraction of the neighbours' states on arrival")
    s.add_argument("--on-exit", choices=ON_EXIT, default="hold",
                   help="what the vehicle is left doing at the end, on Ctrl-C or SIGTERM: hold "
                        "(hover in place: PX4 AUTO.LOITER, ArduCopter GUIDED position target), "
                        "brake, land or rtl")
    s.add_argument("--log", metavar="FILE", help="tick log (JSON lines)")
    s.add_argument("--t-end", type=float, default=None, metavar="S")
    s.add_argument("--clock", choices=("wall", "vehicle"), default="wall",
                   help="tick on this computer's clock (default; real vehicles) or on the "
                        "vehicle's time stamps (simulated vehicles sharing one clock, "
                        "gfmav stub --lockstep)")
    s.add_argument("--preflight", action="store_true",
                   help="wait for the supervisor's pre-flight verdict before the start "
                        "(gfmav run gives this; see gfmav run --help)")
    s.add_argument("--barrier-hold", type=_positive, default=None, metavar="S",
                   help="horizon over which the barrier is predicted, i.e. the longest a "
                        "command may be held (default: one period on the vehicle's clock; 0.2 s "
                        "or the longest recent tick period on the wall clock)")
    s.set_defaults(func=cmd_agent)

    for name, func, helptext in (
            ("run", cmd_run, "run every agent of a mission against the vehicles that answer"),
            ("demo", cmd_demo, "stub vehicles + every agent of the default mission, recorded")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("mission", nargs="?", help="mission file (default: the embedded default)")
        s.add_argument("--out", metavar="DIR", help="run folder (default: a new timestamped one)")
        s.add_argument("--no-safety", action="store_true", help="law (5)")
        s.add_argument("--t-end", type=float, default=None, metavar="S")
        s.add_argument("--in-process", action="store_true",
                       help="all agents in one process: one Zenoh session, the followers' "
                            "core steps batched")
        s.add_argument("--zenoh-listen", default=DEFAULT_ZENOH_LISTEN, metavar="EP")
        s.add_argument("--zenoh-tls", "--secure", metavar="DIR",
                       help=_TLS_HELP + "; the run listens on tls/ as the mission router "
                            "(default: the gfmav keys folder beside the mission, MISSION.keys"
                            + ("; else throw-away keys in the run folder)" if name == "demo"
                               else ")"))
        s.add_argument("--insecure", action="store_true",
                       help="fly the plain Zenoh bus: no TLS, no access control (any process "
                            "that reaches it can read and forge states)")
        s.add_argument("--no-preflight", action="store_true",
                       help="start without the pre-flight check (default: before the start the "
                            "sampled twin is flown from where the vehicles are, and a predicted "
                            "entry into D_CA,min or break of D_CM,max refuses the start, naming "
                            "the pair and the time)")
        s.add_argument("--assemble", action="store_true",
                       help="when the pre-flight check refuses the start, fly every vehicle to "
                            "its start first (up to a transit altitude of its own, across, "
                            "down) and check again")
        s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
        s.add_argument("--verbose", action="store_true", help="print every agent's log lines")
        if name == "run":
            s.add_argument("--clock", choices=("wall", "vehicle"), default="wall",
                           help="the agents' clock (see gfmav agent --help)")
            s.add_argument("--mavlink", action="append", default=[], metavar="ID=URL",
                           help="one agent's MAVLink connection string (repeat per agent; "
                                "default: the stub's port layout, see gfmav agent --help)")
            s.add_argument("--on-exit", choices=ON_EXIT, default="hold",
                           help="what every vehicle is left doing (see gfmav agent --help)")
            s.add_argument("--mavlink-key", metavar="FILE", help=_KEY_HELP)
        if name == "demo":
            s.add_argument("--realtime", action="store_true",
                           help="free-running stubs and agents on the wall clock, as with real "
                                "vehicles (default: lockstep on the stubs' clock)")
            s.add_argument("--strict", action="store_true",
                           help="exit 1 when any fidelity criterion is not met (default: only "
                                "when an agent failed or the safety band was left)")
            s.add_argument("--mavlink-loss", type=fraction, default=0.0, metavar="P",
                           help="fault injection: every stub vehicle drops this fraction of "
                                "its MAVLink datagrams in each direction")
            s.add_argument("--zenoh-loss", type=fraction, default=0.0, metavar="P",
                           help="fault injection: every agent drops this fraction of its "
                                "neighbours' states on arrival")
            s.add_argument("--stall", type=_stall, action="append", default=[],
                           metavar="AGENT@T:DUR",
                           help="fault injection: stop agent AGENT's process (SIGSTOP) at "
                                "mission time T for DUR s; repeatable")
            s.add_argument("--reboot", type=_reboot, action="append", default=[],
                           metavar="AGENT@T:DOWN",
                           help="fault injection: power-cycle agent AGENT's vehicle T s into "
                                "its flight, off for DOWN s; repeatable")
        s.set_defaults(func=func)
