"""The pure stub vehicle in simulated time: dynamics, tracker, flavour rules, bad values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.codec import param_to_wire, position_target_type_mask, quaternion_from_tilt
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.mavlink.modes import ARDUCOPTER, PX4_MULTIROTOR
from sim_stub.flavours import ArduCopterFlavour
from sim_stub.vehicle import StubVehicle

pytestmark = pytest.mark.timeout(60)

VEL = position_target_type_mask(vel_ne=True, vel_d=True)
ACC = position_target_type_mask(acc_ne=True)
POS = position_target_type_mask(pos_ne=True, pos_d=True)


def cmd(command, *p, target=1):
    return ml.MAVLink_command_long_message(target, 1, command, 0, *(list(p) + [0.0] * (7 - len(p))))


def setpoint(mask, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), frame=ml.MAV_FRAME_LOCAL_NED,
             target=1):
    return ml.MAVLink_set_position_target_local_ned_message(
        0, target, 1, frame, mask, *map(float, pos), *map(float, vel), *map(float, acc), 0.0, 0.0)


def attitude_target(q, type_mask=0):
    return ml.MAVLink_set_attitude_target_message(0, 1, 1, type_mask, q, 0, 0, 0, 0.5)


def set_mode(table, name):
    return cmd(ml.MAV_CMD_DO_SET_MODE, *table.command_params(name))


def acks(out, command):
    return [m.result for m in out if m.get_type() == "COMMAND_ACK" and m.command == command]


def texts(msgs):
    return [m.text for m in msgs if m.get_type() == "STATUSTEXT"]


def stream(f, msg, seconds, rate_hz=20.0):
    """Send ``msg`` at ``rate_hz`` while simulated time runs ``seconds``."""
    for _ in range(int(round(seconds * rate_hz))):
        f.send(msg)
        f.vehicle.advance(1.0 / rate_hz)
        f.drain()


def px4_airborne(f, alt=None):
    """Arm, take off (MIS_TAKEOFF_ALT) and wait until holding."""
    v = f.vehicle
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)), 22) == [0]
    v.advance(8.0)
    f.drain()
    assert v.mode == "AUTO.LOITER" and v.in_air


def enter_offboard(f, msg):
    stream(f, msg, 1.2)
    assert acks(f.send(set_mode(PX4_MULTIROTOR, "OFFBOARD")), 176) == [0]


@pytest.mark.parametrize("name,field", [("multirotor_velocity", "vel"),
                                        ("paper_follower_a", "acc"),
                                        ("paper_follower_b", "acc")])
def test_input_setpoint_is_integrated_exactly_as_x_dot_equals_ax_plus_bu(profile, feeder,
                                                                          name, field):
    prof = profile(name)
    v = StubVehicle(prof, x0=[1.0, 0.0, -2.0, 0.0])
    f = feeder(v)
    px4_airborne(f)
    mask = VEL if field == "vel" else ACC
    first = {"vel": (0.5, 0.2, 0.0), "acc": (0.5, 0.2, 0.0)}[field]
    enter_offboard(f, setpoint(mask, **{field: first}))
    x_start, t_start = v.x.copy(), v.t
    # piecewise-constant u, changed every 0.05 s (on physics-step boundaries)
    times = np.arange(0, 4.0, 0.05)
    us = np.stack([1.5 * np.sin(0.8 * times), np.cos(1.3 * times)], axis=1)
    for u in us:
        f.send(setpoint(mask, **{field: (u[0], u[1], 0.0)}))
        v.advance(0.05)
    A, B = prof.model.A, prof.model.B

    def rhs(t, x):
        k = min(int((t - t_start) / 0.05 + 1e-9), len(us) - 1)
        return A @ x + B @ us[k]

    x_ref = x_start
    for k in range(len(us)):   # integrate piece by piece: the input jumps between pieces
        sol = solve_ivp(rhs, (t_start + 0.05 * k, t_start + 0.05 * (k + 1)), x_ref,
                        rtol=1e-11, atol=1e-12)
        x_ref = sol.y[:, -1]
    np.testing.assert_allclose(v.x, x_ref, atol=1e-7)
    assert v.counters.setpoints_clamped == 0


def test_attitude_input_is_minus_pitch_and_roll(profile, feeder):
    prof = profile("multirotor_attitude")
    v = StubVehicle(prof)
    f = feeder(v)
    px4_airborne(f)
    tilt = (0.1, -0.05)
    att = attitude_target(quaternion_from_tilt(*tilt))
    enter_offboard(f, att)
    x0 = v.x.copy()
    stream(f, att, 2.0, rate_hz=50)
    Ad_x = solve_ivp(lambda t, x: prof.model.A @ x + prof.model.B @ np.array(tilt),
                     (0, 2.0), x0, rtol=1e-11, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(v.x, Ad_x, atol=1e-6)
    assert v.x[1] > 0 and v.x[3] < 0        # north velocity up, east velocity down


@pytest.mark.parametrize("name", ["multirotor_velocity", "multirotor_attitude",
                                  "paper_follower_a", "paper_follower_b", "rover_velocity"])
def test_position_setpoints_fly_every_profile_to_the_point(profile, feeder, name):
    prof = profile(name)
    v = StubVehicle(prof, x0=np.zeros(prof.model.n))
    f = feeder(v)
    target = (12.0, -6.0, -5.0)
    if prof.autopilot == "ardupilot":
        assert acks(f.send(set_mode(v.flavour.modes, "GUIDED")), 176) == [0]
        assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
        stream(f, setpoint(POS, pos=target), 25.0, rate_hz=5)
    else:
        px4_airborne(f)
        enter_offboard(f, setpoint(POS, pos=target))
        stream(f, setpoint(POS, pos=target), 25.0, rate_hz=5)
    np.testing.assert_allclose(v.local_position_ne_m, target[:2], atol=0.1)
    assert np.linalg.norm(v.velocity_ne_m_s) < 0.05
    if prof.frame == "multirotor":
        assert v.alt_m == pytest.approx(5.0, abs=0.05)


def test_px4_refuses_offboard_without_a_recent_setpoint_then_accepts(profile, feeder):
    """PX4 (commander offboardCheck.cpp) needs one setpoint within COM_OF_LOSS_T, no stream."""
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    px4_airborne(f)
    out = f.send(set_mode(PX4_MULTIROTOR, "OFFBOARD"))
    assert acks(out, 176) == [ml.MAV_RESULT_DENIED] and texts(out)
    f.send(setpoint(VEL))
    v.advance(1.0)                                    # COM_OF_LOSS_T = 1 s: too old now
    assert acks(f.send(set_mode(PX4_MULTIROTOR, "OFFBOARD")), 176) == [ml.MAV_RESULT_DENIED]
    f.send(setpoint(VEL))
    v.advance(0.9)
    assert acks(f.send(set_mode(PX4_MULTIROTOR, "OFFBOARD")), 176) == [0]
    assert v.mode == "OFFBOARD"


def test_px4_offboard_loss_falls_back_to_hold_after_com_of_loss_t(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    px4_airborne(f)
    enter_offboard(f, setpoint(VEL, vel=(2.0, 0, 0)))
    stream(f, setpoint(VEL, vel=(2.0, 0, 0)), 1.0)
    v.advance(0.9)
    assert v.mode == "OFFBOARD"
    v.advance(0.3)
    out = f.drain()
    assert v.mode == "AUTO.LOITER" and v.counters.failsafes == 1
    assert any("offboard lost" in t for t in texts(out))
    v.advance(1.0)
    hb = [m for m in f.drain() if m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == PX4_MULTIROTOR.custom_mode("AUTO.LOITER")
    v.advance(6.0)
    assert np.linalg.norm(v.velocity_ne_m_s) < 0.05        # stopped and holding


def test_px4_com_of_loss_t_and_action_are_parameters(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    wire = ml.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 2.5, ml.MAV_PARAM_TYPE_REAL32)
    out = f.send(wire)
    assert [m.param_value for m in out if m.get_type() == "PARAM_VALUE"] == [2.5]
    land = param_to_wire(4, ml.MAV_PARAM_TYPE_INT32, bytewise=True)
    f.send(ml.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", land, ml.MAV_PARAM_TYPE_INT32))
    assert v.param("COM_OBL_RC_ACT") == 4
    px4_airborne(f)
    enter_offboard(f, setpoint(VEL))
    v.advance(2.4)
    assert v.mode == "OFFBOARD"
    v.advance(0.3)
    assert v.mode == "AUTO.LAND"


def test_ardupilot_guided_timeout_stops_and_stays_guided(profile, feeder):
    prof = profile("multirotor_velocity")
    v = StubVehicle(prof, flavour=ArduCopterFlavour("multirotor"))
    f = feeder(v)
    v.advance(3.0)
    assert {m.get_type() for m in f.drain()} == {"HEARTBEAT"}
    hb = [m for m in f.sent if m.get_type() == "HEARTBEAT"][-1]
    assert hb.autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0  # STABILIZE
    stream(f, setpoint(VEL, vel=(1, 0, 0)), 0.5)
    assert v.counters.setpoints_ignored == 10            # not in GUIDED: dropped
    assert acks(f.send(set_mode(ARDUCOPTER, "GUIDED")), 176) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)), 22) == [2]
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
    assert acks(f.send(cmd(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)), 22) == [0]
    v.advance(8.0)
    assert v.alt_m == pytest.approx(4.0, abs=0.05) and v.mode == "GUIDED"
    stream(f, setpoint(VEL, vel=(1.5, 0, 0)), 2.0)
    assert v.velocity_ne_m_s[0] > 1.4
    v.advance(2.9)
    assert v.velocity_ne_m_s[0] > 1.4                    # GUID_TIMEOUT is 3 s
    v.advance(3.0)
    assert v.mode == "GUIDED" and v.counters.failsafes == 1
    assert np.linalg.norm(v.velocity_ne_m_s) < 0.1
    assert any("timeout" in t for t in texts(f.drain()))


def test_ardupilot_copter_disarms_itself_when_not_taken_off(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"), flavour=ArduCopterFlavour("multirotor"))
    f = feeder(v)
    f.send(set_mode(ARDUCOPTER, "GUIDED"))
    f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    v.advance(9.9)
    assert v.armed
    v.advance(0.2)
    assert not v.armed
    assert acks(f.send(set_mode(ARDUCOPTER, "LAND")), 176) == [0]
    out = f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert acks(out, 400) == [ml.MAV_RESULT_DENIED] and any("PreArm" in t for t in texts(out))


def test_boot_delay_refuses_arming_with_the_reason(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"), boot_delay_s=2.0)
    f = feeder(v)
    v.advance(1.0)
    out = f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert acks(out, 400) == [ml.MAV_RESULT_DENIED]
    assert any("not ready" in t for t in texts(out))
    hb = [m for m in f.sent if m.get_type() == "HEARTBEAT"][-1]
    assert hb.system_status == ml.MAV_STATE_BOOT
    v.advance(1.1)
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)), 400) == [0]
    forced = StubVehicle(profile("multirotor_velocity"), boot_delay_s=5.0)
    assert acks(feeder(forced).send(cmd(400, 1, 21196)), 400) == [0]


def test_out_of_limit_setpoints_are_clamped_counted_and_reported_rate_limited(profile, feeder):
    prof = profile("multirotor_velocity")
    v = StubVehicle(prof)
    f = feeder(v)
    px4_airborne(f)
    fast = setpoint(VEL, vel=(30.0, 40.0, -20.0))
    enter_offboard(f, fast)
    stream(f, fast, 5.0)
    assert np.linalg.norm(v.u) == pytest.approx(prof.limits.speed_m_s)
    assert v.alt_rate_m_s <= prof.limits.climb_m_s + 1e-9
    assert v.counters.setpoints_clamped >= 120
    reports = [t for t in texts(f.sent) if "clamped" in t]
    assert 2 <= len(reports) <= 5                        # at most one every 2 s


def test_non_finite_setpoints_are_refused_and_leave_the_state_alone(profile, feeder):
    v = StubVehicle(profile("paper_follower_a"))
    f = feeder(v)
    px4_airborne(f)
    enter_offboard(f, setpoint(ACC, acc=(0.5, 0, 0)))
    good = v.target
    for bad in (setpoint(ACC, acc=(math.nan, 0, 0)), setpoint(ACC, acc=(0, math.inf, 0)),
                setpoint(POS, pos=(-math.inf, 0, -3)),
                attitude_target([math.nan, 0, 0, 0]), attitude_target([0, 0, 0, 0]),
                setpoint(ACC, acc=(1, 1, 0), frame=ml.MAV_FRAME_BODY_NED)):
        f.send(bad)
    assert v.target is good
    assert v.counters.setpoints_rejected == 6
    v.advance(0.5)                    # refused setpoints do not keep OFFBOARD alive
    assert np.all(np.isfinite(v.x)) and v.mode == "OFFBOARD"
    v.advance(0.6)
    assert v.mode == "AUTO.LOITER"


def test_every_command_gets_an_ack_and_bad_modes_are_refused(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    assert acks(f.send(cmd(31337)), 31337) == [ml.MAV_RESULT_UNSUPPORTED]
    for p in ((1, 99, 0), (1, 4, 77), (0, 6, 0), (1, math.nan, 0), (1, 1e12, 0), (1, -3, 0),
              (1, 2, 0)):                                 # ALTCTL exists but is not simulated
        assert acks(f.send(cmd(ml.MAV_CMD_DO_SET_MODE, *p)), 176) == [ml.MAV_RESULT_DENIED]
    assert acks(f.send(cmd(400, 7)), 400) == [ml.MAV_RESULT_DENIED]
    assert acks(f.send(cmd(ml.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)), 511) == [ml.MAV_RESULT_FAILED]
    assert acks(f.send(cmd(ml.MAV_CMD_REQUEST_MESSAGE, math.inf)), 512) == [2]
    assert v.mode == "POSCTL"
    assert f.send(cmd(400, 1, target=7)) == []           # another system's command: silence
    assert v.counters.rx_other_target == 1


def test_local_position_is_relative_to_home_and_global_is_absolute(profile, feeder):
    origin = GeoPoint(47.0, 8.0, 400.0)
    v = StubVehicle(profile("multirotor_velocity"), origin=origin, x0=[30.0, 0, -40.0, 0],
                    telemetry_rate_hz=10)
    f = feeder(v)
    v.advance(0.2)
    out = f.drain()
    lp = [m for m in out if m.get_type() == "LOCAL_POSITION_NED"][-1]
    gp = [m for m in out if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    assert (lp.x, lp.y) == (0.0, 0.0)
    n, e, d = LocalTangentPlane(origin).to_ned(gp.lat / 1e7, gp.lon / 1e7, gp.alt / 1000)
    assert (n, e) == (pytest.approx(30.0, abs=0.02), pytest.approx(-40.0, abs=0.02))
    assert gp.relative_alt == 0 and d == pytest.approx(0.0, abs=1e-3)
    out = f.send(cmd(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION))
    home = [m for m in out if m.get_type() == "HOME_POSITION"][0]
    assert (home.latitude, home.longitude) == (gp.lat, gp.lon)


def test_land_descends_and_px4_disarms_after_touchdown(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    px4_airborne(f)
    assert acks(f.send(cmd(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0)), 400) == [2]  # flying
    assert acks(f.send(cmd(ml.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan)), 21) == [0]
    v.advance(1.0)
    states = [m.landed_state for m in f.drain() if m.get_type() == "EXTENDED_SYS_STATE"]
    assert states[-1] == ml.MAV_LANDED_STATE_LANDING
    v.advance(2.5 / 0.7)
    assert not v.in_air and v.armed
    v.advance(2.1)
    assert not v.armed


def test_parameter_protocol_lists_reads_and_refuses(profile, feeder):
    v = StubVehicle(profile("multirotor_velocity"))
    f = feeder(v)
    out = f.send(ml.MAVLink_param_request_list_message(1, 1))
    values = [m for m in out if m.get_type() == "PARAM_VALUE"]
    assert [m.param_index for m in values] == list(range(len(values)))
    assert {m.param_id for m in values} >= {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT"}
    out = f.send(ml.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert [m.param_value for m in out] == [2.5]
    out = f.send(ml.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", math.nan, 9))
    assert [m.param_value for m in out if m.get_type() == "PARAM_VALUE"] == [1.0]
    f.send(ml.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 1e9, 9))
    f.send(ml.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
    assert v.param("COM_OF_LOSS_T") == 1.0 and v.counters.rx_invalid == 3


def test_a_setpoint_takes_effect_at_its_arrival_not_at_the_next_physics_step(profile, feeder):
    prof = profile("paper_follower_a")
    v = StubVehicle(prof, x0=[1.0, 0.0, -2.0, 0.0])
    f = feeder(v)
    px4_airborne(f)
    enter_offboard(f, setpoint(ACC, acc=(0.0, 0.0, 0.0)))
    x_start, t_start = v.x.copy(), v.t
    # switch the input 3.7 ms into a 10 ms physics step, and again 6.1 ms into the next one
    switches = [(t_start + 0.0037, np.array([2.0, -1.0])), (t_start + 0.0161, np.array([-0.5, 3.0]))]
    for t, u in switches:
        v.sync_to(t)
        f.send(setpoint(ACC, acc=(u[0], u[1], 0.0)))
    v.advance_to(t_start + 0.05)
    A, B = prof.model.A, prof.model.B
    edges = [t_start, switches[0][0], switches[1][0], t_start + 0.05]
    inputs = [np.zeros(2), switches[0][1], switches[1][1]]
    x_ref = x_start
    for (a, b), u in zip(zip(edges[:-1], edges[1:], strict=True), inputs, strict=True):
        x_ref = solve_ivp(lambda t, x, u=u: A @ x + B @ u, (a, b), x_ref,
                          rtol=1e-12, atol=1e-13).y[:, -1]
    np.testing.assert_allclose(v.x, x_ref, atol=1e-9)
