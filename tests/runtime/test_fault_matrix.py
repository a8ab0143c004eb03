"""Faults the live chain must survive without leaving the safety band (lockstep, one
process per agent, real UDP and Zenoh): 20 % loss on every MAVLink link and of the
neighbours' states at once; one agent's process stopped for 3 s. The full matrix, both
clocks and the whole horizon, is ``bench/bench_faults.py``."""

from __future__ import annotations

import asyncio

import pytest

from gfmav.metrics import metrics
from gfmav.runtime.cli import initial_states
from gfmav.runtime.supervisor import Faults, free_port, free_udp_base, read_tick_log, run_mission
from gfmav.sampled_sim import simulate_sampled

pytestmark = [pytest.mark.timeout(300)]


def _fly(mission, d, out, t_end, faults, mavlink_loss=0.0):
    from sim_stub.cli import mission_server
    from sim_stub.server import StubThread

    base = free_udp_base(len(mission.agents))
    # lockstep: twice real time at most (the clock waits for agents that do not keep up)
    server = mission_server(mission, base_port=base, lockstep=True, speedup=2.0,
                            mavlink_loss=mavlink_loss)
    lines: list[str] = []
    urls = {a.id: f"udpin:127.0.0.1:{base + a.instance}" for a in mission.agents}
    with StubThread(server):
        result = asyncio.run(run_mission(mission, d, out, t_end=t_end,
                                         zenoh_listen=f"tcp/127.0.0.1:{free_port()}",
                                         mavlink_urls=urls, log=lines.append, clock="vehicle",
                                         faults=faults))
    releases = sum(v.counters.lockstep_releases for v in server.vehicles)
    repeats = sum(v.counters.lockstep_repeats for v in server.vehicles)
    return result, lines, releases, repeats


def _check_exits(result, lines):
    """Every agent exited 0; else what each failed one said last, and its warnings."""
    failed = [a for a, c in result.exit_codes.items() if c != 0]
    if failed:
        said = []
        for a in failed:
            own = [ln for ln in lines if ln.startswith(f"[{a}]")]
            said += [ln for ln in own[:-3] if "warning" in ln or "error" in ln] + own[-3:]
        pytest.fail(f"agents {failed} exited {[result.exit_codes[a] for a in failed]}:\n"
                    + "\n".join(said), pytrace=False)


def _check_band(mission, live):
    s = mission.safety.params
    assert live["safety_violations"] == 0
    for g in live["groups"].values():
        assert s.D_CA_min < g["min_distance"] and g["max_distance"] < s.D_CM_max


def test_twenty_percent_loss_on_mavlink_and_zenoh_keeps_the_band(mission, paper_design,
                                                                  tmp_path):
    """Lost setpoints are repeated while the lockstep clock waits, lost samples repeated by
    the stub, lost ACKs judged by the vehicle's state, missing heartbeats counted in the
    vehicle's time: every agent flies the whole run, inside the band, near its twin."""
    t_end = 8.0
    result, lines, releases, repeats = _fly(mission, paper_design, tmp_path, t_end,
                                            Faults(zenoh_loss=0.2), mavlink_loss=0.2)
    _check_exits(result, lines)
    live = metrics(result.run)
    twin_run = simulate_sampled(mission, paper_design, t_end=t_end,
                                initial_states=initial_states(mission, result.run))
    twin = metrics(twin_run)
    # where every follower is at the last sample all of them reported, live and in the twin
    import numpy as np

    k = int(np.flatnonzero(np.isfinite(result.run.y).all(axis=(1, 2)))[-1])
    off = float(np.abs(result.run.y[k] - twin_run.y[k]).max())
    print(f"20 % loss both ways on MAVLink and of neighbour states: group 1 max "
          f"{live['groups']['1']['max_distance']:.2f} m (twin "
          f"{twin['groups']['1']['max_distance']:.2f}), group 2 min "
          f"{live['groups']['2']['min_distance']:.3f} m (twin "
          f"{twin['groups']['2']['min_distance']:.3f}); at t = {result.run.t[k]:.2f} s every "
          f"follower within {off:.3f} m of its twin; lockstep releases {releases}, "
          f"position repeats {repeats}")
    _check_band(mission, live)
    # without the repeats, 20 % loss cost ~80 releases of 0.25 s each in 8 s (measured); with
    # the mode asked for 1 s before the start, a lost mode command started agents up to 1.9 s
    # late and held the clock 5 s (a release) at the start, and judging the vehicle gone at
    # the end in real time left vehicles in OFFBOARD and the clock waiting 5 s for each
    assert releases <= 3 and repeats > 0, releases
    firsts = {a.id: min(r["t"] for r in read_tick_log(tmp_path / "agents" / f"{a.id}.jsonl")[0]
                        if "t" in r) for a in mission.agents}
    assert all(t < 0.5 / mission.rate_hz for t in firsts.values()), f"first ticks: {firsts}"
    unreleased = [a.id for a in mission.agents
                  if not any(ln.startswith(f"[{a.id}] released in") for ln in lines)]
    assert not unreleased, [ln for ln in lines if "could not switch" in ln]
    assert live["groups"]["1"]["max_distance"] == pytest.approx(
        twin["groups"]["1"]["max_distance"], rel=0.05)
    te = float(np.nanmax(result.run.tracking_error()[k]))
    te_twin = float(np.nanmax(twin_run.tracking_error()[k]))
    print(f"tracking error at t = {result.run.t[k]:.2f} s: {te:.3f} m, twin {te_twin:.3f} m")
    assert result.run.t[k] > t_end - 1.0 and te <= 2 * te_twin + 1.0
    assert not any("lost (" in ln for ln in lines), [ln for ln in lines if "lost (" in ln]


def test_an_agent_stopped_for_3_s_in_lockstep_changes_nothing(mission, paper_design, tmp_path):
    """SIGSTOP of one agent's process for 3 s: the lockstep clock waits for it as for a slow
    tick (the stub's gate waits 5 s before giving a controller up), every other vehicle
    keeps reporting while the world stands still, so nobody is taken for lost and the
    observers are the twin's own. With the earlier 0.25 s release it left the band (121 m,
    3 violations)."""
    import numpy as np

    t_end = 8.0
    result, lines, releases, _ = _fly(mission, paper_design, tmp_path, t_end,
                                      Faults(stalls=(("3", 3.0, 3.0),)))
    _check_exits(result, lines)
    import json

    stalled = [ln for ln in lines if ln.startswith("[3] done:")]
    assert stalled, lines[-10:]
    summary = json.loads(stalled[0].split("ticks, ", 1)[1])
    assert summary["period_max_ms"] > 2500, summary   # the stall happened
    assert releases == 0
    assert not any("lost (" in ln for ln in lines), [ln for ln in lines if "lost (" in ln]
    live = metrics(result.run)
    twin_run = simulate_sampled(mission, paper_design, t_end=t_end,
                                initial_states=initial_states(mission, result.run))
    k = int(np.flatnonzero(np.isfinite(result.run.y).all(axis=(1, 2)))[-1])
    off = float(np.abs(result.run.y[k] - twin_run.y[k]).max())
    scale = np.nanmax(np.linalg.norm(twin_run.eta, axis=2))
    eta = np.linalg.norm(result.run.eta - twin_run.eta, axis=2) / scale
    te = float(np.nanmax(result.run.tracking_error()[k]))
    te_twin = float(np.nanmax(twin_run.tracking_error()[k]))
    print(f"agent 3 stopped 3 s at t = 3 s: group 1 max "
          f"{live['groups']['1']['max_distance']:.2f} m, at t = {result.run.t[k]:.2f} s every "
          f"follower within {off:.3f} m of its twin, eta {np.nanmax(eta):.1e} of its scale from "
          f"the twin's, tracking {te:.3f} m (twin {te_twin:.3f}), lockstep releases {releases}")
    _check_band(mission, live)
    # when the run left its twin, and what the agents said: what a failure needs explained
    apart = np.abs(result.run.y - twin_run.y[:len(result.run.t)]).max(axis=2)  # NaN: no sample
    left = np.flatnonzero((apart > 0.1).any(axis=1))
    said = [ln for ln in lines if "done:" not in ln and any(
        w in ln for w in ("fault:", "warning", "degraded", "stale", "refused", "safety event"))]
    why = (f"{off:.3f} m off at t = {result.run.t[k]:.2f} s; per follower "
           f"{np.round(apart[k], 3).tolist()}; first 0.1 m apart at t = "
           f"{result.run.t[left[0]] if len(left) else None}; the agents said: {said[:20]}")
    # What the stop could break is what the agents share: the distributed observers, which
    # are the twin's (6e-15 of their scale here, the stop included; test_live's lockstep
    # bounds). The vehicles' positions are not the twin's to that degree, stopped agent or
    # not: in a lockstep run without any fault here, follower 1 was 0.001 m from its twin at
    # 2 s and 0.11-0.20 m at 2.7-4 s (follower 3: 0.03-0.05 m), after the two had passed
    # through the connectivity field (50-55 m apart from 2.3 s to 2.6 s, 54.47 m at most),
    # which amplifies small differences; a CI run with the stop ended 1.86 m off. So the
    # positions are held to the twin's tracking error, as in the loss test above.
    assert np.nanmax(eta) < 0.015 and np.nanmax(eta[k - 10:k + 1]) < 1e-3, why
    assert result.run.t[k] > t_end - 1.0 and te <= 2 * te_twin + 1.0, why
