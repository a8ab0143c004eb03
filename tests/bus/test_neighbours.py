import threading
import time

import pytest

from gfmav.bus.keys import state_key
from gfmav.bus.neighbours import DEFAULT_MAX_AGE_S, INBOX_LEN, NeighbourTable, StatePublisher
from gfmav.bus.payload import PayloadError, ReadyMsg, StateMsg, decode, encode
from gfmav.bus.session import open_session

from .conftest import FakeClock, loopback, wait_until

MISSION = "t1"


def _state(agent="b", seq=0, y=(1.0, 2.0), yhat=(0.5, 0.5), **kw):
    return StateMsg(agent=agent, seq=seq, stamp_s=0.1 * seq, wall_s=1.7e9, y=y, yhat=yhat, **kw)


def _one_by_one(table, sends, agent="b"):
    """Each of ``sends``, then wait until the table has received it (a burst of a DROP
    publisher's samples may lose some on a busy machine; the table's counting is tested
    here, not the link)."""
    for i, send in enumerate(sends):
        before = table.stats()[agent].received
        send()
        wait_until(lambda before=before: table.stats()[agent].received == before + 1,
                   timeout_s=10.0, what=f"arrival {i + 1} of {len(sends)}")


def _publish_when_matched(publisher, msg):
    wait_until(lambda: publisher.matched, what="a subscriber matching the publisher")
    publisher.publish(msg)


def test_published_state_arrives_in_the_neighbour_table(mesh):
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"]) as table, StatePublisher(b, MISSION, "b") as pub:
        msg = _state(seq=5, leader=True)
        _publish_when_matched(pub, msg)
        wait_until(lambda: "b" in table.snapshot(), what="b's state in the table")
        seen = table.snapshot()["b"]
        assert seen.msg == msg
        assert seen.y == (1.0, 2.0) and seen.yhat == (0.5, 0.5)
        assert 0.0 <= seen.age_s <= DEFAULT_MAX_AGE_S
        assert table.stats()["b"].last_seq == 5


def test_three_peers_each_see_the_two_others(mesh):
    sessions = mesh(3)
    names = ["a", "b", "c"]
    tables = [
        NeighbourTable(s, MISSION, [n for n in names if n != me])
        for s, me in zip(sessions, names, strict=True)
    ]
    pubs = [StatePublisher(s, MISSION, n) for s, n in zip(sessions, names, strict=True)]
    # Matching says one subscriber is known, not all three: publish until all have heard.
    expected = {me: {n for n in names if n != me} for me in names}
    seq = 0

    def everyone_heard_everyone():
        nonlocal seq
        seq += 1
        for k, pub in enumerate(pubs):
            pub.publish(_state(agent=names[k], seq=seq, y=(float(k), 0.0)))
        return all(set(t.ages()) == expected[me] for t, me in zip(tables, names, strict=True))

    wait_until(everyone_heard_everyone, what="every agent hearing the two others")
    for table, me in zip(tables, names, strict=True):
        assert {n: nb.y[0] for n, nb in table.snapshot().items()} == {
            n: float(names.index(n)) for n in expected[me]
        }
    for table in tables:
        table.close()


def test_state_older_than_max_age_is_dropped_from_snapshots(mesh):
    a, b = mesh(2)
    clock = FakeClock(100.0)
    with (
        NeighbourTable(a, MISSION, ["b"], clock=clock) as table,
        StatePublisher(b, MISSION, "b") as pub,
    ):
        _publish_when_matched(pub, _state())
        wait_until(lambda: "b" in table.snapshot(), what="b's state in the table")
        assert table.snapshot(now=100.0 + DEFAULT_MAX_AGE_S)["b"].age_s == DEFAULT_MAX_AGE_S
        assert "b" not in table.snapshot(now=100.0 + DEFAULT_MAX_AGE_S + 1e-6)
        clock.t = 101.0
        assert table.snapshot() == {}
        assert table.ages() == {"b": pytest.approx(1.0)}
        # A fresh message brings the neighbour back.
        pub.publish(_state(seq=1))
        wait_until(lambda: "b" in table.snapshot(), what="b back in the table")
        assert table.snapshot()["b"].received_s == 101.0


def test_on_a_lockstep_clock_a_recent_stamp_keeps_a_state_fresh_however_long_real_time_took(mesh):
    """A lockstep clock waits for the slowest tick: real time between two ticks says nothing
    about a neighbour (0.77 s from a 100-agent host's first tick to its second, and every
    follower had left its leader out). Its stamp does; a silent neighbour goes stale once the
    mission's time moves on."""
    a, b = mesh(2)
    clock = FakeClock(100.0)
    with (
        NeighbourTable(a, MISSION, ["b"], clock=clock) as table,
        StatePublisher(b, MISSION, "b") as pub,
    ):
        _publish_when_matched(pub, _state(seq=3))  # stamped 0.3 s
        wait_until(lambda: "b" in table.snapshot(), what="b's state in the table")
        late = 100.0 + 2.0  # two seconds of real time later
        assert "b" not in table.snapshot(now=late, mission_now_s=0.32)
        got = table.snapshot(now=late, mission_now_s=0.32, fresh_by_stamp=True)
        assert got["b"].msg.seq == 3 and got["b"].age_s == pytest.approx(2.0)
        edge = 0.3 + DEFAULT_MAX_AGE_S
        assert "b" in table.snapshot(now=late, mission_now_s=edge, fresh_by_stamp=True)
        assert "b" not in table.snapshot(now=late, mission_now_s=edge + 1e-6, fresh_by_stamp=True)
        # fresh in real time, it stays so whatever its stamp (a degraded neighbour's stamp
        # stays at its last measurement while it publishes every tick)
        assert "b" in table.snapshot(now=100.1, mission_now_s=5.0, fresh_by_stamp=True)
        # without the receiver's mission time there is nothing to judge the stamp against
        assert "b" not in table.snapshot(now=late, fresh_by_stamp=True)

def test_custom_max_age(mesh):
    a, b = mesh(2)
    clock = FakeClock(0.0)
    with NeighbourTable(a, MISSION, ["b"], max_age_s=0.05, clock=clock) as table:
        with StatePublisher(b, MISSION, "b") as pub:
            _publish_when_matched(pub, _state())
            wait_until(lambda: table.ages() == {"b": 0.0}, what="b heard")
            assert "b" in table.snapshot(now=0.05)
            assert "b" not in table.snapshot(now=0.051)


def test_malformed_payloads_are_counted_and_do_not_stop_the_table(mesh):
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"], dim=2) as table, StatePublisher(b, MISSION, "b") as pub:
        wait_until(lambda: pub.matched, what="matching subscriber")
        key = state_key(MISSION, "b")
        bad = [
            b"",
            b"garbage",
            b"GF\x09\x01" + bytes(40),
            encode(_state())[:-3],
            encode(_state(agent="c")),  # another agent's state on b's key
            encode(ReadyMsg(agent="b", ready=True, start_epoch_s=1.0)),  # wrong kind
            encode(_state(y=(1.0, 2.0, 3.0), yhat=(0.0, 0.0, 0.0))),  # wrong dimension
        ]
        # one at a time, each once the one before has arrived: a burst can overflow a link
        # queue on a busy machine (CongestionControl.DROP), and a publisher's priority
        # (DATA_HIGH) can overtake a plain put's
        sends = [lambda data=data: b.put(key, data) for data in bad]
        _one_by_one(table, sends + [lambda: pub.publish(_state(seq=1))])
        stats = table.stats()["b"]
        assert stats.malformed == len(bad)
        assert stats.received == len(bad) + 1
        assert "dimension 3" in stats.last_error
        assert table.snapshot()["b"].msg.seq == 1


def test_a_delete_on_the_key_is_not_counted_as_malformed(mesh):
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"]) as table, StatePublisher(b, MISSION, "b") as pub:
        wait_until(lambda: pub.matched, what="matching subscriber")
        b.delete(state_key(MISSION, "b"))
        pub.publish(_state(seq=1))
        wait_until(lambda: "b" in table.snapshot(), what="b's state")
        assert table.stats()["b"].malformed == 0


def test_sequence_gaps_duplicates_and_restarts_are_counted(mesh):
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"]) as table, StatePublisher(b, MISSION, "b") as pub:
        wait_until(lambda: pub.matched, what="matching subscriber")
        sequence = (1, 2, 6, 6, 7, 0, 1, 2**32 - 2, 2**32 - 1, 0, 2)
        _one_by_one(table, [lambda seq=seq: pub.publish(_state(seq=seq)) for seq in sequence])
        stats = table.stats()["b"]
        assert stats.lost == 3 + 1  # 2 -> 6, and 0 -> 2 after wrapping past 2**32 - 1
        assert stats.duplicates == 1  # 6, 6
        assert stats.restarts == 2  # 7 -> 0, and 1 -> 2**32 - 2 (a jump back modulo 2**32)
        assert stats.last_seq == 2


def test_inbox_is_bounded_and_overflow_shows_as_lost(mesh):
    a, b = mesh(2)
    raw_seqs = set()
    with NeighbourTable(a, MISSION, ["b"]) as table, StatePublisher(b, MISSION, "b") as pub:
        raw = a.declare_subscriber(
            state_key(MISSION, "b"), lambda s: raw_seqs.add(decode(s.payload.to_bytes()).seq)
        )
        _publish_when_matched(pub, _state(seq=0))
        wait_until(lambda: table.stats()["b"].received == 1, what="first state")
        last = 4 * INBOX_LEN
        for seq in range(1, last + 1):
            pub.publish(_state(seq=seq))

        again = [time.monotonic()]

        def last_arrived():
            # Congestion control DROP may drop any of the burst, the last one included: sent
            # again now and then (every poll would flood a slow link with it)
            if last not in raw_seqs and time.monotonic() - again[0] > 0.05:
                pub.publish(_state(seq=last))
                again[0] = time.monotonic()
            return last in raw_seqs

        # nothing reads the table until the burst is over (the table's subscriber gets each
        # sample next to the raw one), so one read drains one inbox's worth
        wait_until(last_arrived, what="the last state at a raw subscriber")
        time.sleep(0.2)
        stats = table.stats()["b"]
        assert stats.last_seq == last
        assert stats.malformed == 0
        assert stats.received <= INBOX_LEN + 16  # bounded, far below the 257 published
        assert stats.lost + (stats.received - 1 - stats.duplicates) == last
        raw.undeclare()


def test_agents_not_followed_are_ignored(mesh):
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"]) as table:
        with StatePublisher(b, MISSION, "x") as other, StatePublisher(b, MISSION, "b") as pub:
            assert not other.matched
            other.publish(_state(agent="x"))
            _publish_when_matched(pub, _state())
            wait_until(lambda: "b" in table.snapshot(), what="b's state")
            assert set(table.snapshot()) == {"b"} and set(table.stats()) == {"b"}


def test_publisher_refuses_another_agents_message(mesh):
    (a,) = mesh(1)
    with StatePublisher(a, MISSION, "b") as pub:
        with pytest.raises(PayloadError, match="key of 'b'"):
            pub.publish(_state(agent="c"))
        with pytest.raises(PayloadError, match="not ReadyMsg"):
            pub.publish(ReadyMsg(agent="b", ready=True, start_epoch_s=0.0))


def test_table_refuses_non_positive_max_age(mesh):
    (a,) = mesh(1)
    with pytest.raises(ValueError, match="max_age_s"):
        NeighbourTable(a, MISSION, ["b"], max_age_s=0.0)


def test_table_survives_its_session_closing(mesh):
    a, b = mesh(2)
    table = NeighbourTable(a, MISSION, ["b"])
    a.close()
    assert table.snapshot() == {}
    table.close()
    table.close()


def test_callback_runs_on_zenoh_thread_and_only_queues(mesh, monkeypatch):
    """Decoding happens in snapshot(), on the caller's thread, not in the callback."""
    import gfmav.bus.neighbours as neighbours

    decoded_on = []
    real_decode = neighbours.decode

    def spy(data):
        decoded_on.append(threading.current_thread())
        return real_decode(data)

    monkeypatch.setattr(neighbours, "decode", spy)
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"]) as table, StatePublisher(b, MISSION, "b") as pub:
        _publish_when_matched(pub, _state())
        wait_until(lambda: len(table._inbox["b"]) == 1, what="a queued payload")
        assert decoded_on == []
        assert "b" in table.snapshot()
        assert decoded_on == [threading.current_thread()]


def test_sessions_in_client_mode_meet_through_a_router():
    router_endpoint = loopback()
    with (
        open_session(listen=[router_endpoint], mode="router"),
        open_session(connect=[router_endpoint], mode="client") as a,
        open_session(connect=[router_endpoint], mode="client") as b,
        NeighbourTable(a, MISSION, ["b"]) as table,
        StatePublisher(b, MISSION, "b") as pub,
    ):
        _publish_when_matched(pub, _state())
        wait_until(lambda: "b" in table.snapshot(), what="b's state through the router")


def test_a_snapshot_before_a_stamp_gives_the_previous_tick_when_the_latest_is_newer(mesh):
    a, b = mesh(2)
    with NeighbourTable(a, MISSION, ["b"]) as table, StatePublisher(b, MISSION, "b") as pub:
        wait_until(lambda: pub.matched, what="matching subscriber")
        pub.publish(_state(seq=1))          # stamp 0.1
        wait_until(lambda: "b" in table.snapshot(), what="b's first state")
        assert table.snapshot(before_stamp_s=0.15)["b"].msg.seq == 1
        assert table.snapshot(before_stamp_s=0.05)["b"].msg.seq == 1  # nothing older: the latest
        pub.publish(_state(seq=2))          # stamp 0.2: b ticked before us
        wait_until(lambda: table.snapshot()["b"].msg.seq == 2, what="b's second state")
        assert table.snapshot(before_stamp_s=0.15)["b"].msg.seq == 1
        assert table.snapshot(before_stamp_s=0.25)["b"].msg.seq == 2
        assert table.snapshot()["b"].msg.seq == 2
