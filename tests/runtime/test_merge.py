"""Putting agents' tick logs on the mission's grid (``gfmav.runtime.supervisor._on_grid``)."""

from __future__ import annotations

import numpy as np

from gfmav.runtime.supervisor import _on_grid


def test_ticks_on_the_grid_are_taken_as_they_are_including_the_first():
    grid = np.arange(6) * 0.02
    vals = np.arange(6, dtype=float)[:, None] * 10.0
    out = _on_grid(grid, grid.copy(), vals, 0.06)
    np.testing.assert_array_equal(out, vals)


def test_staggered_ticks_are_interpolated_and_gaps_stay_empty():
    grid = np.arange(9) * 0.02
    t = np.array([0.005, 0.025, 0.045, 0.145])      # a 100 ms gap after 0.045
    vals = 2.0 * t[:, None] + 1.0                    # linear: interpolation is exact
    out = _on_grid(grid, t, vals, 0.06)
    np.testing.assert_allclose(out[1:3, 0], 2.0 * grid[1:3] + 1.0)
    assert out[0, 0] == vals[0, 0]                   # before the first tick: that tick
    assert np.isnan(out[3:8, 0]).all()               # inside the gap: nothing invented
    assert np.isnan(out[8, 0])                       # after the last tick: nothing


def test_a_last_tick_a_rounding_before_the_grids_end_is_taken():
    """On the vehicles' clock a tick's time is a difference of clock readings: a run's tick
    at 4 s was logged at 3.9999999999999982 s (every agent's, so a lockstep run's last grid
    row was empty, and a CI run's comparison with its twin at the end all NaN)."""
    grid = np.arange(201) * 0.02
    t = grid.copy()
    t[-1] = 3.9999999999999982
    vals = t[:, None] * 3.0
    out = _on_grid(grid, t, vals, 0.06)
    assert out[-1, 0] == vals[-1, 0]
    # a grid point a tick beyond the last tick is still empty
    assert np.isnan(_on_grid(np.append(grid, 4.02), t, vals, 0.06)[-1, 0])


def test_a_twin_of_a_run_that_stalled_starts_from_each_first_tick_and_skips_its_ticks(
        mission, paper_design, tmp_path):
    """Free-running, a follower whose loop stalled at the start ticks first a few ticks late,
    and one that stalled later skips ticks: its twin starts each follower from the state of
    its first tick and skips the ticks its log lacks (``agent_stalls``)."""
    import json

    from gfmav.runtime.cli import initial_states
    from gfmav.runtime.supervisor import merge_logs
    from tests.runtime.machine import skipped_ticks

    dt = 1.0 / mission.rate_hz
    late = {0: [3, 4, 5, 6, 7, 8, 9, 10], 1: [0, 1, 2, 6, 7, 8, 9, 10]}  # stalled: 0-2, 3-5
    logs = tmp_path / "agents"
    logs.mkdir()
    states = {}
    for i, a in enumerate(mission.followers):
        n = a.vehicle.model.n
        with open(logs / f"{a.id}.jsonl", "w") as f:
            for k in late.get(i, range(11)):
                x = [float(i), 0.0, 10.0 + k, 0.0][:n]
                states.setdefault(i, x)
                f.write(json.dumps({"k": k, "t": k * dt + 0.003, "y": [x[0], x[2]], "x": x,
                                    "alt": 30.0}) + "\n")
            f.write(json.dumps({"summary": {}, "agent": a.id}) + "\n")
    run = merge_logs(mission, paper_design, logs, 10 * dt, True)
    assert np.isnan(run.x[0, 0]).all()          # the grid has nothing before its first tick
    start = initial_states(mission, run)
    np.testing.assert_array_equal(start[0], states[0])          # its first tick's state
    np.testing.assert_array_equal(start[2], states[2])
    assert skipped_ticks(mission, logs) == ((0, 0.0, 3 * dt), (1, 3 * dt, 3 * dt))
