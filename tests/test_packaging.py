"""The default mission is embedded: it loads from any directory, also from an installed wheel."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_design_runs_from_any_directory(tmp_path):
    out = subprocess.run([sys.executable, "-m", "gfmav", "design", "--json"], cwd=tmp_path,
                         capture_output=True, text=True, check=True)
    assert json.loads(out.stdout)["mu"] == pytest.approx(2.6825, abs=1e-4)


@pytest.mark.timeout(180)
def test_a_non_editable_wheel_carries_the_default_mission(tmp_path):
    pytest.importorskip("hatchling")
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(wheels), str(ROOT)], check=True, capture_output=True)
    (wheel,) = wheels.glob("gfmav-*.whl")
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True, capture_output=True)
    code = ("import gfmav, json; from gfmav.mission import load_mission; "
            "m = load_mission(); print(json.dumps([gfmav.__file__, m.path, "
            "[a.vehicle.path for a in m.agents]]))")
    env = dict(os.environ, PYTHONPATH=str(target))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                         capture_output=True, text=True, check=True)
    module, mission, vehicles = json.loads(out.stdout)
    assert module.startswith(str(target))
    assert mission.startswith(str(target)) and all(v.startswith(str(target)) for v in vehicles)
