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
import contextlib
import json
import os
import selectors
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from gfmav.errors import ConfigError, GfmavError, LinkError
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.runtime.priority import autopilot_priority

__all__ = [
    "ENV_BINARY", "ENV_PX4", "SitlInstance", "SitlFleet", "VehicleStatus", "find_binary",
    "find_defaults", "find_px4", "px4_ports", "px4_instance_taken",
    "plan_fleet", "instance_ports", "ports_in_use", "run_command", "status_line", "add_subcommands",
]

ENV_BINARY = "GFMAV_SITL"
"""Environment variable naming the ``arducopter`` SITL binary."""

READY_TIMEOUT_S = 120.0
"""Default longest wait for every vehicle to become armable, wall s."""

STOP_GRACE_S = 3.0
"""Time between SIGTERM and SIGKILL when stopping an instance, s."""

_EXEC_DELAY_S = 1.0
"""The detached shell waits this long before it execs the binary: SITL records its parent's
PID at start-up and exits when that parent goes, so the launcher must be gone by then."""
_REQUEST_EVERY_S = 2.0
_STREAM_HZ = 2
_GCS_SYSID, _GCS_COMPID = 255, 190
_STATUS_STREAMS = (2, 12)  # MAV_DATA_STREAM_EXTENDED_STATUS (SYS_STATUS), EXTRA3 (EKF_STATUS_REPORT)


def _repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


def _shared_sitl(name: str, usable) -> tuple[Path | None, list[Path]]:
    """``shared/sitl/<name>`` beside (``../``) or inside the current folder or the repository:
    the first that ``usable`` accepts (None if none), and every place looked at."""
    looked: list[Path] = []
    for base in (Path.cwd(), _repo_root()):
        for rel in (f"../shared/sitl/{name}", f"shared/sitl/{name}"):
            p = (base / rel).resolve()
            if p not in looked:
                looked.append(p)
            if usable(p):
                return p, looked
    return None, looked


def find_binary(explicit: str | os.PathLike | None = None) -> Path:
    """The ``arducopter`` SITL binary: ``explicit``, ``$GFMAV_SITL``, ``../shared/sitl/arducopter``
    from the current folder or the repository, ``arducopter`` on ``PATH``.

    Raises
    ------
    GfmavError
        Not found, or not an executable file (one line).
    """
    def check(path: Path, origin: str) -> Path:
        if not path.is_file():
            raise GfmavError(f"ArduCopter SITL binary {path} ({origin}) not found")
        if not os.access(path, os.X_OK):
            raise GfmavError(f"ArduCopter SITL binary {path} ({origin}) is not executable")
        return path.resolve()

    if explicit is not None:
        return check(Path(explicit), "--binary")
    env = os.environ.get(ENV_BINARY)
    if env:
        return check(Path(env), f"${ENV_BINARY}")
    found, looked = _shared_sitl("arducopter", lambda p: p.is_file() and os.access(p, os.X_OK))
    if found is not None:
        return found
    on_path = shutil.which("arducopter")
    if on_path:
        return Path(on_path).resolve()
    raise GfmavError(f"no ArduCopter SITL binary found (looked in {', '.join(map(str, looked))} and "
                     f"PATH); give --binary or set ${ENV_BINARY}")


def find_defaults(binary: Path, explicit: str | os.PathLike | None = None) -> Path:
    """The parameter defaults file: ``explicit``, else ``copter.parm`` next to the binary."""
    p = Path(explicit) if explicit is not None else Path(binary).parent / "copter.parm"
    if not p.is_file():
        what = "--defaults" if explicit is not None else "defaults next to the binary"
        raise GfmavError(f"SITL parameter file {p} ({what}) not found; give --defaults FILE")
    return p.resolve()


SITL_AUTOPILOTS = ("ardupilot", "px4")
"""Profiles' autopilots ``gfmav sitl`` has a SITL for."""

ENV_PX4 = "GFMAV_PX4"
"""Environment variable naming PX4 SITL's ``run_instance.sh`` (``../shared/sitl/px4/``)."""

PX4_MAX_INSTANCE = 9
"""From instance 10 on every PX4 instance's API link goes to one port (``px4-rc.mavlink``)."""


def find_px4(explicit: str | os.PathLike | None = None) -> Path:
    """PX4 SITL's launcher ``run_instance.sh`` (with ``bin/px4`` and ``etc/`` beside it):
    ``explicit``, ``$GFMAV_PX4``, ``../shared/sitl/px4/run_instance.sh`` from the current
    folder or the repository.

    Raises
    ------
    GfmavError
        Not found, or not executable (one line).
    """
    def check(path: Path, origin: str) -> Path:
        if not path.is_file() or not os.access(path, os.X_OK):
            raise GfmavError(f"PX4 SITL launcher {path} ({origin}) not found or not executable")
        if not (path.parent / "bin" / "px4").is_file():
            raise GfmavError(f"PX4 SITL launcher {path} ({origin}) has no bin/px4 beside it")
        return path.resolve()

    if explicit is not None:
        return check(Path(explicit), "--px4")
    env = os.environ.get(ENV_PX4)
    if env:
        return check(Path(env), f"${ENV_PX4}")
    found, looked = _shared_sitl("px4/run_instance.sh", lambda p: p.is_file() and os.access(
        p, os.X_OK) and (p.parent / "bin" / "px4").is_file())
    if found is not None:
        return found
    raise GfmavError(f"no PX4 SITL found (looked for {', '.join(map(str, looked))}); give --px4 "
                     f"or set ${ENV_PX4}")


def px4_bin(launcher: Path, root: Path) -> Path:
    """A ``bin/`` PX4 can start from: its ``px4`` plus a ``px4-<module>`` command per module.

    PX4's start-up script runs each module as ``px4-<module>``, a symbolic link to ``px4``
    (``platforms/posix/src/px4/common/main.cpp``: a binary named ``px4-*`` is a client of
    the running server). A copy of the build that lost its links (each became a 3-byte file
    reading ``px4``) answers every one of them with "Permission denied" and boots nothing.
    So the links are made again in ``root/px4-bin`` (``px4`` itself a link to the real
    binary: PX4 finds its commands beside ``argv[0]``), and ``px4-alias.sh`` beside them."""
    src = launcher.parent / "bin"
    probe = src / "px4-param"
    if probe.is_symlink() or (probe.is_file() and os.access(probe, os.X_OK)):
        return src
    out = root / "px4-bin"
    out.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        target = out / f.name
        if target.is_symlink() or target.exists():
            continue
        if f.name == "px4" or f.name.endswith(".sh"):
            target.symlink_to(f.resolve())
        elif f.name.startswith("px4-"):
            target.symlink_to("px4")
    return out


def px4_ports(instance: int) -> list[tuple[str, int]]:
    """``(protocol, port)`` PX4 SITL instance ``I`` binds (``etc/init.d-posix/px4-rc.mavlink``):
    UDP 14580+I (API link), 18570+I (GCS link), 14280+I (payload), 13030+I (gimbal)."""
    return [("udp", 14580 + instance), ("udp", 18570 + instance), ("udp", 14280 + instance),
            ("udp", 13030 + instance)]


def px4_instance_taken(instance: int) -> bool:
    """Whether a PX4 server of instance ``I`` runs on this host: it holds an exclusive
    ``flock`` on ``/tmp/px4_lock-I`` while it runs (``platforms/posix/src/px4/common/main.cpp``,
    ``get_server_running``), whatever network namespace it is in."""
    import fcntl

    path = f"/tmp/px4_lock-{instance}"
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def instance_ports(instance: int) -> list[tuple[str, int]]:
    """``(protocol, port)`` an ArduPilot SITL instance binds besides its SERIAL0 target:
    UDP 5501+10 I (simulator input) and TCP 5760..5763+10 I (SERIAL0..2 and their spare)."""
    return [("udp", 5501 + 10 * instance)] + [("tcp", 5760 + 10 * instance + k) for k in range(4)]


def _port_free(proto: str, port: int, host: str = "0.0.0.0") -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM)
    try:
        if proto == "tcp":
            # SITL binds with SO_REUSEADDR: a connection in TIME_WAIT does not block it
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError:
        return False
    finally:
        s.close()
    return True


def ports_in_use(ports: Iterable[tuple[str, int]]) -> list[tuple[str, int]]:
    """The ``(protocol, port)`` of ``ports`` that something on this machine already holds."""
    return [(proto, port) for proto, port in ports if not _port_free(proto, port)]


@dataclass(frozen=True)
class SitlInstance:
    """The launch plan of one SITL instance: ArduCopter (``autopilot="ardupilot"``) or PX4
    with its SIH physics (``"px4"``)."""

    agent_id: str
    instance: int
    """ArduCopter's ``-I`` (moves its fixed ports by 10 per instance) or PX4's ``-i``
    (moves its ports by 1, 0..9, and names its host-wide ``/tmp/px4_lock-I``)."""
    system_id: int
    """``--sysid`` (MAV_SYSID); PX4 sets ``MAV_SYS_ID = I + 1`` itself (``rcS``)."""
    home: GeoPoint
    """Where it boots: ``--home LAT,LON,ALT,HEADING``, PX4's ``PX4_HOME_*``."""
    serial0_port: int
    """UDP port on ``host`` the vehicle sends its telemetry to, which the agent binds:
    ArduCopter's SERIAL0 (``--serial0 udpclient:HOST:PORT``), PX4's API link 14540+I."""
    workdir: Path
    """Its own folder (ArduCopter: ``eeprom.bin``, logs; PX4: ``parameters.bson``, ``eeprom/``;
    ``sitl.log``)."""
    host: str = "127.0.0.1"
    heading_deg: float = 0.0
    autopilot: str = "ardupilot"

    @property
    def kind(self) -> str:
        return "PX4" if self.autopilot == "px4" else "ArduCopter"

    @property
    def url(self) -> str:
        """The pymavlink connection string a controller binds to talk to this vehicle."""
        return f"udpin:{self.host}:{self.serial0_port}"

    @property
    def log_path(self) -> Path:
        return self.workdir / "sitl.log"

    def ports(self) -> list[tuple[str, int]]:
        """Every ``(protocol, port)`` that must be free before it starts, SERIAL0's first."""
        own = px4_ports(self.instance) if self.autopilot == "px4" else instance_ports(self.instance)
        return [("udp", self.serial0_port)] + own

    def env(self, speedup: float) -> dict[str, str]:
        """PX4's start-up environment (``etc/init.d-posix/rcS``, ``px4-rc.sihsim``): home,
        speed factor, and no ULog files (8 MB a flight); nothing for ArduCopter."""
        if self.autopilot != "px4":
            return {}
        h = self.home
        out = {"PX4_HOME_LAT": f"{h.lat_deg:.8f}", "PX4_HOME_LON": f"{h.lon_deg:.8f}",
               "PX4_HOME_ALT": f"{h.alt_m:.2f}", "PX4_PARAM_SDLOG_MODE": "-1"}
        if speedup != 1.0:
            out["PX4_SIM_SPEED_FACTOR"] = f"{speedup:g}"
        out.update(PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        return out

    def argv(self, binary: Path, defaults: Path | None, speedup: float) -> list[str]:
        if self.autopilot == "px4":
            # what run_instance.sh runs (binary: px4 in a bin/ of its commands, px4_bin),
            # started in the instance's folder: -d no shell, -i the instance, the ROMFS
            return [str(binary / "px4"), "-d", "-i", str(self.instance),
                    str(Path(defaults) / "etc")]
        h = self.home
        out = [str(binary), "-w", "--model", "+", "--speedup", f"{speedup:g}", "-I", str(self.instance),
               "--sysid", str(self.system_id),
               "--home", f"{h.lat_deg:.8f},{h.lon_deg:.8f},{h.alt_m:.2f},{self.heading_deg:g}",
               "--serial0", f"udpclient:{self.host}:{self.serial0_port}"]
        if defaults is not None:
            out += ["--defaults", str(defaults)]
        return out


def plan_fleet(mission, workdir: str | os.PathLike, *, base_port: int | None = None,
               agents: Iterable[str] | None = None, note: Callable[[str], None] | None = None
               ) -> list[SitlInstance]:
    """One :class:`SitlInstance` per ArduPilot or PX4 multirotor agent of ``mission`` (or of
    ``agents``, a subset of its ids): ArduCopter SITL for an ArduPilot profile, PX4 SITL
    (SIH) for a PX4 one, so a mission of both kinds (heterogeneous followers) gets both.

    Raises
    ------
    ConfigError
        An unknown id or one without a SITL in ``agents``, a PX4 agent of instance above 9,
        or no agent with a SITL at all.
    """
    from gfmav.runtime.agent import default_mavlink_url
    from gfmav.runtime.link import parse_url

    chosen = list(mission.agents)
    if agents is not None:
        wanted = [a.strip() for a in agents if a.strip()]
        chosen = [mission.agent(a) for a in wanted]  # one-line error for an unknown id
        for a in chosen:
            if a.vehicle.autopilot not in SITL_AUTOPILOTS:
                raise ConfigError(f"{mission.path}: agent {a.id!r} flies {a.vehicle.name!r} "
                                  f"(autopilot {a.vehicle.autopilot}), not an ArduPilot or PX4 "
                                  f"profile")
    copters = []
    for a in chosen:
        if a.vehicle.autopilot not in SITL_AUTOPILOTS:
            continue
        if a.vehicle.frame != "multirotor":
            if note is not None:
                note(f"agent {a.id}: {a.vehicle.frame} profile skipped (SITL here flies multirotors)")
            continue
        if a.vehicle.autopilot == "px4" and a.instance > PX4_MAX_INSTANCE:
            raise ConfigError(f"{mission.path}: agent {a.id!r} is instance {a.instance}; PX4 SITL "
                              f"takes instances 0..{PX4_MAX_INSTANCE} (from 10 on every API link "
                              f"goes to one port, px4-rc.mavlink)")
        copters.append(a)
    if not copters:
        autopilots = sorted({a.vehicle.autopilot for a in chosen})
        raise ConfigError(f"{mission.path}: no agent flies an ArduPilot or PX4 multirotor profile "
                          f"(autopilots here: {', '.join(autopilots) or 'none'}); nothing to launch")
    o = mission.origin
    plane = LocalTangentPlane(GeoPoint(float(o.lat_deg), float(o.lon_deg), float(o.alt_m)))
    root = Path(workdir)
    plan = []
    for a in copters:
        north, east = (a.vehicle.model.C @ a.x0)[:2]
        lat, lon, alt = plane.to_geodetic(float(north), float(east), 0.0)
        px4 = a.vehicle.autopilot == "px4"
        # PX4's API link is 14540+I whatever --base-port says (px4-rc.mavlink)
        port = (parse_url(default_mavlink_url(a)).port if base_port is None or px4
                else base_port + 10 * a.instance)
        if not 0 < port < 65536:
            raise ConfigError(f"--base-port {base_port} gives agent {a.id} port {port}, outside 1..65535")
        plan.append(SitlInstance(agent_id=a.id, instance=a.instance, system_id=a.instance + 1,
                                 home=GeoPoint(lat, lon, alt), serial0_port=port,
                                 workdir=root / f"inst-{a.id}", autopilot=a.vehicle.autopilot))
    return plan


@dataclass
class VehicleStatus:
    """What the readiness check has heard from one instance."""

    heartbeat: bool = False
    prearm_ok: bool = False
    """MAV_SYS_STATUS_PREARM_CHECK in SYS_STATUS ``onboard_control_sensors_health``."""
    ekf_ok: bool = False
    """EKF_STATUS_REPORT with an absolute horizontal position (or "is using GPS")."""
    last_text: str = ""
    """Latest STATUSTEXT (a pre-arm refusal explains a wait)."""
    ready_s: float | None = None
    """Wall time from start to armable, s."""
    sysid_seen: int | None = None
    addr: tuple | None = field(default=None, repr=False)

    @property
    def armable(self) -> bool:
        return self.heartbeat and self.prearm_ok and self.ekf_ok


def _die_with_parent() -> None:
    """A child's ``preexec_fn``: SIGTERM when its parent dies (``PR_SET_PDEATHSIG``), as
    ArduCopter SITL does by itself; PX4 would fly on after a test's process is killed."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)


class _Proc:
    """An instance's process: a child (``detach=False``) or a detached PID."""

    def __init__(self, pid: int, binary: Path, popen: subprocess.Popen | None = None):
        self.pid, self.binary, self.popen = pid, binary, popen

    def _command(self) -> str | None:
        """The running program's name, None once it has exited (zombies included)."""
        try:
            stat = Path(f"/proc/{self.pid}/stat").read_text()
            cmd = Path(f"/proc/{self.pid}/cmdline").read_bytes().split(b"\0")[0].decode()
        except OSError:
            return None
        return None if stat.rsplit(")", 1)[1].split()[0] == "Z" else Path(cmd).name

    def execed(self) -> bool:
        return self.popen is not None or self._command() == self.binary.name

    def alive(self) -> bool:
        if self.popen is not None:
            return self.popen.poll() is None
        # the detached shell until it execs, then the binary; anything else is a reused PID
        return self._command() in (self.binary.name, "sh")

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        self.signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while self.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.alive():
            self.signal(signal.SIGKILL)
            deadline = time.monotonic() + grace_s
            while self.alive() and time.monotonic() < deadline:
                time.sleep(0.05)
        if self.popen is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(timeout=grace_s)


class SitlFleet:
    """ArduCopter SITL instances started together, checked armable, stopped by PID.

    Parameters
    ----------
    instances : list of SitlInstance
        The plan (:func:`plan_fleet`, or built by hand).
    binary, defaults : path
        The ``arducopter`` binary and its parameter defaults (``None``: :func:`find_binary`,
        :func:`find_defaults`); looked up only when an instance is ArduCopter.
    px4 : path
        PX4's ``run_instance.sh`` (``None``: :func:`find_px4`); only when an instance is PX4.
    speedup : float
        SITL's ``--speedup``: simulated seconds per wall second.
    root : path, optional
        Where ``pids.json`` is written (default: the first instance's parent folder).
    detach : bool
        True: each instance is re-parented to init and outlives this process (the CLI).
        False: it is this process's child, and SITL ends itself when this process dies (tests).
    priority : {"above-agents", "normal"}
        ``above-agents`` (the default): at ``--speedup`` 1 each instance runs above the agents
        of the same host (:func:`gfmav.runtime.priority.autopilot_priority`), so that agents
        at real-time priority and other work cannot slow its clock; faster than real time it
        runs as fast as it can, and stays at the normal priority. ``normal``: as started by
        hand. What was obtained is in :attr:`priority_obtained` and ``pids.json``.
    """

    PRIORITIES = ("above-agents", "normal")

    def __init__(self, instances: Iterable[SitlInstance], *, binary=None, defaults=None,
                 speedup: float = 1.0, root: str | os.PathLike | None = None, detach: bool = True,
                 priority: str = "above-agents", px4=None):
        self.instances = list(instances)
        if not self.instances:
            raise ConfigError("no SITL instance to launch")
        if not (speedup > 0):
            raise ConfigError(f"--speedup must be > 0, got {speedup:g}")
        kinds = {i.autopilot for i in self.instances}
        self.binary = self.defaults = self.px4 = None
        if "ardupilot" in kinds:
            self.binary = find_binary(binary)
            self.defaults = find_defaults(self.binary, defaults)
        if "px4" in kinds:
            self.px4 = find_px4(px4)
        self.speedup = float(speedup)
        self.root = Path(root) if root is not None else self.instances[0].workdir.parent
        self.detach = detach
        if priority not in self.PRIORITIES:
            raise ConfigError(f"--priority must be one of {', '.join(self.PRIORITIES)}, got {priority!r}")
        self.priority = priority
        self.priority_obtained = "normal"
        self.status = {i.agent_id: VehicleStatus() for i in self.instances}
        self._procs: dict[str, _Proc] = {}
        self._t_start: float | None = None

    @property
    def urls(self) -> dict[str, str]:
        """``{agent id: pymavlink connection string}`` of every instance."""
        return {i.agent_id: i.url for i in self.instances}

    @property
    def pids(self) -> dict[str, int]:
        return {a: p.pid for a, p in self._procs.items()}

    def __enter__(self) -> SitlFleet:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def check_ports(self) -> None:
        """Raise :class:`LinkError` naming the first port that is planned twice or taken."""
        owner: dict[tuple[str, int], str] = {}
        for inst in self.instances:
            for p in inst.ports():
                if p in owner:
                    raise LinkError(f"SITL {owner[p]} and {inst.agent_id} would both use {p[0]} port "
                                    f"{p[1]}; choose another --base-port")
                owner[p] = inst.agent_id
        for inst in self.instances:
            if inst.autopilot == "px4" and px4_instance_taken(inst.instance):
                raise LinkError(f"SITL {inst.agent_id}: PX4 instance {inst.instance} already runs "
                                f"on this host (/tmp/px4_lock-{inst.instance} is held)")
            taken = ports_in_use(inst.ports())
            if taken:
                proto, port = taken[0]
                raise LinkError(f"SITL {inst.agent_id} (instance {inst.instance}): {proto} port {port} "
                                f"is in use (another SITL or controller?)")

    def start(self) -> None:
        """Launch every instance (after checking its ports) and write ``pids.json``."""
        self.check_ports()
        self._t_start = time.monotonic()
        try:
            for inst in self.instances:
                inst.workdir.mkdir(parents=True, exist_ok=True)
                proc = self._procs[inst.agent_id] = self._launch(inst)
                if self.priority == "above-agents" and self.speedup <= 1.0:
                    # set before the binary execs (its threads inherit it): the detached
                    # launch sleeps first, the child one is raised within milliseconds
                    self.priority_obtained = autopilot_priority(proc.pid)
            deadline = time.monotonic() + _EXEC_DELAY_S + 10.0
            while not all(p.execed() or not p.alive() for p in self._procs.values()):
                if time.monotonic() > deadline:
                    raise GfmavError(f"SITL did not start within {_EXEC_DELAY_S + 10:g} s")
                time.sleep(0.05)
        except BaseException:
            self.stop()
            raise
        self._write_pids()

    def _launch(self, inst: SitlInstance) -> _Proc:
        if inst.autopilot == "px4":
            bin_dir = px4_bin(self.px4, self.root)
            launcher = program = bin_dir / "px4"
            argv = inst.argv(bin_dir, self.px4.parent, self.speedup)
        else:
            launcher = program = self.binary
            argv = inst.argv(self.binary, self.defaults, self.speedup)
        env = dict(os.environ, **inst.env(self.speedup))
        if not self.detach:
            with open(inst.log_path, "wb") as log:
                p = subprocess.Popen(argv, cwd=inst.workdir, stdin=subprocess.DEVNULL, stdout=log,
                                     stderr=subprocess.STDOUT, start_new_session=True, env=env,
                                     preexec_fn=_die_with_parent if inst.autopilot == "px4" else None)
            return _Proc(p.pid, program, popen=p)
        # The outer shell prints the PID of a background subshell and exits, so the subshell
        # is re-parented to init before it execs the binary (keeping its PID).
        script = (f'cd "$1" || exit 1; shift; {{ sleep {_EXEC_DELAY_S:g}; exec "$@"; }} '
                  '</dev/null >sitl.log 2>&1 & echo $!')
        r = subprocess.run(["sh", "-c", script, "sh", str(inst.workdir), *argv], capture_output=True,
                           text=True, start_new_session=True, timeout=10, env=env)
        try:
            pid = int(r.stdout.strip())
        except ValueError:
            raise GfmavError(f"SITL {inst.agent_id}: could not start {launcher} "
                             f"({r.stderr.strip() or 'no PID'})") from None
        return _Proc(pid, program)

    def _write_pids(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        doc = {"binary": str(self.binary), "px4": str(self.px4), "speedup": self.speedup,
               "priority": self.priority_obtained, "instances": [
            {"agent": i.agent_id, "autopilot": i.autopilot, "instance": i.instance,
             "sysid": i.system_id,
             "pid": self._procs[i.agent_id].pid, "url": i.url, "workdir": str(i.workdir)}
            for i in self.instances if i.agent_id in self._procs]}
        (self.root / "pids.json").write_text(json.dumps(doc, indent=2) + "\n")

    def alive(self) -> dict[str, bool]:
        return {a: p.alive() for a, p in self._procs.items()}

    def wait_armable(self, timeout: float = READY_TIMEOUT_S,
                     on_ready: Callable[[SitlInstance, VehicleStatus], None] | None = None
                     ) -> dict[str, VehicleStatus]:
        """Listen on every SERIAL0 port until each vehicle is armable, then release the ports.

        Streams are asked for (SYS_STATUS, EKF_STATUS_REPORT) and stopped again once a
        vehicle is ready, so a client that connects afterwards finds only heartbeats.

        Raises
        ------
        GfmavError
            An instance exited, or ``timeout`` wall seconds passed (names the vehicle and its
            latest STATUSTEXT).
        """
        from gfmav.mavlink.codec import Codec
        from gfmav.mavlink.codec import mavlink2 as ml

        if not self._procs:
            raise GfmavError("SITL fleet not started")
        sel = selectors.DefaultSelector()
        socks = []
        try:
            for inst in self.instances:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    s.bind((inst.host, inst.serial0_port))
                except OSError as e:
                    s.close()
                    raise LinkError(f"SITL {inst.agent_id}: cannot listen on udp {inst.host}:"
                                    f"{inst.serial0_port} ({e.strerror})") from None
                s.setblocking(False)
                socks.append(s)
                sel.register(s, selectors.EVENT_READ, (inst, Codec(_GCS_SYSID, _GCS_COMPID)))
            return self._watch(sel, timeout, on_ready, ml)
        finally:
            sel.close()
            for s in socks:
                s.close()

    def _watch(self, sel, timeout, on_ready, ml):
        by_id = {i.agent_id: i for i in self.instances}
        sock_of = {key.data[0].agent_id: (key.fileobj, key.data[1]) for key in sel.get_map().values()}
        asked: dict[str, float] = {}
        deadline = time.monotonic() + timeout

        def send(agent_id, msg):
            st = self.status[agent_id]
            sock, codec = sock_of[agent_id]
            with contextlib.suppress(OSError):
                sock.sendto(codec.encode(msg), st.addr)

        def streams(agent_id, start: bool):
            if by_id[agent_id].autopilot == "px4":
                return  # PX4 streams its API link's set at once and keeps it for the agent
            sysid = by_id[agent_id].system_id
            ids = _STATUS_STREAMS if start else (ml.MAV_DATA_STREAM_ALL,)
            for stream in ids:
                send(agent_id, ml.MAVLink_request_data_stream_message(
                    sysid, 1, stream, _STREAM_HZ if start else 0, 1 if start else 0))

        while True:
            pending = [a for a, st in self.status.items() if not st.armable]
            if not pending:
                return dict(self.status)
            now = time.monotonic()
            for a in pending:
                if not self._procs[a].alive():
                    inst = by_id[a]
                    raise GfmavError(f"SITL {a} (instance {inst.instance}) exited during start-up; "
                                     f"see {inst.log_path}: {_last_line(inst.log_path)}")
                st = self.status[a]
                if st.addr is not None and now - asked.get(a, -1e9) > _REQUEST_EVERY_S:
                    streams(a, True)
                    asked[a] = now
            if now > deadline:
                a = pending[0]
                st = self.status[a]
                if not st.heartbeat and st.sysid_seen is not None:
                    missing = f"heartbeats from system {st.sysid_seen}, expected {by_id[a].system_id}"
                elif not st.heartbeat:
                    missing = "no heartbeat"
                else:
                    missing = "pre-arm checks failing" if not st.prearm_ok else "EKF without GPS position"
                raise GfmavError(f"SITL {a} not armable after {timeout:g} s ({missing}"
                                 + (f"; last message: {st.last_text!r}" if st.last_text else "")
                                 + f"); see {by_id[a].log_path}")
            for key, _ in sel.select(timeout=0.2):
                inst, codec = key.data
                st = self.status[inst.agent_id]
                while True:
                    try:
                        data, addr = key.fileobj.recvfrom(65535)
                    except OSError:  # drained (BlockingIOError), or an ICMP error
                        break
                    for m in codec.decode(data).messages:
                        if m.get_srcComponent() != 1:
                            continue
                        st.sysid_seen = m.get_srcSystem()
                        if m.get_srcSystem() != inst.system_id:
                            continue
                        was_ready = st.armable
                        self._observe(st, m, addr, ml, inst.autopilot)
                        if st.armable and not was_ready:
                            st.ready_s = time.monotonic() - (self._t_start or time.monotonic())
                            streams(inst.agent_id, False)
                            if on_ready is not None:
                                on_ready(inst, st)

    @staticmethod
    def _observe(st: VehicleStatus, m, addr, ml, autopilot: str = "ardupilot") -> None:
        kind = m.get_type()
        if autopilot == "px4" and kind == "GLOBAL_POSITION_INT":
            # sent on each vehicle_global_position (src/modules/mavlink/streams/
            # GLOBAL_POSITION_INT.hpp), which EKF2 publishes once it has a global origin and
            # its yaw aligned (src/modules/ekf2/EKF2.cpp, PublishGlobalPosition)
            st.ekf_ok = True
        if kind == "HEARTBEAT":
            st.heartbeat = True
            st.addr = addr
        elif kind == "SYS_STATUS":
            st.prearm_ok = bool(m.onboard_control_sensors_health & ml.MAV_SYS_STATUS_PREARM_CHECK)
        elif kind == "EKF_STATUS_REPORT":
            f = m.flags
            st.ekf_ok = bool(f & ml.EKF_POS_HORIZ_ABS) and not f & ml.EKF_CONST_POS_MODE
        elif kind == "STATUSTEXT":
            st.last_text = m.text
            if "is using GPS" in m.text:
                st.ekf_ok = True

    def stop(self) -> None:
        """Stop every instance by PID (SIGTERM, then SIGKILL) and remove ``pids.json``."""
        procs = list(self._procs.values())
        for p in procs:
            p.signal(signal.SIGTERM)
        for p in procs:
            p.stop()
        self._procs.clear()
        with contextlib.suppress(OSError):
            (self.root / "pids.json").unlink()


def _last_line(path: Path) -> str:
    try:
        lines = [x for x in path.read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return "no log"
    return lines[-1].strip() if lines else "empty log"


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
    fleet = SitlFleet(plan, binary=args.binary, defaults=args.defaults, speedup=args.speedup,
                      root=workdir, detach=True, priority=args.priority, px4=args.px4)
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
        print(f"gfmav sitl: {' and '.join(kinds)} at speedup {fleet.speedup:g}, priority "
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
