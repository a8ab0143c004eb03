"""``gfmav sitl``: one real SITL per ArduPilot or PX4 agent of a mission, ready to fly.

A profile's ``autopilot`` chooses: ArduCopter SITL for ``ardupilot``, PX4 SITL with its
built-in SIH physics for ``px4`` (``../shared/sitl/px4/``, ``--px4`` or ``$GFMAV_PX4``), so a
mission of both kinds of followers gets both. A PX4 agent of instance ``I`` (0..9) gets
``px4 -d -i I`` in its own folder with ``PX4_HOME_*`` at the mission origin plus its start,
``PX4_SIM_SPEED_FACTOR`` from ``--speedup`` and no ULog files; PX4 streams to UDP 14540+I
(the agent's default port), binds 14580+I, 18570+I, 14280+I and 13030+I, sets
``MAV_SYS_ID = I + 1`` and holds ``/tmp/px4_lock-I`` host-wide, all checked free first. Its
readiness is the pre-arm bit of SYS_STATUS and a global position (GLOBAL_POSITION_INT).

Each ArduPilot multirotor agent of the mission gets an ``arducopter`` process (instance
``I = agent.instance``, system id ``I + 1``, its own working folder) whose home is the
mission origin shifted by the agent's initial output ``C x0``, and whose SERIAL0 is a UDP
client of the port the agent will listen on (``udpin:127.0.0.1:14550+10 I``, the layout of
:func:`gfmav.runtime.agent.default_mavlink_url`; ``--base-port P`` moves it to ``P+10 I``).

Command line
------------
``gfmav sitl [MISSION] [--binary PATH] [--defaults FILE] [--speedup K] [--base-port P]
[--workdir DIR] [--agents ID,ID...] [--wait/--no-wait] [--timeout S] [--json]``

The binary is ``--binary``, else ``$GFMAV_SITL``, else ``../shared/sitl/arducopter`` from the
current folder or the repository (and ``arducopter`` on ``PATH``); the parameter defaults are
``--defaults``, else ``copter.parm`` next to the binary. The processes are detached (their
parent is init, so they outlive the launcher's shell) and their PIDs written to
``DIR/pids.json``. The command then waits until every vehicle is armable (heartbeat from the
expected system id, the pre-arm bit of SYS_STATUS set, the EKF on an absolute horizontal
position), prints one line per vehicle and the ``gfmav run`` command, and stays in the
foreground; Ctrl-C or SIGTERM stops every instance by PID (SIGTERM, then SIGKILL).

While it waits, ``gfmav sitl`` itself listens on each SERIAL0 port; it asks for the two
streams it needs, stops them again and closes the port before it reports ready, so the
agent can bind it and finds the vehicle as it booted (heartbeats only).

Each instance binds UDP ``5501+10 I`` (its simulator input) and TCP ``5760..5763+10 I``
(SERIAL0..2; SERIAL1/2 at ``tcp:127.0.0.1:5762+10 I`` take a second ground station); these
and the SERIAL0 port must be free.

Python
------
::

    fleet = SitlFleet(plan_fleet(mission, workdir), binary=find_binary(), speedup=5)
    with fleet:                      # start() ... stop()
        fleet.wait_armable(120)
        fleet.urls                   # {agent id: "udpin:127.0.0.1:PORT"}
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
import time
from pathlib import Path

from gfmav.errors import ConfigError, GfmavError
from gfmav.sitl_fleet import READY_TIMEOUT_S, STOP_GRACE_S, SitlFleet, VehicleStatus, _last_line
from gfmav.sitl_host import (
    ENV_BINARY,
    ENV_PX4,
    PX4_MAX_INSTANCE,
    find_binary,
    find_defaults,
    find_px4,
    instance_ports,
    ports_in_use,
    px4_bin,
    px4_instance_taken,
    px4_ports,
)
from gfmav.sitl_plan import SITL_AUTOPILOTS, SitlInstance, plan_fleet

__all__ = [
    "ENV_BINARY", "ENV_PX4", "SitlInstance", "SitlFleet", "VehicleStatus", "find_binary",
    "find_defaults", "find_px4", "px4_ports", "px4_instance_taken",
    "plan_fleet", "instance_ports", "ports_in_use", "run_command", "status_line", "add_subcommands",
    "px4_bin", "SITL_AUTOPILOTS", "PX4_MAX_INSTANCE", "READY_TIMEOUT_S", "STOP_GRACE_S",
]


def status_line(inst: SitlInstance, st: VehicleStatus, pid: int | None) -> str:
    """One line per vehicle: agent, instance, system id, URL, home, state."""
    h = inst.home
    state = (f"armable after {st.ready_s:.1f} s" if st.armable and st.ready_s is not None
             else "armable" if st.armable else "started")
    return (f"sitl {inst.agent_id}: {inst.kind} instance {inst.instance}, sysid {inst.system_id}, {inst.url}, home "
            f"{h.lat_deg:.7f},{h.lon_deg:.7f},{h.alt_m:.1f}, pid {pid}: {state}")


def run_command(mission_arg: str | None, plan: list[SitlInstance], base_port: int | None,
                speedup: float, keys: Path | None = None) -> str:
    """The ``gfmav run`` command line that flies the mission on these instances (with
    ``--secure keys`` where the bus keys are not where ``gfmav run`` finds them itself)."""
    parts = ["gfmav", "run"]
    if mission_arg:
        parts.append(mission_arg)
    if keys is not None:
        parts += ["--secure", str(keys)]
    if base_port is not None:
        for inst in plan:
            parts += ["--mavlink", f"{inst.agent_id}={inst.url}"]
    if speedup != 1.0:
        parts += ["--clock", "vehicle"]
    return shlex.join(parts)


def _bus_keys(mission_arg: str | None, m, workdir: Path, out) -> Path | None:
    """The bus keys for the run command: None where ``gfmav run`` finds ``gfmav keys`` output
    beside the mission; else throw-away keys for every agent written to ``workdir/keys``."""
    from gfmav.bus.security import keys_beside, write_mission_keys

    if keys_beside(mission_arg, m.name).is_dir():
        return None
    keys = workdir / "keys"
    if not (keys / "ca.crt").exists():
        write_mission_keys(m.name, [a.id for a in m.agents], keys, days=7.0)
        print(f"gfmav sitl: throw-away bus keys for mission {m.name} in {keys}/ (gfmav keys "
              f"makes lasting ones)", file=out, flush=True)
    return keys


def cmd_sitl(args) -> int:
    from gfmav.cli_common import default_out
    from gfmav.mission import load_mission

    m = load_mission(args.mission)
    notes: list[str] = []
    agents = args.agents.split(",") if args.agents else None
    workdir = Path(args.workdir) if args.workdir else default_out("sitl", m.name)
    plan = plan_fleet(m, workdir, base_port=args.base_port, agents=agents, note=notes.append)
    if args.boot_speedup is not None and not args.wait:
        raise ConfigError("--boot-speedup needs --wait (the speedup is set back once armable)")
    fleet = SitlFleet(plan, binary=args.binary, defaults=args.defaults, speedup=args.speedup,
                      root=workdir, detach=True, priority=args.priority, px4=args.px4,
                      boot_speedup=args.boot_speedup)
    out = sys.stderr if args.json else sys.stdout
    for n in notes:
        print(f"gfmav sitl: {n}", file=out, flush=True)

    def terminate(signum, frame):
        # the first Ctrl-C or SIGTERM stops the fleet; a second one (a `timeout` that also
        # signals, an impatient user) must not cut that stop short and leave instances running
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    previous_int = signal.signal(signal.SIGINT, terminate)
    try:
        fleet.start()
        kinds = [f"{n} {kind} SITL instance(s) of {path}" for kind, path in
                 (("ArduCopter", fleet.binary), ("PX4", fleet.px4))
                 if (n := sum(i.kind == kind for i in plan))]
        boot = f" (ArduCopter booting at {fleet.boot_speedup:g})" if fleet.boot_speedup else ""
        print(f"gfmav sitl: {' and '.join(kinds)} at speedup {fleet.speedup:g}{boot}, priority "
              f"{_priority_words(fleet)}, PIDs in {workdir / 'pids.json'}", file=out, flush=True)
        if args.wait:
            fleet.wait_armable(args.timeout, on_ready=lambda i, st: print(
                status_line(i, st, fleet.pids.get(i.agent_id)), file=out, flush=True))
        else:
            for inst in plan:
                print(status_line(inst, fleet.status[inst.agent_id], fleet.pids.get(inst.agent_id)),
                      file=out, flush=True)
        command = run_command(args.mission, plan, args.base_port, fleet.speedup,
                              keys=_bus_keys(args.mission, m, workdir, out))
        if args.json:
            print(json.dumps({
                "ready": bool(args.wait), "binary": str(fleet.binary), "px4": str(fleet.px4),
                "speedup": fleet.speedup,
                "workdir": str(workdir), "run": command,
                "vehicles": [{"agent": i.agent_id, "autopilot": i.autopilot,
                              "instance": i.instance, "sysid": i.system_id,
                              "url": i.url, "pid": fleet.pids.get(i.agent_id),
                              "home": [i.home.lat_deg, i.home.lon_deg, i.home.alt_m],
                              "ready_s": fleet.status[i.agent_id].ready_s, "log": str(i.log_path)}
                             for i in plan]}), flush=True)
        else:
            print(f"fly it with:  {command}", flush=True)
        if fleet.speedup != 1.0 and len(plan) > 1:
            print(f"gfmav sitl: note: at --speedup {fleet.speedup:g} each instance keeps its own clock; "
                  "agents on --clock vehicle expect one shared clock, so fly a multi-vehicle mission "
                  "at --speedup 1", file=out, flush=True)
        if not args.json:
            print("gfmav sitl: Ctrl-C stops every instance", flush=True)
        while True:
            dead = [a for a, ok in fleet.alive().items() if not ok]
            if dead:
                inst = next(i for i in plan if i.agent_id == dead[0])
                raise GfmavError(f"SITL {inst.agent_id} exited; see {inst.log_path}: "
                                 f"{_last_line(inst.log_path)}")
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("gfmav sitl: stopping", file=out, flush=True)
        return 0
    finally:
        # a second Ctrl-C or SIGTERM must not cut the stop short and leave instances running
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        try:
            fleet.stop()
        finally:
            signal.signal(signal.SIGINT, previous_int)
            signal.signal(signal.SIGTERM, previous)


def _priority_words(fleet: SitlFleet) -> str:
    if fleet.priority_obtained != "normal":
        return f"{fleet.priority_obtained} above the agents'"
    if fleet.priority == "normal":
        return "normal (--priority normal)"
    if fleet.speedup > 1.0:
        return "normal (faster than real time it takes what it can)"
    return "normal (no permission to raise it: agents on this host can slow its clock)"


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def add_subcommands(sub) -> None:
    """Register ``gfmav sitl`` on the CLI's subparsers."""
    s = sub.add_parser("sitl", help="launch one ArduCopter SITL per ArduPilot agent and one PX4 "
                                    "SITL (SIH) per PX4 agent of a mission")
    s.add_argument("mission", nargs="?", help="mission file (default: the embedded default)")
    s.add_argument("--binary", metavar="PATH",
                   help=f"arducopter SITL binary (default: ${ENV_BINARY} or ../shared/sitl/arducopter)")
    s.add_argument("--defaults", metavar="FILE", help="parameter defaults (default: copter.parm by the binary)")
    s.add_argument("--px4", metavar="PATH",
                   help=f"PX4 SITL's run_instance.sh (default: ${ENV_PX4} or "
                        "../shared/sitl/px4/run_instance.sh)")
    s.add_argument("--priority", choices=SitlFleet.PRIORITIES, default="above-agents",
                   help="above-agents (default): at --speedup 1 each instance runs above the "
                        "agents' real-time priority, so they cannot slow its clock; normal: as "
                        "started by hand")
    s.add_argument("--speedup", type=_positive_float, default=1.0, metavar="K",
                   help="simulated seconds per wall second (default 1; above 1 fly with --clock vehicle)")
    s.add_argument("--boot-speedup", type=_positive_float, default=None, metavar="K",
                   help="boot ArduCopter instances K times faster and set them back to --speedup "
                        "once armable (SIM_SPEEDUP): armable in seconds instead of 30-50 s")
    s.add_argument("--base-port", type=int, default=None, metavar="P",
                   help="ArduCopter: SERIAL0 of instance I goes to udp P+10 I (default 14550); "
                        "PX4's API link is 14540+I whatever this says")
    s.add_argument("--workdir", metavar="DIR", help="instance folders and pids.json "
                   "(default: runs/<time>-sitl-<mission>)")
    s.add_argument("--agents", metavar="ID,ID...",
                   help="only these agents (default: every ArduPilot and PX4 one)")
    s.add_argument("--wait", action=argparse.BooleanOptionalAction, default=True,
                   help="wait until every vehicle is armable (default: wait)")
    s.add_argument("--timeout", type=_positive_float, default=READY_TIMEOUT_S, metavar="S",
                   help=f"longest wait for armable, wall s (default {READY_TIMEOUT_S:g})")
    s.add_argument("--json", action="store_true", help="print one JSON object once ready (status on stderr)")
    s.set_defaults(func=cmd_sitl)
