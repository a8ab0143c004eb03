"""A mixed fleet on real autopilots: an ArduCopter SITL leader and a PX4 SITL (SIH) follower
of one mission, launched together as ``gfmav sitl`` plans them (each kind from its profile's
``autopilot``), flown by ``gfmav run``'s agents on the wall clock at ``--speedup 1``.

The follower flies the generic PX4 velocity profile (``px4_velocity``: first-order lag,
τ = 0.5 s, gain 1, with the input-disturbance estimate), not one identified on SIH. SIH's
linear drag holds a velocity setpoint near 0.75 of its value, and PX4's integrator closes the
rest slowly. The estimate absorbs the constant part: 0.554 and 1.310 m in two flights
(docs/mathematics.md). Without it, ``multirotor_velocity`` gave 0.27 to 2.65 m. The twin's
figure is millimetres. The issue measured 1.43 and 2.35 m with a 2 m/s leader; this leader
flies 1 m/s."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from gfmav.core.design import design
from gfmav.metrics import metrics
from gfmav.runtime.cli import counters, initial_states
from gfmav.runtime.supervisor import free_port, run_mission
from gfmav.sampled_sim import simulate_sampled

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(400)]

T_END = 30.0
TRACKING_BOUND_M = 4.0
"""What the generic profile holds here, not what a user needs. Without the estimate, the final
tracking error spread over 0.27-2.65 m in six flights; with it, 0.55-1.31 m in three. The
issue's worst PX4 run was 3.31 m. Flying within 0.3 m needs a profile that models PX4's
velocity loop (an identified one). Until then this bound checks that the follower keeps to
its formation, no more."""


def test_an_arducopter_leader_and_a_px4_follower_fly_one_mission(px4_launcher, flight_fleet,
                                                                  tmp_path):
    m, fleet = flight_fleet("mixed")
    assert {a.vehicle.autopilot for a in m.agents} == {"ardupilot", "px4"}
    assert sorted(i.kind for i in fleet.instances) == ["ArduCopter", "PX4"]
    status = fleet.status
    d = design(m.problem())
    lines: list[str] = []
    try:
        result = asyncio.run(run_mission(
            m, d, tmp_path / "run", t_end=T_END, zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
            mavlink_urls=fleet.urls, log=lines.append, clock="wall",
            system_ids=fleet.system_ids))
    finally:
        fleet.stop()
    live = metrics(result.run)
    err = result.run.tracking_error().max(axis=1)
    early = float(np.nanmax(err[(result.run.t > 2.5) & (result.run.t < 3.5)]))
    twin = metrics(simulate_sampled(m, d, t_end=T_END,
                                    initial_states=initial_states(m, result.run)))
    report = {"ready_s": {a: st.ready_s for a, st in status.items()},
              "final": live["final_tracking_error_max"], "twin": twin["final_tracking_error_max"],
              "events": live["safety_violations"], "vehicle_clock_min": counters(result)["vehicle_rate_min"],
              "rate_hz": result.loop.get("rate_hz"), "error_at_3s": early}
    (tmp_path / "mixed.json").write_text(json.dumps(report, indent=2))
    print(f"mixed fleet: {report}")
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-20:])
    assert any("OFFBOARD confirmed" in s for s in lines) and any("GUIDED confirmed" in s for s in lines)
    # each read its autopilot's parameters before the start, under the names each answers
    assert any("[F] vehicle" in s and "MPC_XY_VEL_MAX 12 m/s" in s and "COM_OF_LOSS_T 1 s" in s
               for s in lines), [s for s in lines if "parameters" in s]
    assert any("[L] vehicle" in s and "GUID_TIMEOUT 3 s" in s for s in lines), [s for s in lines if "parameters" in s]
    assert live["safety_violations"] == 0, report
    assert live["final_tracking_error_max"] < TRACKING_BOUND_M, report
    assert any("released in AUTO.LOITER" in s for s in lines), lines[-10:]    # PX4 holds
