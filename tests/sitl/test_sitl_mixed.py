"""A mixed fleet on real autopilots: an ArduCopter SITL leader and a PX4 SITL (SIH) follower
of one mission, launched together as ``gfmav sitl`` plans them (each kind from its profile's
``autopilot``), flown by ``gfmav run``'s agents on the wall clock at ``--speedup 1``.

The follower flies the generic PX4 velocity profile (first-order lag, τ = 0.5 s, gain 1),
not one identified on SIH, whose linear drag holds a velocity setpoint near 0.75 of its
value: the loop has nothing to absorb that gain error, so the tracking error is tens of
centimetres, not the twin's millimetres (the issue measured 1.43 m with a 2 m/s leader; this
leader flies 0.1 m/s)."""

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
CONVERGED = 0.6
"""The final tracking error is below this fraction of the error 3 s into the flight: the
follower closes on its slot, slowly (PX4's velocity integrator closes SIH's drag gap over
tens of seconds: 0.59 m after 30 s in one flight, 2.06 m after 25 s in another). Flying within
0.3 m needs a loop that absorbs the gain error (the open PX4 issue's item 4)."""


def test_an_arducopter_leader_and_a_px4_follower_fly_one_mission(px4_launcher, flight_fleets,
                                                                  tmp_path):
    m, fleet = flight_fleets["mixed"]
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
    assert live["safety_violations"] == 0, report
    assert live["final_tracking_error_max"] < CONVERGED * early, report
    assert any("released in AUTO.LOITER" in s for s in lines), lines[-10:]    # PX4 holds
