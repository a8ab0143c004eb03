"""Shared fixtures: the default mission, its design, and helpers for edited copies of it."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MISSION = ROOT / "mission" / "atmospheric_monitoring.toml"


@pytest.fixture(scope="session")
def mission():
    from gfmav.mission import load_mission

    return load_mission()


@pytest.fixture(scope="session")
def paper_design(mission):
    from gfmav.core.design import design

    return design(mission.problem())


@pytest.fixture
def mission_copy(tmp_path):
    """Write an edited copy of the default mission (and its vehicles) into a temp folder.

    ``mission_copy(replace={old: new}, append=text, vehicles={name: toml})`` returns the path.
    """

    def make(replace: dict[str, str] | None = None, append: str = "",
             vehicles: dict[str, str] | None = None) -> Path:
        text = DEFAULT_MISSION.read_text()
        for old, new in (replace or {}).items():
            assert old in text, f"test edit target not in the default mission: {old!r}"
            text = text.replace(old, new, 1)
        (tmp_path / "vehicles").mkdir(exist_ok=True)
        for p in (ROOT / "vehicles").glob("*.toml"):
            shutil.copy(p, tmp_path / "vehicles" / p.name)
        for name, body in (vehicles or {}).items():
            (tmp_path / "vehicles" / f"{name}.toml").write_text(body)
        path = tmp_path / "mission.toml"
        path.write_text(text + append)
        return path

    return make



def _worker_port_range() -> None:
    """On the suite's workers, each draws its Zenoh ports (``free_port``) from a range of its
    own: a port is checked free and bound seconds later, and two flights running at once
    on the two workers could otherwise be given the same one."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if not worker.startswith("gw") or count < 2 or "GFMAV_TCP_PORTS" in os.environ:
        return
    from gfmav.runtime.supervisor import _ephemeral_low

    low, high = 20000, _ephemeral_low()
    k, width = int(worker[2:]), (high - low) // count
    os.environ["GFMAV_TCP_PORTS"] = f"{low + k * width}-{low + (k + 1) * width - 1}"


_worker_port_range()

# ``make test`` runs the suite on two workers (pytest-xdist, ``--dist loadgroup``), each test
# in one of two groups, one group per worker:
#
# * ``realtime``: whatever a busy machine can fail, because it is timed against a real
#   clock: closed loops on the wall clock (agents against stubs, and the real ArduCopter
#   missions), SITL and stub tests with real clients (MAVSDK's failsafe 1 s after the last
#   setpoint, stream rates, processes started within seconds), the bus and the monitor. They
#   run one after the other at normal priority, and agents raise theirs (SCHED_RR as root).
# * ``yielding``: what waits for whoever is slow, and so only takes longer on a busy machine:
#   computation, and closed loops in lockstep on the stubs' clock (which waits for every
#   agent's setpoint). Its lockstep runs come first, at normal priority (their agents still
#   judge their vehicles' silence in real time: starved, they report them lost); then its
#   computation at nice 10, so that it takes only the CPU the other one leaves. Its agents
#   keep the worker's priority (``GFMAV_PRIORITY=normal``).
#
# Run on one worker (``pytest`` without ``-n``), nothing changes priority.
YIELDING = ("tests/core/", "tests/test_sim.py", "tests/test_sim_speed_paths.py",
            "tests/test_plots.py", "tests/test_record.py", "tests/test_report.py",
            "tests/test_fuzz_files.py", "tests/test_bad_input.py", "tests/test_lint.py",
            "tests/test_packaging.py", "tests/test_crossing_twin.py",
            "tests/runtime/test_crossing_stub.py", "tests/runtime/test_fault_matrix.py",
            "tests/runtime/test_sitl_mission_stub.py",
            "tests/runtime/test_forgery.py", "tests/runtime/test_secure_run.py",
            "tests/runtime/test_merge.py", "tests/runtime/test_window_min.py",
            "tests/runtime/test_follow.py", "tests/runtime/test_peers.py",
            "tests/runtime/test_preflight.py", "tests/runtime/test_override.py")
YIELDING_PARAMS = {"tests/runtime/test_live.py": ("[vehicle]", "[hosted]"),
                   "tests/runtime/test_faults.py": ("[vehicle]",)}
YIELDING_NICE = 10
FIRST_LOCKSTEP = ("tests/runtime/test_fault_matrix.py", "tests/runtime/test_secure_run.py",
                  "tests/runtime/test_sitl_mission_stub.py")
LAST_LOCKSTEP = ("tests/runtime/test_crossing_stub.py",)
"""After the other lockstep runs: ahead of them it pushed them into the other worker's SITL
fleets (a CI-like run: the hosted lockstep run 0.0186 of eta's scale from its twin, 0.0000
alone)."""


def _group(item) -> str:
    path = Path(str(item.fspath)).resolve().relative_to(ROOT).as_posix()
    if path.startswith(YIELDING):
        return "yielding"
    if any(p in item.name for p in YIELDING_PARAMS.get(path, ())):
        return "yielding"
    return "realtime"


def _rank(item) -> int:
    """When an item runs on its group's worker: the yielding group's lockstep runs while the
    real-time group runs its light tests (stub, bus, monitor, identification), and the
    real-time group's heavy ones while the yielding group computes: the SITL client tests
    (ArduCopter instances), the closed loops on the wall clock (agents at SCHED_RR), then
    the ArduCopter missions (a dozen SITL instances and their agents). A niced lockstep
    run next to any of them starves: its stub's samples reach the agents more than 0.5 s
    late, and they rightly report their vehicles lost (a run in which they met the SITL
    client tests and the wall-clock loops: the fault matrix's leader L2 had its takeoff
    refused as disarmed, the TLS run had 14 degraded ticks, the ArduCopter mission on stubs
    ended 17x farther from its slots than its twin)."""
    path = Path(str(item.fspath)).resolve().relative_to(ROOT).as_posix()
    if _group(item) == "yielding":
        # the runs that lose most to a busy machine first, while the other worker is lightest
        if path.startswith(FIRST_LOCKSTEP):
            return 0
        if path.startswith(LAST_LOCKSTEP):
            return 2
        return 1 if path.startswith("tests/runtime/") else 3
    # one session fixture boots their fleets together, flown one after the other: the mixed
    # pair first (an idle PX4 SITL takes a quarter of a CPU)
    if path.startswith("tests/sitl/test_sitl_mixed.py"):
        return 4
    if path.startswith("tests/sitl/test_sitl_crossing.py"):
        return 5
    if path.startswith("tests/sitl/test_sitl_mission.py"):
        return 6
    if path.startswith("tests/runtime/"):
        return 3
    return 2 if path.startswith("tests/sitl/") else 0


FULL = bool(os.environ.get("GFMAV_FULL"))
"""``make test-full`` (``GFMAV_FULL=1``) also runs the tests marked ``full``: a second variant
of a behaviour ``make test`` checks once (the lockstep twin of a free-running fault test, the
attitude twin of a stub mission, the crossing twins' random starts past the third). ``make
test`` leaves them out to stay within its CI time (docs/development.md)."""


def pytest_collection_modifyitems(config, items):
    skip_full = pytest.mark.skip(reason="a second variant: make test-full (GFMAV_FULL=1)")
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
        if not FULL and item.get_closest_marker("full") is not None:
            item.add_marker(skip_full)
    items.sort(key=_rank)  # stable: each file keeps its order


@pytest.fixture(autouse=True)
def _yield_the_machine(request):
    """On a worker of ``-n 2``, the yielding group's worker gives way (see above)."""
    import os

    if os.environ.get("PYTEST_XDIST_WORKER") and _group(request.node) == "yielding":
        # its lockstep runs come first, next to the other worker's light tests and its SITL
        # client tests, at normal priority: niced there, their stub's samples reached the
        # agents more than 0.5 s late in 2 of 3 runs (they rightly reported their vehicles
        # lost); its computation comes later, niced, next to the other worker's closed loops
        want = 0 if _rank(request.node) < 2 else YIELDING_NICE
        if os.nice(0) != want:
            try:
                os.nice(want - os.nice(0))
            except PermissionError:
                pass  # lowering a nice value takes privilege: the run stays niced
        os.environ["GFMAV_PRIORITY"] = "normal"
    yield


_CPU_LOG = os.environ.get("GFMAV_TEST_CPU")
"""``GFMAV_TEST_CPU=FILE``: each test's CPU seconds (this process and the children it waited
for: agents, stub processes, SITL) and wall seconds are appended to FILE, one line a test:
where a suite's machine time goes (``docs/development.md``)."""


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not _CPU_LOG:
        yield
        return
    import resource
    import time

    def cpu() -> float:
        s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime

    c0, w0 = cpu(), time.monotonic()
    yield
    with open(_CPU_LOG, "a") as f:
        f.write(f"{cpu() - c0:.2f} {time.monotonic() - w0:.2f} "
                f"{os.environ.get('PYTEST_XDIST_WORKER', '-')} {item.nodeid}\n")
