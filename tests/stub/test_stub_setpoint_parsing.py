"""Setpoints are read as each autopilot reads them: ArduCopter by whole groups of three axes
(ArduCopter/GCS_MAVLink_Copter.cpp), PX4 axis by axis; what the runtime sends is taken by
both, and what ArduCopter ignores is held by the stub too."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gfmav.mavlink.codec import (
    PositionTarget,
    copter_guided_target,
    position_target_fields,
    position_target_type_mask,
    rover_guided_target,
)
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.modes import ARDUCOPTER, PX4_MULTIROTOR
from sim_stub.flavours import ArduCopterFlavour, Px4Flavour
from sim_stub.vehicle import StubVehicle
from tests.stub.test_stub_vehicle import acks, cmd, px4_airborne, set_mode, setpoint, stream, texts

pytestmark = pytest.mark.timeout(60)


def _fields(mask: int) -> PositionTarget:
    return position_target_fields(setpoint(mask, pos=(1, 2, -3), vel=(0.5, 0.25, 0), acc=(0.1, 0, 0)))


@pytest.mark.parametrize("mask,submode", [
    (2531, None),          # vx, vy with position z: the mask of the first SITL run
    (2363, None),          # ax, ay with position z
    (2503, "velaccel"),    # vx, vy, vz (yaw used)
    (3527, "velaccel"),    # vx, vy, vz, yaw and yaw rate ignored, force bit with acc ignored
    (3135, "accel"),       # ax, ay, az
    (3576, "pos"),         # x, y, z
    (3520, "posvelaccel"),  # x, y, z and vx, vy, vz
    (3072, "posvelaccel"),  # everything but yaw
    (3128, None),          # position with acceleration and no velocity
    (3583, None),          # nothing at all
])
def test_copter_reads_position_velocity_and_acceleration_each_as_one_group(mask, submode):
    got, target = copter_guided_target(_fields(mask))
    assert got == submode
    if submode == "velaccel":
        assert target.pos_ne is None and target.vel_ne == (0.5, 0.25) and target.vel_d == 0.0


def test_copter_refuses_a_force_setpoint_and_insane_velocities():
    force = position_target_type_mask(acc_ne=True, acc_d=True) | 512
    assert copter_guided_target(_fields(force))[0] is None
    vel = position_target_type_mask(vel_ne=True, vel_d=True)
    for bad in (math.nan, 1001.0):
        pt = position_target_fields(setpoint(vel, vel=(bad, 0, 0)))
        assert copter_guided_target(pt)[0] is None


def test_rover_drops_acceleration_and_needs_a_whole_velocity_group():
    assert rover_guided_target(_fields(position_target_type_mask(acc_ne=True, acc_d=True)))[0] is None
    assert rover_guided_target(_fields(position_target_type_mask(vel_ne=True)))[0] is None
    assert rover_guided_target(_fields(position_target_type_mask(vel_ne=True, vel_d=True)))[0] == "vel"


def _copter_in_guided(profile, feeder, name="multirotor_velocity"):
    v = StubVehicle(profile(name), flavour=ArduCopterFlavour("multirotor"))
    f = feeder(v)
    assert acks(f.send(set_mode(ARDUCOPTER, "GUIDED")), 176) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0)), 22) == [0]
    v.advance(15.0)
    f.drain()
    return v, f


def test_arducopter_stub_holds_on_the_mask_arducopter_ignores(profile, feeder):
    v, f = _copter_in_guided(profile, feeder)
    start = v.position_ne_m.copy()
    bad = setpoint(2531, pos=(0, 0, -10), vel=(2, 0, 0))
    stream(f, bad, 3.0)
    assert np.linalg.norm(v.position_ne_m - start) < 0.05
    assert v.counters.setpoints_held == 60
    assert any("type_mask 2531" in t for t in texts(f.sent))
    stream(f, setpoint(2503, vel=(2, 0, 0)), 3.0)
    assert v.position_ne_m[0] - start[0] > 4.0


def test_px4_stub_takes_velocity_with_position_z_axis_by_axis(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"), flavour=Px4Flavour("multirotor"))
    f = feeder(v)
    px4_airborne(f)
    start = v.position_ne_m.copy()
    bad = setpoint(2531, pos=(0, 0, -v.alt_m), vel=(2, 0, 0))
    stream(f, bad, 1.2)
    assert acks(f.send(set_mode(PX4_MULTIROTOR, "OFFBOARD")), 176) == [0]
    stream(f, bad, 3.0)
    assert v.position_ne_m[0] - start[0] > 4.0 and v.counters.setpoints_held == 0


class _Sample:
    def __init__(self, alt, climb=0.0):
        self.alt_m, self.climb_m_s, self.pos_ne = alt, climb, np.array([3.0, -4.0])


class _Vehicle:
    """Just what Autopilot.setpoint reads of a VehicleClient."""

    def __init__(self, alt):
        from gfmav.mavlink.codec import Codec

        self.sysid = 1
        self.sample = _Sample(alt)
        self.link = type("L", (), {"mav": Codec(255, 190).mav})()

    def local_down_for(self, alt_m):
        return -alt_m

    def local_ne_for(self, pos_ne):
        return np.asarray(pos_ne) - 1.0


@pytest.mark.parametrize("kind,submode", [("velocity", "velaccel"), ("acceleration", "accel")])
def test_every_setpoint_the_runtime_sends_is_one_arducopter_takes(kind, submode):
    from gfmav.runtime.autopilot import strategy_for

    for autopilot in ("ardupilot", "px4"):
        ap = strategy_for(autopilot, "multirotor")
        v = _Vehicle(alt=9.0)
        msg = ap.setpoint(v, kind, np.array([1.5, -0.5]), 10.0)
        got, target = copter_guided_target(position_target_fields(msg))
        assert got == submode
        if kind == "velocity":
            assert target.vel_ne == (1.5, -0.5)
            assert target.vel_d == pytest.approx(-1.0)  # 1 m low: climb at the loop's bound
        else:
            assert target.acc_ne == (1.5, -0.5) and target.acc_d < 0
        hold = ap.position_setpoint(v, np.array([3.0, -4.0]), 10.0)
        got, target = copter_guided_target(position_target_fields(hold))
        assert got == "pos" and target.pos_ne == (2.0, -5.0) and target.pos_d == -10.0


def test_attitude_setpoints_use_yaw_zero_and_thrust_as_climb_rate():
    from gfmav.mavlink.codec import euler_from_quaternion
    from gfmav.runtime.autopilot import strategy_for

    ap = strategy_for("ardupilot", "multirotor")
    msg = ap.setpoint(_Vehicle(alt=10.0), "attitude", np.array([0.1, -0.05]), 10.0)
    assert msg.type_mask == 0b111 and msg.thrust == pytest.approx(0.5)
    assert euler_from_quaternion(msg.q)[2] == pytest.approx(0.0, abs=1e-9)


def test_loiter_without_rc_descends_lands_and_disarms_but_brake_holds(profile, feeder):
    v, f = _copter_in_guided(profile, feeder)
    assert acks(f.send(set_mode(ARDUCOPTER, "BRAKE")), 176) == [0]
    v.advance(10.0)
    assert v.alt_m == pytest.approx(10.0, abs=0.1) and v.armed
    assert acks(f.send(set_mode(ARDUCOPTER, "LOITER")), 176) == [0]
    v.advance(3.0)
    assert v.alt_m < 5.0
    v.advance(10.0)
    assert v.alt_m == 0.0 and not v.armed
