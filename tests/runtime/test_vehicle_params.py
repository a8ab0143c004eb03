"""The autopilot parameters an agent reads before the start (gfmav.runtime.vehicle_params): a
speed or tilt limit below what the profile lets the law command, or a parameter other than
the one the profile was identified at, is refused naming the parameter; the rest is printed.
Judged on parameter sets, then flown: stub vehicles answer over real MAVLink, one set to a
WP_ACC the shipped ArduCopter profile was not identified at."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from gfmav.core.design import design
from gfmav.errors import GfmavError
from gfmav.mission import load_mission
from gfmav.runtime.supervisor import free_port, free_udp_base, run_mission
from gfmav.runtime.vehicle_params import check_params
from gfmav.vehicle import load_vehicle

pytestmark = [pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[2]
ARDU_4_8 = {"WP_SPD": 10.0, "ATC_ANGLE_MAX": 30.0, "GUID_TIMEOUT": 3.0, "FS_GCS_ENABLE": 0,
            "WP_ACC": 2.5, "PSC_JERK_NE": 5.0}
"""What ArduCopter 4.8.0-dev SITL answers (../shared/sitl, read with PARAM_REQUEST_READ)."""
PX4_1_16 = {"MPC_XY_VEL_MAX": 12.0, "MPC_TILTMAX_AIR": 45.0, "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0,
            "COM_RCL_EXCEPT": 0, "NAV_DLL_ACT": 0, "COM_LOW_BAT_ACT": 3}
"""What PX4 v1.16.2 SITL (SIH) answers."""


def test_the_sitl_defaults_pass_and_are_listed():
    ardu = load_vehicle("arducopter_velocity")
    c = check_params(ardu, "ardupilot", ARDU_4_8, "agent A1")
    assert c.errors == [] and c.missing == [], c
    assert "WP_SPD 10 m/s" in c.summary and "WP_ACC 2.5" in c.summary and "GUID_TIMEOUT 3 s" in c.summary
    px4 = load_vehicle("multirotor_velocity")
    c = check_params(px4, "px4", PX4_1_16, "agent F")
    assert c.errors == [] and "COM_OF_LOSS_T 1 s" in c.summary and "NAV_DLL_ACT 0" in c.summary, c


def test_a_speed_limit_below_the_profiles_is_refused_naming_it():
    ardu = load_vehicle("arducopter_velocity")          # speed_m_s 5
    c = check_params(ardu, "ardupilot", {**ARDU_4_8, "WP_SPD": 3.0}, "agent A1")
    assert len(c.errors) == 1 and c.errors[0].startswith("agent A1: WP_SPD = 3 caps the vehicle at 3 m/s")
    # the older name, in cm/s
    old = {k: v for k, v in ARDU_4_8.items() if k != "WP_SPD"} | {"WPNAV_SPEED": 300.0}
    c = check_params(ardu, "ardupilot", old, "agent A1")
    assert "WPNAV_SPEED = 300 caps the vehicle at 3 m/s" in c.errors[0], c
    px4 = load_vehicle("multirotor_velocity")           # speed_m_s 12
    c = check_params(px4, "px4", {**PX4_1_16, "MPC_XY_VEL_MAX": 8.0}, "agent F")
    assert "MPC_XY_VEL_MAX = 8 caps the vehicle at 8 m/s, below the 12 m/s" in c.errors[0], c


def test_a_tilt_limit_below_what_the_profile_needs_is_refused():
    att = load_vehicle("arducopter_attitude")           # tilt_rad 0.3 = 17.2 deg
    c = check_params(att, "ardupilot", {**ARDU_4_8, "ATC_ANGLE_MAX": 15.0}, "agent A1")
    assert any("ATC_ANGLE_MAX = 15 caps the tilt at 15 deg, below the 17.2 deg" in e for e in c.errors), c
    assert check_params(att, "ardupilot", ARDU_4_8, "agent A1").errors == []


def test_a_parameter_other_than_the_identified_one_is_refused():
    ardu = load_vehicle("arducopter_velocity")
    c = check_params(ardu, "ardupilot", {**ARDU_4_8, "WP_ACC": 1.0}, "agent A1")
    assert len(c.errors) == 1 and "WP_ACC = 1, but profile arducopter_velocity was identified at WP_ACC = 2.5" \
        in c.errors[0], c
    c = check_params(ardu, "ardupilot", {k: v for k, v in ARDU_4_8.items() if k != "PSC_JERK_NE"}, "agent A1")
    assert c.errors == [] and c.missing == ["PSC_JERK_NE"] and "not answered: PSC_JERK_NE" in c.summary


def test_a_stub_vehicle_off_its_identified_parameters_is_not_flown(tmp_path):
    """sitl_quad on ArduPilot stubs, follower A2's vehicle at WP_ACC 1.0: every agent exits
    before the start with the line naming A2 and WP_ACC; a vehicle's parameters are listed."""
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    m = load_mission(ROOT / "mission" / "sitl_quad.toml")
    d = design(m.problem())
    base = free_udp_base(10 * len(m.agents), listen_offset=5)
    server = mission_server(m, base_port=base, lockstep=True, speedup=4.0)
    a2 = [a.id for a in m.agents].index("A2")
    server.vehicles[a2].params["WP_ACC"] = 1.0
    urls = {a.id: f"udpin:127.0.0.1:{base + 10 * a.instance}" for a in m.agents}
    lines: list[str] = []
    with StubThread(server), pytest.raises(GfmavError) as e:
        asyncio.run(run_mission(m, d, tmp_path / "run", t_end=6.0, zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                mavlink_urls=urls, log=lines.append, clock="vehicle"))
    text = "\n".join(lines) + "\n" + str(e.value)
    assert "agent A2 (vehicle" in text and "WP_ACC = 1, but profile arducopter_velocity" in text, lines[-20:]
    # whether another agent read (and printed) its vehicle's parameters before A2's refusal
    # stopped them all is a race: agents start at the default policy and raise their priority
    # one by one (a CI run: A2 refused first); an accepted vehicle's line is the SITL tier's
    # (test_sitl_crossing.py: every agent's "parameters: ... WP_SPD 10 m/s")
    read = [s for s in lines if "parameters:" in s]
    assert all("WPNAV_SPEED 1000" in s and "WP_ACC 2.5" in s for s in read), read
    ticks = (tmp_path / "run" / "agents").glob("*.jsonl")
    assert all(p.stat().st_size == 0 for p in ticks), "an agent ticked"


def test_the_stub_says_it_flies_what_its_profile_flies():
    """The paper's leader profile (PX4, 80 m/s) would be refused by a real PX4's 12 m/s cap;
    the stub flies it as it is and answers a cap that says so; a profile within PX4's
    defaults gets the defaults."""
    from sim_stub.vehicle import StubVehicle

    leader = load_vehicle("paper_leader")
    assert check_params(leader, "px4", PX4_1_16, "agent L1").errors
    v = StubVehicle(leader)
    assert v.param("MPC_XY_VEL_MAX") == leader.limits.speed_m_s
    assert check_params(leader, "px4", {**PX4_1_16, "MPC_XY_VEL_MAX": v.param("MPC_XY_VEL_MAX")}, "L1").errors == []
    generic = StubVehicle(load_vehicle("multirotor_velocity"))
    assert generic.param("MPC_XY_VEL_MAX") == 12.0 and generic.param("MPC_TILTMAX_AIR") == 45.0
