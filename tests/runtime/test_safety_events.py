"""An agent counts a pair once when it leaves the safety band (and again after it came back),
from the distances its core's fields measured or, without them, from its partners' states."""

from __future__ import annotations

import numpy as np
import pytest

from gfmav.core.sampled import Peer
from gfmav.runtime.agent import AgentOptions, AgentProcess


def _peer(y, vel=(0.0, 0.0), stamp_s=0.0):
    return Peer(y=np.array(y, float), vel=np.array(vel, float), eta=None,
                yhat=np.array(y, float), stamp_s=stamp_s)


@pytest.fixture
def agent(mission, paper_design):
    lines = []
    a = AgentProcess(mission, mission.followers[0].id, AgentOptions(), log=lines.append,
                     d=paper_design)
    return a, lines


@pytest.mark.parametrize("from_core", [True, False])
def test_a_pair_counts_once_per_excursion_out_of_the_band(agent, mission, from_core):
    a, lines = agent
    s = mission.safety.params
    y = np.zeros(2)
    # partner "2" moves in from 10 m at 1 m/s (its state 0.5 s old), "3" stays at 20 m
    path = [10.0, 3.0, s.D_CA_min - 0.1, s.D_CA_min - 0.3, 2.0, s.D_CA_min / 2, 5.0]
    counts, nearest = [], []
    for x in path:
        t = 1.0
        others = [("2", _peer([x - 0.5, 0.0], vel=(1.0, 0.0), stamp_s=t - 0.5)),
                  ("3", _peer([0.0, 20.0], stamp_s=t))]
        dist = np.array([x, 20.0]) if from_core else None
        a._count_events(y, others, t, dist)
        counts.append(a.safety_events)
        nearest.append(a._nearest)
    assert counts == [0, 0, 1, 1, 1, 2, 2]
    np.testing.assert_allclose(nearest, path, rtol=1e-12)
    said = [ln for ln in lines if "safety event" in ln]
    assert len(said) == 2 and all("distance to 2 " in ln for ln in said), said
    # the far side of the band counts as well
    a._count_events(y, [("3", _peer([0.0, s.D_CM_max + 1.0]))], 1.0,
                    np.array([s.D_CM_max + 1.0]) if from_core else None)
    assert a.safety_events == 3
    a._count_events(y, [], 1.0, None)
    assert a._nearest is None
