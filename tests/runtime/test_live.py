"""The whole live chain on stub vehicles over real UDP and real Zenoh: every agent of the
default mission as its own process, compared with the offline twin of the same run. Three
times: in lockstep on the stubs' clock (what ``gfmav demo`` runs), free-running on the wall
clock (what runs against real vehicles), and in lockstep with every agent hosted in one
process (``gfmav run --in-process``: one Zenoh session, the followers' core steps batched),
which must fly as the agents of their own processes do."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import numpy as np
import pytest

from gfmav.metrics import metrics
from gfmav.runtime.agent import FREE_RUNNING_HOLD_S
from gfmav.runtime.cli import initial_states
from gfmav.runtime.supervisor import free_port, free_udp_base, run_mission, wait_for_ports
from gfmav.sampled_sim import simulate_sampled
from tests.runtime.machine import FLOWN, KEPT_UP, skipped_fraction, skipped_ticks

pytestmark = [pytest.mark.timeout(240)]

T_END = {"vehicle": 40.0, "wall": 15.0, "hosted": 40.0}
SPEEDUP = {"vehicle": 2.0, "wall": 1.0, "hosted": 2.0}
"""Lockstep runs the stubs at up to twice real time (the clock waits for slow agents)."""
"""Lockstep flies the whole mission (the fidelity criteria are about its end); free-running a
shorter horizon."""


@pytest.fixture(scope="module", params=["vehicle", "wall", "hosted"])
def live(request, mission, paper_design, tmp_path_factory):
    """``gfmav stub`` in a process of its own and every agent in a process of its own (or,
    ``hosted``, all of them in this one)."""
    variant = request.param
    clock = "vehicle" if variant == "hosted" else variant
    base = free_udp_base(len(mission.agents))
    out = tmp_path_factory.mktemp(f"live-{variant}")
    stub = subprocess.Popen([sys.executable, "-m", "gfmav", "stub", "--base-port", str(base)]
                            + (["--lockstep", "--speedup", str(SPEEDUP[variant])]
                               if clock == "vehicle" else []),
                            stdout=open(out / "stubs.log", "w"), stderr=subprocess.STDOUT)
    lines: list[str] = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    snapshots: list[dict] = []

    async def watch():
        # started with the run (its start-up must not load the machine mid-mission); it
        # answers once every agent's telemetry is in, i.e. just after the start
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "gfmav", "monitor", "--once", "--json", "--timeout", "90",
            "--mission", mission.path, "--zenoh-connect", endpoint,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        stdout, _ = await proc.communicate()
        if proc.returncode == 0:
            snapshots.append(json.loads(stdout))

    async def main():
        task = asyncio.create_task(watch())
        result = await run_mission(mission, paper_design, out, t_end=T_END[variant],
                                   zenoh_listen=endpoint, mavlink_urls=urls, log=lines.append,
                                   clock=clock, in_process=variant == "hosted")
        await asyncio.wait_for(task, 100)
        return result

    try:
        wait_for_ports([base + 40 + a.instance for a in mission.agents], 30.0)
        urls = {a.id: f"udpin:127.0.0.1:{base + a.instance}" for a in mission.agents}
        result = asyncio.run(main())
    finally:
        stub.terminate()
        stub.wait(10)
    result.clock, result.variant = clock, variant
    return result, lines, snapshots


def test_every_agent_flew_and_exited_cleanly(live):
    result, lines, _ = live
    assert result.exit_codes and all(c == 0 for c in result.exit_codes.values()), "\n".join(lines)
    if result.variant == "hosted":
        # the followers' steps were computed together (lockstep: all seven most ticks)
        batched = [s for s in lines if s.startswith("core steps:")]
        assert batched, lines[-5:]
        per_batch = float(batched[0].split("(")[1].split()[0])
        assert per_batch > 2.0, batched
    assert any("released in AUTO.LOITER" in s for s in lines)
    if result.clock == "wall":
        # per wall second, a stalled tick is skipped (this machine: 45-49 Hz, and 39.7-47 Hz
        # on a slow day); in lockstep the rate is the clock's pace, whatever the machine's
        assert result.loop["rate_hz"] > (1 - FLOWN) * 50.0


def test_live_run_keeps_the_safety_band(live, mission):
    """In lockstep the band holds. Free-running it holds unless the host stalls every
    process at the worst moment for longer than the barrier horizon (docs/live-system.md, two clocks;
    seen on this machine in 2 of about 12 free-running runs): then the agents must have reported it."""
    result, lines, _ = live
    m = metrics(result.run)
    s = mission.safety.params
    if result.clock == "wall" and m["safety_violations"]:
        assert any("safety event: distance to" in line for line in lines), m
        return
    assert m["groups"]["2"]["min_distance"] > s.D_CA_min
    assert m["groups"]["1"]["max_distance"] < s.D_CM_max
    assert m["safety_violations"] == 0


def test_live_run_follows_its_offline_twin(live, mission, paper_design):
    """Against the sampled twin started from the same measured states: the distributed
    leader observers agree, the state observers converge, and the tracking error near the
    end is the twin's. Positions early on are not compared point by point: group 2 starts
    1 cm from the collision barrier and the kick that separates it depends on timing.

    In lockstep the live run is the twin up to the first tick's timing and the neighbours'
    data being 0 or 1 tick old (the twin: 1). Free-running, the machine's stalls (tens of
    milliseconds, several a second here) make the agents skip ticks; the twin skips the same
    ticks (:func:`tests.runtime.machine.skipped_ticks`). That matters most at the start, where
    η̂ grows fastest: a CI run whose agents skipped 2.4 % of their ticks ended 0.065 of η̂'s
    scale from a twin that skipped none. Stalls forced on this machine (two SCHED_FIFO hogs,
    0.03-0.15 s) at the start put the run 0.045-0.20 of the scale from that twin, and
    0.029-0.049 from the one that skips the same ticks; 0.022-0.044 for stalls later on, and
    0.029 in runs without a stall. What is left is the ticks' timing: a tick after a stall
    runs at the time it measured, up to a period after the twin's.

    Free-running, how close the run comes depends on whether the machine kept the agents'
    rate. Where they skipped less than ``KEPT_UP`` of their ticks the twin's bounds hold;
    where they skipped more (nine agents at 50 Hz need the whole of this 2-core machine on a
    slow day: 0.15-0.17 of a core each), the observers' transient lags the twin's (13 runs of
    one such day: η̂ up to 0.069-0.144 of its scale from the twin, 0.015-0.050 in the last
    3 s; tracking 0.4-1.5 m above the twin's at the end, with 5.5-18.6 % of the ticks
    skipped), and only bounds that a wrong observer or law would break still apply: η̂
    within a quarter of its scale, a tenth in the last 3 s (in lockstep: a thousandth), the
    tracking error within the 3 m docs/development.md gives for a machine's stalls."""
    result, _, _ = live
    run = result.run
    t_end = T_END[result.variant]
    lockstep = result.clock == "vehicle"
    # free-running, the twin skips the ticks each follower skipped (in lockstep none is)
    stalls = skipped_ticks(mission, result.out_dir / "agents")
    assert not (lockstep and stalls), stalls[:5]
    twin = simulate_sampled(mission, paper_design, t_end=t_end,
                            initial_states=initial_states(mission, run),
                            hold_s=None if lockstep else FREE_RUNNING_HOLD_S, agent_stalls=stalls)
    # free-running, runs of skipped ticks longer than the merge's 3-tick gap are left empty
    assert np.isfinite(run.y).all(axis=2).mean() > (0.99 if lockstep else 0.85)
    skipped = skipped_fraction(result.loop)
    kept_up = lockstep or skipped < KEPT_UP
    assert lockstep or skipped < FLOWN, f"{skipped:.1%} of the ticks skipped: not flown at 50 Hz"
    eta_scale = np.nanmax(np.linalg.norm(twin.eta, axis=2))
    deviation = np.linalg.norm(run.eta - twin.eta, axis=2)
    eta_dev = np.nanmax(deviation)
    eta_end = np.nanmax(deviation[run.t >= t_end - 3])
    so = run.state_observer_error()
    last = (run.t >= t_end - 3) & np.isfinite(run.tracking_error()).any(axis=1)
    te_live = np.nanmedian(np.nanmax(run.tracking_error()[last], axis=1))
    te_twin = np.nanmedian(np.nanmax(twin.tracking_error()[last], axis=1))
    print(f"{result.variant}: eta {eta_dev / eta_scale:.4f} of scale ({eta_end / eta_scale:.4f} "
          f"in the last 3 s), state observer {np.nanmax(so[run.t >= t_end - 3]):.4f}, tracking "
          f"{te_live:.4f} (twin {te_twin:.4f}); {skipped:.1%} of the ticks skipped "
          f"({len(stalls)} runs of them, flown by the twin too)"
          + ("" if kept_up else ": the machine did not keep up, the bounds of a slow machine"))
    if lockstep:
        assert eta_dev < 0.015 * eta_scale, (eta_dev, eta_scale)
        end = np.linalg.norm(run.eta[-1] - twin.eta[-1], axis=1)
        assert np.nanmax(end) < 1e-3 * eta_scale, end
    elif kept_up:
        # the largest deviation comes in the first 0.2 s, where eta grows fastest and a
        # neighbour's state now and then arrives after the next sample (then two ticks old);
        # without a stall at the start, around 3 s (0.022-0.030 of the scale here)
        assert eta_dev < 0.06 * eta_scale, (eta_dev, eta_scale)
    else:
        assert eta_dev < 0.25 * eta_scale and eta_end < 0.1 * eta_scale, \
            (eta_dev / eta_scale, eta_end / eta_scale, skipped)
    assert np.nanmax(so[run.t >= t_end - 3]) < (0.01 if lockstep else 0.1) * np.nanmax(so[run.t <= 2.0])
    if lockstep:
        assert abs(te_live - te_twin) < 0.01, (te_live, te_twin)
    else:  # the host's stalls add error (docs/performance.md: 0.17-3.2 m at the end of the free-running demo here)
        assert -0.5 < te_live - te_twin < (1.0 if kept_up else 3.0), (te_live, te_twin, skipped)


@pytest.mark.parametrize("live", ["vehicle", "hosted"], indirect=True)
def test_in_lockstep_the_live_run_meets_the_fidelity_criteria(live, mission):
    """The issue's criteria, on what the vehicles did: final tracking error within 0.1 m,
    the band held all the time, no violations, observers converged (``gfmav demo``'s check).
    Free-running, this machine's stalls cost more than 0.1 m (docs/live-system.md, two clocks)."""
    from gfmav.runtime.cli import fidelity

    result, _, _ = live
    assert result.clock == "vehicle"
    summary = metrics(result.run)
    assert fidelity(summary, mission) == [], summary


def test_the_run_is_recorded_and_reported(live, tmp_path):
    from gfmav.record import read_run, write_run
    from gfmav.report import report

    result, _, _ = live
    path = write_run(result.run, tmp_path / "run.mcap")
    back = read_run(path)
    np.testing.assert_array_equal(back.y, result.run.y)
    rep = report(path, out_dir=tmp_path / "fig")
    assert rep["metrics"]["groups"] == metrics(result.run)["groups"]
    assert len(rep["figures"]) == 7
    json.dumps(rep["metrics"])


def test_monitor_snapshot_of_the_running_mission(live, mission):
    result, _, snapshots = live
    assert snapshots, "gfmav monitor --once --json gave no snapshot"
    snap = snapshots[0]
    agents = snap["agents"]
    assert set(agents) == {a.id for a in mission.agents}
    for a in mission.agents:
        got = agents[a.id]
        assert got["status"] == "live" and not got["silent"], (a.id, got)
        assert got["role"] == a.role and got["group"] == a.group
        assert got["mode"] == "OFFBOARD" and got["armed"]
        # taken at the start, over the first few ticks: a late first tick (then on time
        # again) gives more than the nominal rate, a stall less
        assert got["loop_rate_hz"] is not None \
            and 5.0 < got["loop_rate_hz"] < 2 * mission.rate_hz * SPEEDUP[result.variant]
    for f in mission.followers:
        assert agents[f.id]["tracking_error_m"] is not None
    # all followers in range of each other: lambda2 of the 4-ring is 2, of the triangle 3
    assert snap["groups"]["1"]["lambda2"] == pytest.approx(2.0, abs=1e-6)
    assert snap["groups"]["2"]["lambda2"] == pytest.approx(3.0, abs=1e-6)
    # the distances it shows are the run's at about that time (the first seconds)
    run = result.run
    window = run.t < 3.0
    gp = run.group_pairs("2")
    D = np.linalg.norm(run.y[:, gp[:, 0]] - run.y[:, gp[:, 1]], axis=2)[window]
    assert np.nanmin(D) - 0.5 <= snap["groups"]["2"]["min_distance"] <= np.nanmax(D) + 0.5
    assert snap["malformed"] == 0
