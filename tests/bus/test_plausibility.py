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


def test_a_leaders_reference_is_the_missions_at_any_time_and_a_shifted_one_never_is():
    """The sustained forgeries of L1 (+20 m, a drift, +2 m: plausible jumps) were accepted once
    the time since the last accepted state made the jump fit the speed bound; every receiver
    knows L1's reference, x_0(t) = e^(A0 t) x_0(0), so none is accepted at any time."""
    import numpy as np
    import scipy.linalg as sla

    m = load_mission(None)
    b = for_mission(m, ["L1", "1"])["L1"]
    L1 = m.agent("L1")

    def genuine(t, shift=0.0):
        x0 = sla.expm(m.A0 * t) @ L1.x0  # a second method: scipy's expm
        x0[0] += shift
        y = tuple(m.C0 @ x0)
        return StateMsg(agent="L1", seq=int(t * 50) + 1, stamp_s=t, wall_s=1.7e9, y=y, yhat=y,
                        vel=tuple(m.C0 @ m.A0 @ x0), eta=tuple(x0), leader=True)

    last = genuine(0.0)
    for t in np.linspace(0.0, m.horizon_s, 41):
        assert b.refusal(genuine(t), last, t) is None, t
    for shift in (20.0, 2.0, 0.01):
        forged = genuine(12.0, shift)
        why = b.refusal(forged, genuine(11.98), 12.0)
        assert why is not None and "from the mission's x_0(t)" in why, (shift, why)
        # silent for 30 s: the speed bound (L1 flies 50 m/s) would take any of these
        assert "from the mission's x_0(t)" in b.refusal(genuine(42.0, shift), genuine(12.0), 42.0)


def test_a_follower_cannot_change_velocity_or_leave_its_path_faster_than_it_accelerates():
    A = Plausibility(speed_m_s=10.0, area_m=1000.0, accel_m_s2=4.0)
    prev = _s(1, 0.0, (0.0, 0.0), vel=(5.0, 0.0))
    # 0.1 s on: at most 0.4 + 1 m/s of velocity change, 0.02 + 2 m off the straight path
    assert A.refusal(_s(2, 0.1, (0.5, 0.0), vel=(5.3, 0.0)), prev, 0.1) is None
    assert "velocity changed" in A.refusal(_s(2, 0.1, (0.5, 0.0), vel=(3.0, 0.0)), prev, 0.1)
    assert "from where its velocity took it" in A.refusal(_s(2, 0.1, (0.5, 2.1), vel=(5.0, 0.0)),
                                                           prev, 0.1)
    # the speed bound alone takes that one (10 m/s * 0.1 s + 2 m): the acceleration does not
    assert P.refusal(_s(2, 0.1, (0.5, 2.1), vel=(5.0, 0.0)), prev, 0.1) is None
    # 2 s on: 8 m/s and 8 m of room
    assert A.refusal(_s(40, 2.0, (10.0, 7.0), vel=(5.0, 6.0)), prev, 2.0) is None


def test_the_default_mission_gives_leaders_their_reference_and_followers_their_acceleration():
    m = load_mission(None)
    b = for_mission(m, [a.id for a in m.agents])
    for a in m.agents:
        if a.is_leader:
            assert b[a.id].reference is not None and b[a.id].accel_m_s2 is None
        else:
            assert b[a.id].reference is None
            assert b[a.id].accel_m_s2 == pytest.approx(1.5 * a.vehicle.available_accel())
            assert b[a.id].accel_m_s2 > 0
