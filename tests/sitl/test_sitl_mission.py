"""The SITL missions flown by ``gfmav run`` on real ArduCopter SITL, one instance per agent:
``mission/sitl_quad.toml`` with velocity setpoints and ``sitl_quad_attitude.toml`` with
attitude setpoints, each on a fleet booted at the mission's initial positions. Each is
compared with its offline twin from the measured start, whose vehicles apply their
profiles' identified inner-loop delay (the law does not know it).

On the wall clock at ``--speedup 1``: every instance has a clock of its own, so the agents
cannot tick on a shared vehicle clock.

Each fleet boots when its mission flies (at the tier's boot speedup). The attitude mission
flies first, alone (its margin to the twin is the smaller one); then the velocity mission
flies while ``gfmav identify``, in a process of its own, fits the velocity profile on the
attitude fleet's leader, left hovering by its flight, and a second one records a fresh
flight of its other leader at the same time (the same ArduCopter, parameters and GUIDED
velocity control).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import subprocess
import sys

import numpy as np
import pytest

from gfmav.core.design import design
from gfmav.metrics import metrics
from gfmav.mission import load_mission
from gfmav.runtime.cli import initial_states
from gfmav.runtime.priority import normal_priority
from gfmav.runtime.supervisor import free_port, run_mission
from gfmav.sampled_sim import simulate_sampled
from tests.sitl.conftest import ROOT, boot_fleet

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(600)]

MISSIONS = ("sitl_quad_attitude", "sitl_quad")   # the order they fly in
TRACKING_LIMIT_M = 0.5


def _boot(name: str, sitl_binary, work, stack):
    """One SITL per agent (homes from the mission's x0), started (not yet armable), at the
    normal priority: with these twelve instances above the agents (``gfmav sitl``'s default,
    flown by the crossing tier), ``gfmav identify`` beside them at the normal policy went
    0.9-1.0 s without running during its excitation in 3 of 5 runs ("vehicle telemetry lost",
    once with this module alone); at the normal priority it has not (the last stops' CI runs,
    and one run with GFMAV_PRIORITY=nice). Why twelve mostly idle instances starve it is
    not found."""
    m = load_mission(ROOT / "mission" / f"{name}.toml")
    return m, boot_fleet(m, sitl_binary, work, stack, priority="normal")


def _fly(m, fleet, work):
    """Fly the mission with every agent as its own process, and compute the twin from the
    measured start."""
    d = design(m.problem())
    lines: list[str] = []
    result = asyncio.run(run_mission(
        m, d, work / "run", zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
        mavlink_urls=fleet.urls, log=lines.append, clock="wall"))
    twin = simulate_sampled(m, d, t_end=m.horizon_s, initial_states=initial_states(m, result.run))
    live_m, twin_m = metrics(result.run), metrics(twin)
    (work / "metrics.json").write_text(json.dumps({"live": live_m, "twin": twin_m}, indent=2))
    return m, result, live_m, twin_m, lines


def _identify_twice(profile, m, fleet, work):
    """On two copters of fleet ``m``, left hovering by its flight, at once: identify
    ``profile`` from one excitation of its leader LA, and record a second excitation (another
    seed) of its leader LB, a fresh flight of the same ArduCopter, parameters and GUIDED
    velocity control, to predict. Each is ``gfmav identify`` as a user runs it, a process of
    its own at nice 10 and the default policy: started while the agents' supervisor holds its
    threads real-time (``raised_priority``), it would inherit that, and its fits would take the
    flying instances' time (two runs in which they did: the velocity mission's tracking error
    0.265 m and 0.943 m, against 0.152 m with nothing beside it). It raises itself to the
    agents' priority for its flights only (a control loop; at nice 10 two CI runs' fresh
    flights were predicted 0.207 and 0.219 m/s RMS off). The instances here run at the
    normal priority (:func:`_boot`)."""
    fitted, fresh = work / "identified.toml", work / "fresh.npz"
    runs = []
    for agent_id, extra in (("LA", ["--seed", "3", "--out", str(fitted)]),
                            ("LB", ["--seed", "4", "--out", str(work / "second.toml"),
                                    "--save-data", str(fresh)])):
        a = m.agent(agent_id)
        cmd = [sys.executable, "-m", "gfmav", "identify", str(profile), "--mavlink",
               fleet.urls[a.id], "--sysid", str(a.instance + 1), "--order", "1", "--delay",
               "--altitude", str(a.altitude_m), "--duration", "20", "--max-distance", "15",
               "--force", *extra]
        runs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     preexec_fn=lambda: normal_priority(10)))
    for r in runs:
        try:
            out, err = r.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            r.kill()
            out, err = r.communicate()
        assert r.returncode == 0, (r.returncode, out[-2000:], err[-2000:])
    return fitted, fresh


@pytest.fixture(scope="module")
def fleets(sitl_binary, tmp_path_factory):
    """``fleets(name)``: the mission's fleet, booted on first use (its ArduCopters at the
    tier's boot speedup, armable in seconds) and kept for the module: the attitude fleet
    stays up for ``gfmav identify`` while the velocity mission flies."""
    with contextlib.ExitStack() as stack:
        booted = {}

        def get(name):
            if name not in booted:
                work = tmp_path_factory.mktemp(name)
                m, fleet = _boot(name, sitl_binary, work, stack)
                fleet.wait_armable(120.0)
                booted[name] = (m, fleet, work)
            return booted[name]

        yield get


@pytest.fixture(scope="module", params=MISSIONS)
def flight(request, fleets):
    m, fleet, work = fleets(request.param)
    if request.param != "sitl_quad":
        return (*_fly(m, fleet, work), None)
    # the attitude fleet has flown: its leader is identified while this mission flies (its
    # outcome, a future, is for the test of the identified profile alone)
    m_att, fleet_att, _ = fleets("sitl_quad_attitude")
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        identified = pool.submit(_identify_twice, m.agent("LA").vehicle.path, m_att, fleet_att,
                                 work)
        flown = _fly(m, fleet, work)
    return (*flown, identified)


def _predict(profile, rec) -> tuple[np.ndarray, np.ndarray]:
    """The profile's velocity along a recorded flight: its model from the first sample,
    driven by the recorded setpoints delayed by the profile's delay_s (exact ZOH)."""
    from gfmav.core.dynamics import LinearPropagator

    model = profile.model
    prop = LinearPropagator(model.A)
    t, t_u, u = rec["t"], rec["t_u"] + profile.delay_s, rec["u"]
    O = np.vstack([model.C, model.C @ model.A])
    x = np.linalg.pinv(O) @ np.concatenate([rec["pos_ne"][0], rec["vel_ne"][0]])
    vel = [model.C @ model.A @ x]
    now = t[0]
    for k in range(1, len(t)):
        # the setpoints acting in (t[k-1], t[k]]: the latest one sent (delayed) before each moment
        cuts = [now] + [s for s in t_u if now < s < t[k]] + [t[k]]
        for t0, t1 in zip(cuts[:-1], cuts[1:], strict=True):
            j = np.searchsorted(t_u, t0, side="right") - 1
            uj = u[j] if j >= 0 else np.zeros(model.m)
            Ad, Bd = prop.zoh(model.B, t1 - t0)
            x = Ad @ x + Bd @ uj
        now = t[k]
        vel.append(model.output_rate(x, np.zeros(model.m)))
    return np.array(vel), rec["vel_ne"]


def _instant(rec) -> np.ndarray:
    """The velocity of a vehicle that flies the latest setpoint sent at each sample."""
    j = np.searchsorted(rec["t_u"], rec["t"], side="right") - 1
    u = np.vstack([np.zeros((1, rec["u"].shape[1])), rec["u"]])
    return u[j + 1]


def test_the_sitl_mission_flies_on_real_arducopter(flight):
    m, result, live, twin, lines, _ = flight
    name = m.name
    assert all(c == 0 for c in result.exit_codes.values()), (result.exit_codes, lines[-20:])
    assert live["safety_violations"] == 0
    s = m.safety.params
    for g in live["groups"].values():
        assert s.D_CA_min < g["min_distance"] and g["max_distance"] < s.D_CM_max
    te, te_twin = live["final_tracking_error_max"], twin["final_tracking_error_max"]
    print(f"{name}: final tracking error {te:.3f} m on SITL, twin {te_twin:.4f} m")
    assert te < TRACKING_LIMIT_M and te <= 3 * te_twin, (te, te_twin)
    assert not any("does not follow" in ln for ln in lines)


def test_every_copter_is_left_hovering_where_it_ended(flight):
    m, _, _, _, lines, _ = flight
    for a in m.agents:
        assert any(f"[{a.id}] released in GUIDED holding" in ln for ln in lines), a.id


def test_the_identified_profile_predicts_a_fresh_sitl_flight(flight):
    m, *_, extra = flight
    if extra is None:
        pytest.skip("identified while the velocity mission flies")
    from gfmav.vehicle import load_vehicle

    fitted, fresh = extra.result()
    profile = load_vehicle(fitted)
    rec = dict(np.load(fresh))
    pred, meas = _predict(profile, rec)
    rms = float(np.sqrt(np.mean(np.sum((pred - meas) ** 2, axis=1))))
    r2 = 1 - float(np.sum((pred - meas) ** 2) / np.sum((meas - meas.mean(axis=0)) ** 2))
    # the second method: a vehicle that flies every setpoint at once (no lag, no delay)
    naive = _instant(rec)
    rms_naive = float(np.sqrt(np.mean(np.sum((naive - meas) ** 2, axis=1))))
    print(f"identified {profile.description}; fresh flight: velocity RMS {rms:.3f} m/s, R2 {r2:.3f}; "
          f"instant-follow model {rms_naive:.3f} m/s")
    # 0.2 m/s is a quarter of the 0.8 m/s steps; fresh flights measured 0.12-0.155 m/s
    assert rms < 0.2 and r2 > 0.9 and rms < 0.7 * rms_naive, (rms, r2, rms_naive)
