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
