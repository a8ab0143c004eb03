"""A tick's row in the agent's log: read back exactly, non-finite values kept as json keeps
them (a diverged controller's row is what the log is read for)."""

from __future__ import annotations

import json
import math

import numpy as np

from gfmav.runtime.publishing import _tick_line


def _row(rng):
    vec = lambda n: (rng.normal(size=n) * 10.0 ** rng.integers(-12, 12, size=n)).tolist()  # noqa: E731
    return {"k": 7, "t": 0.14000000000000001, "y": vec(2), "v": vec(2), "xhat": vec(4),
            "eta": vec(4), "u": vec(2), "u_sent": vec(2), "F": vec(2), "h": vec(4),
            "x": None, "alt": 9.984578878646, "x0_leader": vec(4), "clipped": False,
            "sample_age_ms": 0.0, "lead_ms": 1.5, "missing": ["3"], "degraded_peers": [],
            "compute_ms": 0.9512729993730318, "late_ms": 2.65, "wall": 1797499576.2976015}


def test_rows_read_back_exactly():
    rng = np.random.default_rng(11)
    for _ in range(300):
        row = _row(rng)
        line = _tick_line(row)
        assert line.endswith("\n") and line.count("\n") == 1
        assert json.loads(line) == row  # every float bit for bit


def test_non_finite_values_and_numpy_scalars_are_kept():
    rng = np.random.default_rng(12)
    for key, value in [("u", [math.nan, 1.0]), ("F", [0.5, -math.inf]), ("late_ms", math.inf),
                       ("alt", np.float64(math.nan)), ("y", [1e308, 1e308])]:
        row = _row(rng)
        row[key] = value
        back = json.loads(_tick_line(row))
        got, want = np.asarray(back[key], float), np.asarray(value, float)
        np.testing.assert_array_equal(got, want)  # NaN where NaN, not null
    row = _row(rng)
    row["alt"] = np.float64(3.25)
    assert json.loads(_tick_line(row))["alt"] == 3.25
