"""A process hosting many agents: one session, its agents' states handed over in the process,
the others' through one remote-only subscriber (``StateFeed``), over real Zenoh on loopback."""

import threading

from gfmav.bus.keys import all_state_key
from gfmav.bus.neighbours import NeighbourTable, StateFeed, StatePublisher
from gfmav.bus.payload import StateMsg, decode

from .conftest import wait_until

MISSION = "t1"


def _state(agent, seq):
    return StateMsg(agent=agent, seq=seq, stamp_s=0.1 * seq, wall_s=1.7e9, y=(float(seq), 1.0),
                    yhat=(0.5, 0.5), vel=(0.1, 0.2), eta=(1.0, 2.0, 3.0, 4.0))


def test_hosted_states_arrive_once_in_process_and_remote_ones_through_zenoh(mesh):
    host, other = mesh(2)
    feed = StateFeed(host, MISSION)
    # hosted agents a and b; c is an agent of another process
    pub_a = StatePublisher(host, MISSION, "a", feed=feed)
    pub_b = StatePublisher(host, MISSION, "b", feed=feed)
    pub_c = StatePublisher(other, MISSION, "c")
    table_b = NeighbourTable(host, MISSION, ["a", "c"], feed=feed)
    # what the rest of the bus sees: every hosted agent on its own key
    seen_outside: list[StateMsg] = []
    outside = other.declare_subscriber(all_state_key(MISSION),
                                       lambda s: seen_outside.append(decode(s.payload.to_bytes())))
    wait_until(lambda: pub_c.matched and pub_a.matched, what="publishers matched")
    threads: set[int] = set()
    table_b._clock = lambda: (threads.add(threading.get_ident()), 0.0)[1]  # where arrivals land
    for k in range(1, 6):
        pub_a.publish(_state("a", k))
        pub_b.publish(_state("b", k))
    # a's five states were handed over in the publishing thread, before publish returned
    assert threads == {threading.get_ident()}
    # so an agent whose neighbours are all hosted here never waits for one of their states
    assert feed.hosts(["a", "b"]) and feed.hosts([])
    assert not feed.hosts(["a", "c"])
    assert table_b.stats()["a"].received == 5
    assert table_b.snapshot(0.0)["a"].msg == _state("a", 5)
    # c's come from the other session through Zenoh
    seq = 0

    def c_heard():
        nonlocal seq
        seq += 1
        pub_c.publish(_state("c", seq))
        return "c" in table_b.snapshot(0.0)

    wait_until(c_heard, what="c's state in b's table")
    # no hosted state came a second time through Zenoh (the subscriber takes remote puts only)
    st = table_b.stats()["a"]
    assert (st.received, st.duplicates, st.lost) == (5, 0, 0)
    # and the rest of the bus hears the hosted agents on their keys, each state once
    k = 5

    def outside_heard():
        nonlocal k
        k += 1
        pub_a.publish(_state("a", k))
        pub_b.publish(_state("b", k))
        return {m.agent for m in seen_outside} >= {"a", "b"}

    wait_until(outside_heard, what="the other session hearing a and b")
    seqs = [m.seq for m in seen_outside if m.agent == "a"]
    assert len(seqs) == len(set(seqs))
    st = table_b.stats()["a"]
    assert (st.received, st.duplicates, st.lost) == (k, 0, 0)
    outside.undeclare()
    feed.close()


def test_a_hosted_table_injects_loss_on_the_in_process_path_as_on_the_network(mesh):
    (host,) = mesh(1)
    feed = StateFeed(host, MISSION)
    pub = StatePublisher(host, MISSION, "a", feed=feed)
    table = NeighbourTable(host, MISSION, ["a"], feed=feed, loss=0.5, loss_seed="x")
    for k in range(1, 401):
        pub.publish(_state("a", k))
        if k % 20 == 0:
            table.snapshot()  # drains the bounded inbox
    st = table.stats()["a"]
    assert st.dropped + st.received == 400
    assert 150 < st.dropped < 250
    table.close()
    pub.publish(_state("a", 401))  # after close: nothing is delivered to it
    assert table.stats()["a"].dropped + table.stats()["a"].received == 400
    feed.close()
