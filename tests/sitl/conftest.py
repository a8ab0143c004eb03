"""Fixtures of the ``sitl`` tier: a real ArduCopter SITL (shared by a whole session) and the
stub's ArduCopter flavour, behind one client so that each flow is written once.

Port strategy: every SITL instance started here takes an instance number in
:data:`INSTANCES` that is reserved with an exclusive ``flock`` on
``$TMPDIR/gfmav-sitl-instance-I.lock`` (held for the session), and only when every port it
binds is free: UDP 5501+10 I, TCP 5760..5763+10 I and its SERIAL0 target UDP
``SERIAL0_BASE + 10 I``. Two test runs on one machine thus never pick the same instance, and
a port held by anything else makes the run move on to the next number. SITL runs as a
child of the test process (``detach=False``): it exits by itself if pytest is killed.

PX4 SITL instances take a number in 0..9 (:data:`PX4_INSTANCES`: from 10 on PX4's API links
share one port), reserved the same way on ``$TMPDIR/gfmav-px4-instance-I.lock`` and only when
no PX4 of that number runs on the host (its ``/tmp/px4_lock-I``, host-wide even across network
namespaces) and its ports (UDP 14540+I, 14580+I, 18570+I, 14280+I, 13030+I) are free. PX4
sets ``MAV_SYS_ID = I + 1`` itself, so its agent is told that system id.

``gfmav sitl`` itself launches the fixed instance numbers of its mission; its end-to-end test
(``test_sitl_cli.py``) runs it in a private network namespace (``unshare -n``) instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import os
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from gfmav.errors import GfmavError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint
from gfmav.mission import load_mission
from gfmav.sitl import (
    SitlFleet,
    SitlInstance,
    find_binary,
    find_defaults,
    find_px4,
    instance_ports,
    ports_in_use,
    px4_instance_taken,
    px4_ports,
)
from tests.stub.conftest import free_ports

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SPEEDUP = 5.0
"""Simulated seconds per wall second, on SITL and on the stub."""
INSTANCES = range(20, 60)
PX4_INSTANCES = range(0, 10)
SERIAL0_BASE = 25000
HOME = GeoPoint(-35.363262, 149.165237, 584.0)
GCS_SYSID = 255
BOOT_TIMEOUT_S = 90.0
"""Wall seconds for SITL to become armable (about 9 s at speedup 5 here)."""
FLEET_BOOT_SPEEDUP = 5.0
"""The fleets' ArduCopters boot at this speedup and fly at 1 (``SitlFleet(boot_speedup=)``)."""


def _sitl_binary() -> Path:
    try:
        binary = find_binary()
    except GfmavError as e:
        pytest.skip(f"no ArduCopter SITL: {e}")
    try:
        r = subprocess.run([str(binary), "--help"], capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"ArduCopter SITL {binary} does not run here: {e}")
    if r.returncode != 0:
        pytest.skip(f"ArduCopter SITL {binary} does not run here (exit {r.returncode})")
    return binary


@contextlib.contextmanager
def _lease(kind: str, numbers: range, busy):
    """The first number of ``numbers`` that no other test run holds (an exclusive ``flock`` on
    ``$TMPDIR/gfmav-<kind>-instance-I.lock``, held until the block ends) and ``busy(I)`` does
    not call taken; skips the test when there is none."""
    for i in numbers:
        path = Path(tempfile.gettempdir()) / f"gfmav-{kind}-instance-{i}.lock"
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if busy(i):
            os.close(fd)
            continue
        try:
            yield i
        finally:
            os.close(fd)
        return
    pytest.skip(f"no free {kind} instance in {numbers.start}..{numbers.stop - 1}")


@contextlib.contextmanager
def lease_instance():
    """An instance number (and its SERIAL0 port) no other test run holds and whose ports are free."""
    def busy(i):
        return bool(ports_in_use(instance_ports(i) + [("udp", SERIAL0_BASE + 10 * i)]))

    with _lease("sitl", INSTANCES, busy) as i:
        yield i, SERIAL0_BASE + 10 * i


@contextlib.contextmanager
def lease_px4_instance():
    """A PX4 instance number no other test run holds, no PX4 on the host runs, with its ports free."""
    def busy(i):
        return px4_instance_taken(i) or bool(ports_in_use([("udp", 14540 + i)] + px4_ports(i)))

    with _lease("px4", PX4_INSTANCES, busy) as i:
        yield i


@pytest.fixture(scope="session")
def px4_launcher() -> Path:
    try:
        return find_px4()
    except GfmavError as e:
        pytest.skip(f"no PX4 SITL: {e}")


@pytest.fixture(scope="session")
def sitl_binary() -> Path:
    return _sitl_binary()


class _SharedSitl:
    """One armable ArduCopter SITL at :data:`SPEEDUP`, booted on first use and shared by the
    flows of ``test_sitl_clients.py``; :func:`retire` stops it before the fleets fly (idle, it
    took 12 % of a CPU through the missions' ten minutes) and a later use boots it again."""

    def __init__(self) -> None:
        self.stack: contextlib.ExitStack | None = None
        self.fleet: SitlFleet | None = None

    def get(self, sitl_binary: Path, tmp_path_factory) -> SitlFleet:
        if self.fleet is None:
            with contextlib.ExitStack() as stack:
                i, serial0 = stack.enter_context(lease_instance())
                inst = SitlInstance(agent_id="sitl", instance=i, system_id=i + 1, home=HOME,
                                    serial0_port=serial0, workdir=tmp_path_factory.mktemp("sitl"))
                fleet = stack.enter_context(SitlFleet(
                    [inst], binary=sitl_binary, defaults=find_defaults(sitl_binary),
                    speedup=SPEEDUP, detach=False))
                fleet.wait_armable(BOOT_TIMEOUT_S)
                self.stack, self.fleet = stack.pop_all(), fleet
        return self.fleet

    def retire(self) -> None:
        if self.stack is not None:
            stack, self.stack, self.fleet = self.stack, None, None
            stack.close()


_SHARED = _SharedSitl()

FLEET_MODULES = ("test_sitl_crossing.py", "test_sitl_mission.py", "test_sitl_mixed.py")
"""The tests that boot fleets of their own (the last of the suite's real-time worker)."""


@pytest.fixture(scope="module")
def sitl_fleet(sitl_binary, tmp_path_factory):
    """The shared SITL (:class:`_SharedSitl`)."""
    return _SHARED.get(sitl_binary, tmp_path_factory)


def pytest_runtest_setup(item):
    if Path(str(item.fspath)).name in FLEET_MODULES:
        _SHARED.retire()


def pytest_sessionfinish(session):
    _SHARED.retire()


@dataclasses.dataclass
class Backend:
    """Where a flow finds its vehicle."""

    name: str
    port: int
    """UDP port the client binds (the vehicle streams to it)."""
    system_id: int
    speedup: float
    mavsdk_url: str
    """Where MAVSDK connects: the stub's UDP port; SITL's SERIAL1 (so that MAVSDK's stream
    requests stay on their own channel)."""
    log: Path | None = None


@pytest.fixture(scope="module", params=["stub", "sitl"])
def backend(request):
    """The vehicle of a flow: the stub with an ArduPilot copter profile, or real SITL."""
    if request.param == "sitl":
        fleet = request.getfixturevalue("sitl_fleet")
        inst = fleet.instances[0]
        yield Backend("sitl", inst.serial0_port, inst.system_id, fleet.speedup,
                      f"tcpout://127.0.0.1:{5762 + 10 * inst.instance}", log=inst.log_path)
        return
    from gfmav.vehicle import load_vehicle
    from sim_stub.cli import add_vehicle
    from sim_stub.server import StubServer, StubThread

    profile = load_vehicle(HERE / "vehicles" / "ardupilot_copter.toml")
    base = free_ports(1, span=6)
    server = StubServer(speedup=SPEEDUP)
    add_vehicle(server, profile, 0, base_port=base, origin=HOME)
    with StubThread(server):
        yield Backend("stub", base, 1, SPEEDUP, f"udpin://127.0.0.1:{base}")


class Vehicle:
    """A pymavlink ground station bound to the backend's port, timed on the vehicle's clock.

    ``t_s`` is the latest ``time_boot_ms`` seen, in s; windows such as "6 s of setpoints" are
    measured on it, and wall deadlines are the vehicle durations divided by the speedup
    with a margin.
    """

    def __init__(self, backend: Backend):
        from pymavlink import mavutil

        self.backend = backend
        self.sysid = backend.system_id
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{backend.port}",
                                               source_system=GCS_SYSID, source_component=190)
        self.t_s: float | None = None
        self.seen: list = []
        self.texts: list[str] = []
        self.intervals: set[int] = set()
        self.armed = False
        self.recv("HEARTBEAT")  # udpin replies to where the vehicle sends from

    def wall(self, vehicle_s: float) -> float:
        return vehicle_s / self.backend.speedup * 2.0 + 5.0

    @property
    def mav(self):
        """The connection's MAVLink object, read each time: pymavlink replaces it when the
        first MAVLink 2 frame arrives (a copy taken before would still send MAVLink 1,
        without extension fields such as ``mission_type``)."""
        return self.conn.mav

    def recv(self, types, timeout_s: float = 10.0, cond=None):
        """The next message of ``types`` (meeting ``cond``) within ``timeout_s`` vehicle seconds."""
        types = {types} if isinstance(types, str) else set(types)
        deadline = time.monotonic() + self.wall(timeout_s)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                where = f"; log {self.backend.log}" if self.backend.log else ""
                raise AssertionError(f"{self.backend.name}: no {sorted(types)} within {timeout_s:g} s "
                                     f"(last texts: {self.texts[-3:]}{where})")
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.2))
            if m is None or m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
                continue
            self.seen.append(m)
            kind = m.get_type()
            if hasattr(m, "time_boot_ms"):
                self.t_s = m.time_boot_ms / 1000.0
            if kind == "STATUSTEXT":
                self.texts.append(m.text)
            elif kind == "HEARTBEAT":
                self.armed = bool(m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
            if kind in types and (cond is None or cond(m)):
                return m

    def command(self, command: int, *params, timeout_s: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.sysid, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout_s, cond=lambda m: m.command == command)

    def set_interval(self, msg_id: int, rate_hz: float):
        self.intervals.add(msg_id)
        return self.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz)

    def telemetry(self, rate_hz: float = 10.0) -> None:
        ack = self.set_interval(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate_hz)
        assert ack.result == ml.MAV_RESULT_ACCEPTED, ack
        self.recv("LOCAL_POSITION_NED")

    def set_mode(self, name: str) -> None:
        number = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "LAND": 9}[name]
        ack = self.command(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)
        assert ack.result == ml.MAV_RESULT_ACCEPTED, (name, ack)
        self.recv("HEARTBEAT", cond=lambda m: m.custom_mode == number)

    def velocity(self, type_mask: int, vn: float, ve: float, vd: float = 0.0, z: float = -10.0) -> None:
        self.mav.set_position_target_local_ned_send(
            0, self.sysid, 1, ml.MAV_FRAME_LOCAL_NED, type_mask, 0.0, 0.0, z, vn, ve, vd,
            0.0, 0.0, 0.0, 0.0, 0.0)

    def stream_for(self, duration_s: float, setpoint=None):
        """LOCAL_POSITION_NED samples over ``duration_s`` vehicle seconds, calling
        ``setpoint()`` after each (a setpoint stream at the telemetry rate)."""
        first = self.recv("LOCAL_POSITION_NED")
        samples = [first]
        while samples[-1].time_boot_ms - first.time_boot_ms < duration_s * 1000:
            if setpoint is not None:
                setpoint()
            samples.append(self.recv("LOCAL_POSITION_NED"))
        return samples

    def take_off(self, alt_m: float = 10.0) -> object:
        """GUIDED, arm (retried while the vehicle refuses), NAV_TAKEOFF, climb to ``alt_m``."""
        self.telemetry()
        self.set_mode("GUIDED")
        deadline = time.monotonic() + self.wall(20)
        while (ack := self.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result != ml.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, f"arming refused: {self.texts[-3:]}"
            self.recv("HEARTBEAT")
        assert ack.result == ml.MAV_RESULT_ACCEPTED
        ack = self.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        assert ack.result == ml.MAV_RESULT_ACCEPTED, (ack, self.texts[-3:])
        return self.recv("LOCAL_POSITION_NED", 40, cond=lambda m: m.z < -(alt_m - 0.5))

    def land(self, timeout_s: float = 60.0):
        """LAND, then wait for the disarm; returns the last LOCAL_POSITION_NED."""
        self.set_mode("LAND")
        self.recv("HEARTBEAT", timeout_s,
                  cond=lambda m: not m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
        return self.recv("LOCAL_POSITION_NED")

    def reset(self) -> None:
        """Leave the vehicle as it booted: disarmed on the ground in STABILIZE (where MAVSDK,
        which cannot select GUIDED, can arm it), its streams off."""
        with contextlib.suppress(AssertionError):
            self.recv("HEARTBEAT", 3)
            if self.armed:
                self.land()
        if self.armed:
            self.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        with contextlib.suppress(AssertionError):
            self.set_mode("STABILIZE")
        for mid in self.intervals:
            with contextlib.suppress(AssertionError):
                self.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, mid, -1)
        self.mav.request_data_stream_send(self.sysid, 1, ml.MAV_DATA_STREAM_ALL, 0, 0)

    def close(self) -> None:
        self.conn.close()


_OBSERVED: list[str] = []


def pytest_terminal_summary(terminalreporter):
    if _OBSERVED:
        terminalreporter.section("sitl tier: observed values")
        for line in _OBSERVED:
            terminalreporter.write_line(line)


@pytest.fixture
def observe(request, backend):
    """``observe(what=value, ...)``: a line of the run's summary, whichever way the test ends."""
    def note(**values):
        text = ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())
        _OBSERVED.append(f"{backend.name:5s} {request.node.originalname}: {text}")
    return note


@pytest.fixture
def vehicle(backend):
    """A pymavlink client of the backend; the vehicle is reset to its boot state after the test."""
    v = Vehicle(backend)
    try:
        yield v
    finally:
        v.reset()
        v.close()


@pytest.fixture
def reset_after(backend):
    """For a test with another client (MAVSDK): reset the vehicle with pymavlink afterwards."""
    yield
    v = Vehicle(backend)
    try:
        v.reset()
    finally:
        v.close()


def boot_fleet(m, sitl_binary, work, stack, priority="above-agents"):
    """One SITL per agent of mission ``m`` (ArduCopter or PX4 as its profile says), homes from
    its ``x0``, on leased instance numbers (released with ``stack``); started, not yet
    armable (each ArduCopter boots at :data:`FLEET_BOOT_SPEEDUP`, back at 1 once armable);
    ``priority`` as ``gfmav sitl``'s. ``fleet.system_ids``: the agents whose
    vehicle's system id is not the mission's (PX4's is its leased instance + 1)."""
    from gfmav.sitl import SitlFleet, find_defaults, plan_fleet

    instances, ids = [], {}
    for p in plan_fleet(m, work):
        if p.autopilot == "px4":
            i = stack.enter_context(lease_px4_instance())
            p = dataclasses.replace(p, instance=i, serial0_port=14540 + i, system_id=i + 1)
            ids[p.agent_id] = p.system_id
        else:
            # the leased instance number and port; the system id as the mission expects it
            i, port = stack.enter_context(lease_instance())
            p = dataclasses.replace(p, instance=i, serial0_port=port)
        instances.append(p)
    fleet = stack.enter_context(SitlFleet(
        instances, binary=sitl_binary, defaults=find_defaults(sitl_binary), detach=False,
        priority=priority, px4=find_px4() if ids else None, boot_speedup=FLEET_BOOT_SPEEDUP))
    fleet.system_ids = ids
    return fleet


SLOTS_ON_SITL = bool(os.environ.get("GFMAV_SITL_SLOTS"))
"""``GFMAV_SITL_SLOTS=1``: the tier also flies head-on with law (21) alone and altitude slots
(``test_sitl_crossing.py``). Off in ``make test`` (a CI run's time: docs/development.md)."""


@pytest.fixture
def flight_fleet(sitl_binary, tmp_path):
    """``flight_fleet(name)``: ``(mission, fleet)`` of one flight, booted for this test alone
    and armable: the crossing cases of ``sitl_quad`` (``headon``, ``line``; ``headon_slots``:
    head-on with law (21) alone and altitude slots) and the mixed ArduCopter + PX4 pair
    (``mixed``). Its ArduCopters boot at :data:`FLEET_BOOT_SPEEDUP` (8 s instead of 42 s
    here); an idle instance takes 6 % of a CPU, so no fleet waits beside another's flight."""
    from tests.crossing import mission_with_starts, starts

    with contextlib.ExitStack() as stack:
        def boot(name: str):
            if name == "mixed":
                if not _px4_available():
                    pytest.skip("no PX4 SITL")
                m = load_mission(HERE / "sitl_mixed.toml")
            else:
                quad = ROOT / "mission" / "sitl_quad.toml"
                m0 = load_mission(quad)
                case, _, slots = name.partition("_")
                m = load_mission(mission_with_starts(
                    quad, m0, starts(m0, case), tmp_path / f"sitl_quad_{name}.toml",
                    barrier="none" if slots else None, vertical="slots" if slots else None))
            fleet = boot_fleet(m, sitl_binary, tmp_path / name, stack)
            fleet.wait_armable(150.0)
            return m, fleet

        yield boot


def _px4_available() -> bool:
    try:
        find_px4()
    except GfmavError:
        return False
    return True
