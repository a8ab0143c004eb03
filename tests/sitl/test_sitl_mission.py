"""The SITL missions flown by ``gfmav run`` on real ArduCopter SITL, one instance per agent:
``mission/sitl_quad.toml`` with velocity setpoints, then ``sitl_quad_attitude.toml`` with
attitude setpoints on the same copters (left hovering by the first run, taken where they are
by the second). Each is compared with its offline twin from the measured start, whose
vehicles apply their profiles' identified inner-loop delay (the law does not know it).

On the wall clock at ``--speedup 1``: every instance has a clock of its own, so the agents
cannot tick on a shared vehicle clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json

import numpy as np
import pytest

from gfmav.core.design import design
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.runtime.cli import initial_states
from gfmav.runtime.supervisor import free_port, run_mission
from gfmav.sampled_sim import simulate_sampled
from gfmav.sitl import SitlFleet, find_defaults, plan_fleet
from tests.sitl.conftest import ROOT, lease_instance

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(600)]

MISSIONS = ("sitl_quad", "sitl_quad_attitude")
TRACKING_LIMIT_M = 0.5


@pytest.fixture(scope="module")
def flights(sitl_binary, tmp_path_factory):
    first = load_mission(ROOT / "mission" / f"{MISSIONS[0]}.toml")
    with contextlib.ExitStack() as stack:
        leases = [stack.enter_context(lease_instance()) for _ in first.agents]
        work = tmp_path_factory.mktemp("sitl-mission")
        planned = plan_fleet(first, work)
        # the leased instance numbers and ports; system ids as the mission expects them
        instances = [dataclasses.replace(p, instance=i, serial0_port=port)
                     for p, (i, port) in zip(planned, leases, strict=True)]
        fleet = stack.enter_context(SitlFleet(instances, binary=sitl_binary,
                                              defaults=find_defaults(sitl_binary), detach=False))
        fleet.wait_armable(120.0)
        urls = fleet.urls
        out = {}
        for name in MISSIONS:
            m = load_mission(ROOT / "mission" / f"{name}.toml")
            d = design(m.problem())
            lines: list[str] = []
            result = asyncio.run(run_mission(
                m, d, work / name, zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                mavlink_urls=urls, log=lines.append, clock="wall"))
            twin = simulate_sampled(m, d, t_end=m.horizon_s,
                                    initial_states=initial_states(m, result.run))
            out[name] = (m, result, metrics(result.run), metrics(twin), lines)
            (work / f"{name}.json").write_text(json.dumps(
                {"live": out[name][2], "twin": out[name][3]}, indent=2))
        yield out


@pytest.mark.parametrize("name", MISSIONS)
def test_the_sitl_mission_flies_on_real_arducopter(flights, name):
    m, result, live, twin, lines = flights[name]
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-20:])
    assert live["safety_violations"] == 0
    s = m.safety.params
    for g in live["groups"].values():
        assert s.D_CA_min < g["min_distance"] and g["max_distance"] < s.D_CM_max
    te, te_twin = live["final_tracking_error_max"], twin["final_tracking_error_max"]
    print(f"{name}: final tracking error {te:.3f} m on SITL, twin {te_twin:.4f} m")
    assert te < TRACKING_LIMIT_M and te <= 3 * te_twin, (te, te_twin)
    assert not any("does not follow" in ln for ln in lines)


@pytest.mark.parametrize("name", MISSIONS)
def test_every_copter_is_left_hovering_where_it_ended(flights, name):
    m, _, _, _, lines = flights[name]
    for a in m.agents:
        assert any(f"[{a.id}] released in GUIDED holding" in ln for ln in lines), a.id


def test_the_second_mission_takes_the_copters_where_the_first_left_them(flights):
    *_, lines = flights[MISSIONS[1]]
    assert sum("already flying" in ln for ln in lines) == len(flights[MISSIONS[1]][0].agents)
    assert np.isfinite(flights[MISSIONS[1]][2]["final_tracking_error_max"])
