"""The vehicle client's boot-time offset: the smallest of the latest receive delays, kept in
constant time per sample, against the minimum taken over the window each time."""

from collections import deque

import numpy as np

from gfmav.runtime.vehicle import _WindowMin


def test_the_window_minimum_equals_the_minimum_over_the_latest_n_values():
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 200):
        w, ref = _WindowMin(n), deque(maxlen=n)
        # drift up and down, repeats, and sudden drops: what receive delays do
        values = np.concatenate([rng.normal(size=500).cumsum(), np.full(50, 1.0),
                                 rng.integers(0, 3, 300).astype(float)])
        for v in values:
            w.append(float(v))
            ref.append(float(v))
            assert w.min() == min(ref)
        w.clear()
        assert not w
        w.append(5.0)
        assert w and w.min() == 5.0
