"""The agent notices a vehicle that does not follow its setpoints, and only then."""

from __future__ import annotations

import numpy as np

from gfmav.core.dynamics import LinearPropagator
from gfmav.runtime.follow import FollowMonitor
from gfmav.vehicle import load_vehicle
from tests.stub.conftest import ROOT


def _fly(model, follows: bool, seconds=6.0, dt=0.02):
    """A vehicle that follows the model with a slalom of commands, or one that hovers."""
    mon = FollowMonitor(model)
    prop = LinearPropagator(model.A)
    x = np.zeros(model.n)
    lines = []
    for k in range(int(seconds / dt)):
        t = k * dt
        u = 3.0 * np.array([np.sign(np.sin(1.3 * t)), np.cos(0.7 * t)])
        vel = model.output_rate(x, np.zeros(model.m)) if follows else np.zeros(2)
        line = mon.update(t, x if follows else np.zeros(model.n), vel, u)
        if line:
            lines.append((t, line))
        if follows:
            Ad, Bd = prop.zoh(model.B, dt)
            x = Ad @ x + Bd @ u
    return mon, lines


def test_a_vehicle_that_ignores_its_setpoints_is_reported_within_four_seconds():
    model = load_vehicle(ROOT / "vehicles" / "multirotor_velocity.toml").model
    mon, lines = _fly(model, follows=False)
    assert not mon.following
    assert len(lines) == 1 and lines[0][0] <= 4.0
    assert "does not follow its setpoints" in lines[0][1]


def test_a_vehicle_that_follows_its_model_is_never_reported():
    for name in ("multirotor_velocity", "multirotor_attitude", "paper_follower_a"):
        model = load_vehicle(ROOT / "vehicles" / f"{name}.toml").model
        mon, lines = _fly(model, follows=True, seconds=20.0)
        assert mon.following and lines == [], name
        assert mon.last is not None and mon.last.error_m_s < 1e-6


def test_it_reports_when_the_vehicle_follows_again():
    model = load_vehicle(ROOT / "vehicles" / "multirotor_velocity.toml").model
    mon, _ = _fly(model, follows=False)
    prop = LinearPropagator(model.A)
    x = np.zeros(model.n)
    said = []
    for k in range(300):
        t = 10.0 + k * 0.02
        u = np.array([3.0 * np.sign(np.sin(2.0 * t)), 0.0])
        said.append(mon.update(t, x, model.output_rate(x, np.zeros(2)), u))
        Ad, Bd = prop.zoh(model.B, 0.02)
        x = Ad @ x + Bd @ u
    assert mon.following and "follows its setpoints again" in [s for s in said if s][0]
