"""The SITL instances of a plan as running processes (:class:`SitlFleet`): started together
(detached, or as this process's children) above the agents' priority, listened to on each
SERIAL0 port until every vehicle is armable (:class:`VehicleStatus`), stopped by PID.

Imports :mod:`gfmav.sitl_host`, :mod:`gfmav.sitl_plan`, :mod:`gfmav.runtime.priority`,
:mod:`gfmav.errors`, and (deferred) :mod:`gfmav.mavlink.codec`; :mod:`gfmav.sitl` imports it.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from gfmav.errors import ConfigError, GfmavError, LinkError
from gfmav.runtime.priority import autopilot_priority
from gfmav.sitl_host import find_binary, find_defaults, find_px4, ports_in_use, px4_bin, px4_instance_taken
from gfmav.sitl_plan import SitlInstance

READY_TIMEOUT_S = 120.0
"""Default longest wait for every vehicle to become armable, wall s."""

STOP_GRACE_S = 3.0
"""Time between SIGTERM and SIGKILL when stopping an instance, s."""

_EXEC_DELAY_S = 1.0
"""The detached shell waits this long before it execs the binary: SITL records its parent's
PID at start-up and exits when that parent goes, so the launcher must be gone by then."""
_REQUEST_EVERY_S = 2.0
_SLOW_DOWN_EVERY_S = 0.5
_STREAM_HZ = 2
_GCS_SYSID, _GCS_COMPID = 255, 190
_STATUS_STREAMS = (2, 12)  # MAV_DATA_STREAM_EXTENDED_STATUS (SYS_STATUS), EXTRA3 (EKF_STATUS_REPORT)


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
    """Wall time from start to armable (and, booted faster, back at the fleet's speedup), s."""
    booting: bool = False
    """Booted faster than the fleet flies (:class:`SitlFleet` ``boot_speedup``) and not yet
    confirmed back at its speedup (``SIM_SPEEDUP`` echoed in PARAM_VALUE)."""
    sysid_seen: int | None = None
    addr: tuple | None = field(default=None, repr=False)

    @property
    def armable(self) -> bool:
        return self.heartbeat and self.prearm_ok and self.ekf_ok

    @property
    def ready(self) -> bool:
        return self.armable and not self.booting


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
    boot_speedup : float, optional
        Boot each ArduCopter instance this many times faster than real time, and set it back
        to ``speedup`` (``SIM_SPEEDUP``, which SITL applies at its next frame:
        ``libraries/SITL/SIM_Aircraft.cpp``, ``Aircraft::fill_fdm``) as soon as it is armable,
        before :meth:`wait_armable` returns: its EKF converges in a fifth of the 30-50 wall
        seconds at 5. A booting instance stays at the normal priority (faster than real time
        it runs as fast as it can) and is raised above the agents once it is back at
        ``speedup`` 1. PX4 instances boot at ``speedup``.
    """

    PRIORITIES = ("above-agents", "normal")

    def __init__(self, instances: Iterable[SitlInstance], *, binary=None, defaults=None,
                 speedup: float = 1.0, root: str | os.PathLike | None = None, detach: bool = True,
                 priority: str = "above-agents", px4=None, boot_speedup: float | None = None):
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
        if boot_speedup is not None and not (boot_speedup >= speedup):
            raise ConfigError(f"--boot-speedup must be at least --speedup ({speedup:g}), "
                              f"got {boot_speedup:g}")
        self.boot_speedup = None if boot_speedup in (None, speedup) else float(boot_speedup)
        self.root = Path(root) if root is not None else self.instances[0].workdir.parent
        self.detach = detach
        if priority not in self.PRIORITIES:
            raise ConfigError(f"--priority must be one of {', '.join(self.PRIORITIES)}, got {priority!r}")
        self.priority = priority
        self.priority_obtained = "normal"
        self.status = {i.agent_id: VehicleStatus(booting=self._boots_fast(i))
                       for i in self.instances}
        self._procs: dict[str, _Proc] = {}
        self._t_start: float | None = None

    def _boots_fast(self, inst: SitlInstance) -> bool:
        return self.boot_speedup is not None and inst.autopilot != "px4"

    def _launch_speedup(self, inst: SitlInstance) -> float:
        return self.boot_speedup if self._boots_fast(inst) else self.speedup

    def _raise_when_real_time(self, inst: SitlInstance, before_exec: bool) -> None:
        """Above the agents (``priority`` ``above-agents``), once the instance keeps real
        time: before its binary execs, or, booted faster, every thread once it is back."""
        if self.priority != "above-agents" or self.speedup > 1.0:
            return
        if before_exec == self._boots_fast(inst):
            return  # booting faster: not yet (it runs as fast as it can); or raised already
        pid = self._procs[inst.agent_id].pid
        tids = [pid] if before_exec else _threads(pid)
        for tid in tids:
            self.priority_obtained = autopilot_priority(tid)
        if not before_exec:
            self._write_pids()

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
                self._procs[inst.agent_id] = self._launch(inst)
                # set before the binary execs (its threads inherit it): the detached
                # launch sleeps first, the child one is raised within milliseconds
                self._raise_when_real_time(inst, before_exec=True)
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
            argv = inst.argv(self.binary, self.defaults, self._launch_speedup(inst))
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
               "boot_speedup": self.boot_speedup,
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

        def slow_down(agent_id):
            # back to the fleet's speedup; ArduPilot echoes a PARAM_SET with PARAM_VALUE
            send(agent_id, ml.MAVLink_param_set_message(
                by_id[agent_id].system_id, 1, b"SIM_SPEEDUP", self.speedup,
                ml.MAV_PARAM_TYPE_REAL32))

        while True:
            pending = [a for a, st in self.status.items() if not st.ready]
            if not pending:
                return dict(self.status)
            now = time.monotonic()
            for a in pending:
                if not self._procs[a].alive():
                    inst = by_id[a]
                    raise GfmavError(f"SITL {a} (instance {inst.instance}) exited during start-up; "
                                     f"see {inst.log_path}: {_last_line(inst.log_path)}")
                st = self.status[a]
                if st.armable and now - asked.get(a, -1e9) > _SLOW_DOWN_EVERY_S:
                    slow_down(a)
                    asked[a] = now
                elif (not st.armable and st.addr is not None
                      and now - asked.get(a, -1e9) > _REQUEST_EVERY_S):
                    streams(a, True)
                    asked[a] = now
            if now > deadline:
                a = pending[0]
                st = self.status[a]
                if not st.heartbeat and st.sysid_seen is not None:
                    missing = f"heartbeats from system {st.sysid_seen}, expected {by_id[a].system_id}"
                elif not st.heartbeat:
                    missing = "no heartbeat"
                elif st.armable:
                    missing = f"armable, but SIM_SPEEDUP {self.speedup:g} not confirmed"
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
                        was_ready, was_armable = st.ready, st.armable
                        self._observe(st, m, addr, ml, inst.autopilot)
                        if st.booting and m.get_type() == "PARAM_VALUE" and \
                                m.param_id == "SIM_SPEEDUP" and abs(m.param_value - self.speedup) < 1e-3:
                            st.booting = False
                            self._raise_when_real_time(inst, before_exec=False)
                        if st.armable and not was_armable:
                            streams(inst.agent_id, False)
                            asked.pop(inst.agent_id, None)
                        if st.ready and not was_ready:
                            st.ready_s = time.monotonic() - (self._t_start or time.monotonic())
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


def _threads(pid: int) -> list[int]:
    """The thread ids of process ``pid`` (``/proc/PID/task``); ``[pid]`` where unreadable."""
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except (OSError, ValueError):
        return [pid]


def _last_line(path: Path) -> str:
    try:
        lines = [x for x in path.read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return "no log"
    return lines[-1].strip() if lines else "empty log"
