"""Secure by default: ``gfmav run`` and ``gfmav demo`` fly the mutual-TLS bus unless told
``--insecure``. ``gfmav run`` finds ``gfmav keys`` output beside the mission, the demo makes
throw-away keys in its run folder, and without keys ``gfmav run`` says in one line how to
make them. (A secure flight: ``test_secure_run.py``.)"""

from __future__ import annotations

import argparse
import datetime as dt
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gfmav.bus.security import load_keys
from gfmav.errors import GfmavError
from gfmav.mission import load_mission
from gfmav.runtime.cli import INSECURE_WARNING, bus_keys

ROOT = Path(__file__).resolve().parents[2]


def _copy_mission(tmp_path: Path) -> Path:
    shutil.copytree(ROOT / "vehicles", tmp_path / "vehicles")
    path = tmp_path / "sitl_quad.toml"
    shutil.copy(ROOT / "mission" / "sitl_quad.toml", path)
    return path


def _args(mission: Path | None, **kw) -> argparse.Namespace:
    return argparse.Namespace(**{"mission": None if mission is None else str(mission),
                                 "insecure": False, "zenoh_tls": None,
                                 "zenoh_listen": "tcp/127.0.0.1:7447", **kw})


def test_gfmav_run_without_keys_refuses_in_one_line_saying_how_to_make_them(tmp_path):
    path = _copy_mission(tmp_path)
    r = subprocess.run([sys.executable, "-m", "gfmav", "run", str(path), "--t-end", "1"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(tmp_path / "sitl_quad.keys") in lines[0]
    assert f"gfmav keys {path}" in lines[0] and "--secure DIR" in lines[0] and "--insecure" in lines[0]
    assert not (tmp_path / "runs").exists()          # nothing started, nothing written


def test_keys_written_beside_the_mission_are_found_by_run(tmp_path, capsys):
    from gfmav.cli import main

    path = _copy_mission(tmp_path)
    m = load_mission(path)
    assert main(["keys", str(path)]) == 0
    beside = tmp_path / "sitl_quad.keys"
    assert set(load_keys(beside, m.name).agents) == {a.id for a in m.agents}
    assert bus_keys(_args(path), m) == str(beside)
    # --secure DIR wins over the folder beside the mission
    other = tmp_path / "other"
    assert main(["keys", str(path), "--out", str(other)]) == 0
    assert bus_keys(_args(path, zenoh_tls=str(other)), m) == str(other)
    # a folder beside the mission that is not this mission's is an error, not ignored
    shutil.rmtree(beside)
    assert main(["keys", "--out", str(beside)]) == 0       # the default mission's keys
    with pytest.raises(GfmavError, match="sitl_quad"):
        bus_keys(_args(path), m)


def test_the_demo_makes_throw_away_keys_in_its_run_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = load_mission(None)
    out = tmp_path / "run"
    out.mkdir()
    folder = bus_keys(_args(None), m, out=out)
    assert folder == str(out / "keys")
    keys = load_keys(folder, m.name)
    assert set(keys.agents) == {a.id for a in m.agents}
    # valid for a day: a demo's keys are not meant to outlive it
    now = dt.datetime.now(dt.UTC)
    for a in m.agents:
        left = (keys.identity(a.id).not_after - now).total_seconds()
        assert 86400 - 120 < left <= 86400 + 60, (a.id, left)


def test_insecure_warns_in_one_line_and_contradicting_flags_are_refused(tmp_path, capsys):
    m = load_mission(None)
    assert bus_keys(_args(None, insecure=True), m, out=tmp_path) is None
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [INSECURE_WARNING.format(listen="tcp/127.0.0.1:7447")]
    assert "forged" in err[0] and "tcp/127.0.0.1:7447" in err[0]
    assert not (tmp_path / "keys").exists()
    with pytest.raises(GfmavError, match="contradict"):
        bus_keys(_args(None, insecure=True, zenoh_tls=str(tmp_path)), m)
