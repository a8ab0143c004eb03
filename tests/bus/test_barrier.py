import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import pytest

from gfmav.bus.barrier import BarrierError, StartBarrier
from gfmav.bus.keys import ready_key
from gfmav.bus.payload import ReadyMsg, encode
from gfmav.errors import GfmavError

from .conftest import wait_until

MISSION = "t4"
NAMES = ("a", "b", "c")


def _wait_all(barriers, timeout_s=10.0):
    with ThreadPoolExecutor(len(barriers)) as pool:
        return list(pool.map(lambda b: b.wait(timeout_s), barriers))


def test_three_agents_in_three_sessions_agree_on_the_latest_proposal(mesh):
    sessions = mesh(3)
    # Distinct, fixed clocks make the expected answer exact: max(1000 + k) + lead.
    barriers = [
        StartBarrier(s, MISSION, n, NAMES, clock=lambda k=k: 1000.0 + k, lead_s=2.0)
        for k, (s, n) in enumerate(zip(sessions, NAMES, strict=True))
    ]
    try:
        assert _wait_all(barriers) == [1004.0, 1004.0, 1004.0]
        assert [b.epoch_s for b in barriers] == [1004.0] * 3
    finally:
        for barrier in barriers:
            barrier.close()


def test_agents_arriving_at_different_times_agree_on_one_future_epoch(mesh):
    sessions = mesh(3)
    barriers = []
    try:
        with ThreadPoolExecutor(3) as pool:
            futures = []
            for session, name in zip(sessions, NAMES, strict=True):
                barrier = StartBarrier(session, MISSION, name, NAMES, lead_s=1.0, period_s=0.05)
                barriers.append(barrier)
                futures.append(pool.submit(barrier.wait, 10.0))
                # Stagger the arrivals: each later one proposes a later epoch.
                time.sleep(0.02)
            epochs = [f.result() for f in futures]
        assert len(set(epochs)) == 1
        assert epochs[0] == max(b.own_proposal_s for b in barriers)
        assert epochs[0] > time.time()
    finally:
        for barrier in barriers:
            barrier.close()


def test_timeout_names_the_missing_agents(mesh):
    (a,) = mesh(1)
    with StartBarrier(a, MISSION, "a", NAMES, period_s=0.02) as barrier:
        with pytest.raises(BarrierError, match="no ready message from b, c") as info:
            barrier.wait(0.2)
    assert isinstance(info.value, GfmavError)
    assert "\n" not in str(info.value)


def test_a_late_agent_with_a_later_proposal_does_not_change_an_agreed_epoch(mesh):
    a, b, c = mesh(3)
    expected = ("a", "b")
    with (
        StartBarrier(a, MISSION, "a", expected, clock=lambda: 10.0) as first,
        StartBarrier(b, MISSION, "b", expected, clock=lambda: 11.0) as second,
    ):
        assert _wait_all([first, second]) == [13.0, 13.0]
        # "b" starts again elsewhere, after the others agreed, and proposes a later start:
        # it hears the first "b" on its own key, and the others hear two b's
        with StartBarrier(c, MISSION, "b", expected, clock=lambda: 20.0, period_s=0.02) as late:
            with pytest.raises(BarrierError, match=r"on b's own key that it did not send "
                                                   r"\(own proposal 13\.000, its own 22\.000\)"):
                late.wait(2.0)
            wait_until(lambda: first.conflict is not None, what="a's conflict")
        assert first.epoch_s == second.epoch_s == 13.0
        assert "b's ready messages carry two own proposals (13.000 and 22.000)" in first.conflict
        assert "\n" not in first.conflict


def test_a_far_future_epoch_is_refused_and_counted_and_the_start_is_agreed(mesh):
    """A forged ready for b at 1e12 (the measured attack: every agent waited for it and
    exited 2) on a plain bus, before b arrives and while it runs."""
    a, b, forger = mesh(3)
    with StartBarrier(a, MISSION, "a", ("a", "b"), clock=lambda: 100.0, period_s=0.02) as first:
        as_b = _matched_publisher(forger, ready_key(MISSION, "b"))
        as_b.put(encode(ReadyMsg("b", True, 1e12)))
        wait_until(lambda: first.refused == 1, what="the refusal")
        with StartBarrier(b, MISSION, "b", ("a", "b"), clock=lambda: 101.0) as second:
            as_b.put(encode(ReadyMsg("b", True, 1e12)))
            assert _wait_all([first, second]) == [103.0, 103.0]
        # the second forgery may arrive after the agreement (a CI run: counted 1 when asked)
        wait_until(lambda: first.refused == 2, what="the second refusal")
        assert first.conflict is None
        assert "1000000000000.000" in first.last_refusal and "forgery" in first.last_refusal
        # 10 s beyond the clock plus the lead is still taken (clock offsets)
        as_b.put(encode(ReadyMsg("b", True, 111.9, own_s=111.9)))
        wait_until(lambda: first.conflict is not None, what="b's second own proposal")
        assert first.refused == 2


def test_a_mirrored_proposal_for_an_agent_not_there_yet_is_seen_when_it_arrives(mesh):
    """The measured split start: a forger mirrors the largest proposal on the keys of the
    agents still missing; the early ones agreed and flew, the late ones timed out. The early
    ones now learn of the conflict as soon as a late one speaks (before the start: they hold)."""
    a, b, c, forger = mesh(4)
    names = ("a", "b", "c")
    with StartBarrier(a, MISSION, "a", names, clock=lambda: 10.0, period_s=0.02) as first, \
            StartBarrier(b, MISSION, "b", names, clock=lambda: 11.0, period_s=0.02) as second:
        as_c = _matched_publisher(forger, ready_key(MISSION, "c"))
        with _putting(as_c, ReadyMsg("c", True, 13.0)):  # b's proposal, as c's own
            assert _wait_all([first, second]) == [13.0, 13.0]
            assert first.conflict is None
            with StartBarrier(c, MISSION, "c", names, clock=lambda: 12.0) as late:
                wait_until(lambda: first.conflict is not None and second.conflict is not None,
                           what="the conflict")
                with pytest.raises(BarrierError, match=r"on c's own key that it did not send "
                                                       r"\(own proposal 13\.000, its own 14"):
                    late.wait(2.0)
        assert "c's ready messages carry two own proposals (13.000 and 14.000)" in first.conflict


@contextmanager
def _putting(publisher, msg, period_s=0.02):
    """A forger that keeps putting ``msg`` (as the genuine agents put theirs)."""
    stop = threading.Event()

    def run():
        while not stop.wait(period_s):
            publisher.put(encode(msg))
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def _matched_publisher(session, key):
    publisher = session.declare_publisher(key)
    wait_until(lambda: publisher.matching_status.matching, what=f"a subscriber on {key}")
    return publisher


def test_unexpected_and_malformed_ready_messages_are_ignored(mesh):
    a, b = mesh(2)
    with StartBarrier(a, MISSION, "a", ("a", "b"), clock=lambda: 0.0, period_s=0.02) as barrier:
        as_b = _matched_publisher(b, ready_key(MISSION, "b"))
        as_z = _matched_publisher(b, ready_key(MISSION, "z"))
        as_b.put(b"not a payload")
        as_b.put(encode(ReadyMsg("z", True, 1e12)))  # another agent's name on b's key
        as_z.put(encode(ReadyMsg("z", True, 1e12)))  # an agent not expected
        wait_until(lambda: barrier.malformed == 2, what="two malformed ready messages")
        with pytest.raises(BarrierError, match="no ready message from b; ignored unexpected z"):
            barrier.wait(0.1)
        with StartBarrier(b, MISSION, "b", ("a", "b"), clock=lambda: 1.0) as other:
            assert _wait_all([barrier, other]) == [3.0, 3.0]


def test_an_agent_that_withdraws_is_waited_for_again(mesh):
    a, b = mesh(2)
    with StartBarrier(a, MISSION, "a", ("a", "b"), clock=lambda: 0.0, period_s=0.02) as barrier:
        as_b = _matched_publisher(b, ready_key(MISSION, "b"))
        # Below a's proposal of 2.0, so "a" cannot be done on this message.
        as_b.put(encode(ReadyMsg("b", True, 1.0)))
        with pytest.raises(BarrierError, match=r"not agreeing with 2\.000: b \(1\.000\)"):
            barrier.wait(0.3)
        as_b.put(encode(ReadyMsg("b", False, 1.0)))
        with pytest.raises(BarrierError, match="no ready message from b$"):
            barrier.wait(0.3)


def test_closing_the_session_under_a_barrier_is_reported_by_wait(mesh):
    a, b = mesh(2)
    barrier = StartBarrier(a, MISSION, "a", ("a", "b"), period_s=0.01)
    a.close()
    with pytest.raises(GfmavError, match="failed"):
        barrier.wait(2.0)
    barrier.close()


def test_bad_arguments_are_refused(mesh):
    (a,) = mesh(1)
    with pytest.raises(ValueError, match="period_s"):
        StartBarrier(a, MISSION, "a", NAMES, period_s=0.0)
    with pytest.raises(ValueError, match="lead_s"):
        StartBarrier(a, MISSION, "a", NAMES, lead_s=-1.0)


def test_one_process_hosting_two_agents_agrees_with_two_agents_of_their_own(mesh):
    """A barrier standing for a and b (one process hosting both) and the barriers of c and
    d in sessions of their own: one epoch, the largest proposal; the hosted barrier hears
    no ready message of its own agents, and c hears a and b on their own keys."""
    host, sc, sd = mesh(3)
    names = ("a", "b", "c", "d")
    with (
        StartBarrier(host, MISSION, "a", names, clock=lambda: 100.0, lead_s=2.0,
                     hosted=["b"], period_s=0.02) as hosted,
        StartBarrier(sc, MISSION, "c", names, clock=lambda: 101.0, lead_s=2.0) as c,
        StartBarrier(sd, MISSION, "d", names, clock=lambda: 99.0, lead_s=2.0) as d,
    ):
        assert _wait_all([hosted, c, d]) == [103.0, 103.0, 103.0]
        assert hosted.mine == {"a", "b"}
        assert set(hosted._votes) == {"c", "d"}   # not its own agents' messages
        assert {"a", "b"} <= set(c._votes)


def test_a_hosted_barrier_times_out_naming_only_the_other_processes_agents(mesh):
    (host,) = mesh(1)
    with StartBarrier(host, MISSION, "a", ("a", "b", "c"), hosted=["b"], period_s=0.02) as barrier:
        with pytest.raises(BarrierError, match=r"no ready message from c$"):
            barrier.wait(0.2)


def test_a_forged_vote_with_the_genuine_own_proposal_never_moves_the_epoch(mesh):
    """A forger that copies b's own proposal but votes for a later start (within the window):
    before votes were kept apart from own proposals, a adopted the forged vote as its
    proposal, b adopted it from a, and both agreed on the forger's epoch."""
    a, b, forger = mesh(3)
    with StartBarrier(a, MISSION, "a", ("a", "b"), clock=lambda: 100.0, period_s=0.02) as first:
        as_b = _matched_publisher(forger, ready_key(MISSION, "b"))
        as_b.put(encode(ReadyMsg("b", True, 108.0, own_s=101.0)))
        wait_until(lambda: "b" in first._votes, what="the forged vote")
        with StartBarrier(b, MISSION, "b", ("a", "b"), clock=lambda: 99.0) as second:
            assert _wait_all([first, second]) == [102.0, 102.0]
        assert first.conflict is None
