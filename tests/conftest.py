"""Shared fixtures: the default mission, its design, and helpers for edited copies of it."""

from __future__ import annotations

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


# ``make test`` runs the suite on two workers (pytest-xdist, ``--dist loadgroup``). The
# closed-loop runs (agents flying stub vehicles on the wall or a lockstep clock, and the
# real ArduCopter missions) are one group, run one after the other on one worker, so that
# none of them shares the machine with another; the tests of the session's shared SITL
# instance are another (each worker would otherwise boot one). The rest fill the other
# worker.
CLOSED_LOOP = ("tests/runtime/", "tests/sitl/test_sitl_mission.py", "tests/test_identify.py",
               # the stub against real clients on its real-time clock (MAVSDK's failsafe 1 s
               # after the last setpoint, a lockstep clock free-running with real time, stub
               # processes started within seconds): next to a closed-loop run each of these
               # failed once
               "tests/stub/")


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = Path(str(item.fspath)).resolve().relative_to(ROOT).as_posix()
        if path.startswith(CLOSED_LOOP):
            item.add_marker(pytest.mark.xdist_group("closed_loop"))
        elif "sitl_fleet" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("sitl"))
