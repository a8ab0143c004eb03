"""States that decode but cannot be true are refused at the receiver: huge or far values, a
position that jumps faster than the sender flies, stamps from the future, sequence jumps."""

import math

import pytest

from gfmav.bus.neighbours import NeighbourTable, StatePublisher
from gfmav.bus.payload import StateMsg
from gfmav.bus.plausibility import Plausibility, for_mission
from gfmav.mission import load_mission

from .conftest import wait_until

P = Plausibility(speed_m_s=10.0, area_m=1000.0)


def _s(seq, t, y, vel=(0.0, 0.0), yhat=None, eta=None):
    return StateMsg(agent="b", seq=seq, stamp_s=t, wall_s=1.7e9, y=y, yhat=yhat or y, vel=vel,
                    eta=eta or (y[0], vel[0], y[1], vel[1]))


@pytest.mark.parametrize("msg,why", [
    (_s(2, 0.02, (1e300, 0.0)), "beyond the area"),
    (_s(2, 0.02, (0.0, 0.0), vel=(40.0, 0.0)), "above the sender's limit"),
    (_s(2, 0.02, (0.0, 0.0), yhat=(0.0, 5e3)), "beyond the area"),
    (_s(2, 0.02, (0.0, 0.0), eta=(0.0, 0.0, 1e300, 0.0)), "eta_hat"),
    (_s(2, 0.02, (20.0, 0.0)), "more than its speed allows"),
    (_s(2, 9.0, (0.0, 0.0)), "ahead of the mission clock"),
    (_s(2 + 50_000, 0.02, (0.0, 0.0)), "sequence number jumped"),
])
def test_impossible_successors_are_refused_with_a_reason(msg, why):
    prev = _s(1, 0.0, (0.0, 0.0))
    assert why in P.refusal(msg, prev, mission_now_s=0.02)


def test_possible_successors_pass_and_a_long_gap_allows_a_long_way():
    prev = _s(1, 0.0, (0.0, 0.0))
    assert P.refusal(_s(2, 0.02, (0.1, 0.1)), prev, 0.02) is None
    assert P.refusal(_s(300, 6.0, (55.0, 0.0)), prev, 6.0) is None   # silent 6 s, 9 m/s
    assert P.refusal(_s(2, 0.02, (0.0, 0.0)), None, None) is None


def test_one_message_checked_by_several_receivers_gets_each_ones_verdict():
    """A process's followers share each state message, and what a message is alone is
    judged once for all of them: per sender's bounds, never another sender's."""
    prev = _s(1, 0.0, (0.0, 0.0))
    fast = _s(2, 0.02, (0.0, 0.0), vel=(12.0, 0.0))  # 1.2x a 10 m/s limit: possible
    slow = Plausibility(speed_m_s=5.0, area_m=1000.0)  # 1.5 x 5 = 7.5 m/s: impossible
    for _ in range(3):
        assert P.refusal(fast, prev, 0.02) is None
        assert "above the sender's limit" in slow.refusal(fast, prev, 0.02)
        assert Plausibility(speed_m_s=10.0, area_m=1000.0).refusal(fast, prev, 0.02) is None
    # the verdict alone is shared; what depends on the previous state is each receiver's
    assert "more than its speed allows" in P.refusal(fast, _s(1, 0.0, (30.0, 0.0)), 0.02)


def test_the_default_mission_bounds_cover_its_own_flight():
    m = load_mission(None)
    b = for_mission(m, [a.id for a in m.agents])
    # leader 1 circles 50 m at 1 rad/s (50 m/s), group 1 adds 15 m/s
    assert b["L1"].speed_m_s >= 1.5 * math.hypot(50.0, 1.0)
    assert b["1"].speed_m_s >= 1.5 * 64.0
    assert b["1"].area_m > 1000.0


def test_a_forger_among_genuine_states_is_refused_and_counted(mesh):
    a, b = mesh(2)
    bounds = {"b": P}
    with NeighbourTable(a, "t1", ["b"], plausibility=bounds) as table, \
            StatePublisher(b, "t1", "b") as pub:
        wait_until(lambda: pub.matched, what="a subscriber")
        for k in range(1, 40):
            t = 0.02 * k
            pub.publish(_s(k, t, (0.1 * k, 0.0)))
            pub.publish(_s(k + 1, t, (0.1 * k + 20.0, 0.0)))   # the forger: shifted, seq + 1
            wait_until(lambda k=k: table.stats()["b"].received >= 2 * k, what="both arrivals")
            snap = table.snapshot(mission_now_s=t)
            assert snap["b"].y[0] == pytest.approx(0.1 * k)
        st = table.stats()["b"]
        assert st.refused == 39 and "more than its speed allows" in st.last_refusal
