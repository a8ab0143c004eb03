"""``raised_priority``: every thread of the process at the agents' priority for a block (the
threads there before it and those started in it), and back afterwards. ``run_mission`` flies
in it (its Zenoh session routes the agents' states; a test may host the stub vehicles in a
thread of its own)."""

from __future__ import annotations

import os
import threading

import pytest

from gfmav.runtime.priority import PRIORITY_NICE, RT_PRIORITY, raised_priority


def _priority(tid: int) -> tuple[int, int, int]:
    return (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
            os.getpriority(os.PRIO_PROCESS, tid))


def _waiting_thread() -> tuple[threading.Thread, threading.Event, list[int]]:
    release, tid = threading.Event(), []
    ready = threading.Event()

    def run():
        tid.append(threading.get_native_id())
        ready.set()
        release.wait(10)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    ready.wait(10)
    return t, release, tid


@pytest.mark.parametrize("want", ["rr", "nice"])
def test_every_thread_is_raised_in_the_block_and_put_back_after(monkeypatch, want):
    monkeypatch.setenv("GFMAV_PRIORITY", want)
    me = threading.get_native_id()
    before = _priority(me)
    old, release_old, old_tid = _waiting_thread()
    os.setpriority(os.PRIO_PROCESS, old_tid[0], before[2] + 3)  # its own priority
    old_before = _priority(old_tid[0])
    new = release_new = None
    try:
        with raised_priority() as got:
            assert want == "rr" or got != "SCHED_RR", got
            if got == "normal":
                pytest.skip("no permission to raise the priority here")
            new, release_new, new_tid = _waiting_thread()  # started in the block
            tids = (me, old_tid[0], new_tid[0])
            for tid in tids:
                if got == "SCHED_RR":
                    assert _priority(tid)[:2] == (os.SCHED_RR, RT_PRIORITY), tid
                else:
                    assert _priority(tid)[2] <= PRIORITY_NICE, tid
        # both threads still run: each is put back, the new one at the caller's priority
        assert _priority(me) == _priority(new_tid[0]) == before
        assert _priority(old_tid[0]) == old_before
    finally:
        release_old.set()
        if release_new is not None:
            release_new.set()


def test_gfmav_priority_normal_changes_nothing(monkeypatch):
    monkeypatch.setenv("GFMAV_PRIORITY", "normal")
    me = threading.get_native_id()
    before = _priority(me)
    with raised_priority() as got:
        assert got == "normal"
        assert _priority(me) == before
    assert _priority(me) == before


@pytest.mark.parametrize("want", ["rr", "nice"])
def test_a_process_started_in_the_block_drops_the_raised_priority_with_normal_priority(
        monkeypatch, want):
    """A process started within the block inherits the agents' priority; with
    ``preexec_fn=normal_priority(n)`` it runs at the default policy and nice ``n`` instead."""
    import subprocess
    import sys

    from gfmav.runtime.priority import normal_priority

    monkeypatch.setenv("GFMAV_PRIORITY", want)
    probe = [sys.executable, "-c", "import os; print(os.sched_getscheduler(0), "
             "os.sched_getparam(0).sched_priority, os.getpriority(os.PRIO_PROCESS, 0))"]
    with raised_priority() as got:
        if got == "normal":
            pytest.skip("no permission to raise the priority here")
        inherited = tuple(map(int, subprocess.run(probe, capture_output=True, text=True,
                                                  check=True).stdout.split()))
        dropped = tuple(map(int, subprocess.run(probe, capture_output=True, text=True, check=True,
                                                preexec_fn=lambda: normal_priority(10)
                                                ).stdout.split()))
    if got == "SCHED_RR":
        assert inherited[:2] == (os.SCHED_RR, RT_PRIORITY)
    else:
        assert inherited[2] <= PRIORITY_NICE
    assert dropped == (os.SCHED_OTHER, 0, 10), (inherited, dropped)


@pytest.mark.parametrize("want", ["rr", "nice"])
def test_an_agent_starts_at_the_default_policy_and_keeps_its_nice_value(monkeypatch, want):
    """An agent started by a raised supervisor leaves the inherited real-time policy before
    its start-up's computation (``python -m gfmav agent`` calls ``start_unraised`` first);
    an inherited nice value stays (lowering it again would take privilege)."""
    import subprocess
    import sys

    monkeypatch.setenv("GFMAV_PRIORITY", want)
    probe = [sys.executable, "-c",
             "import os; from gfmav.runtime.priority import start_unraised; d = start_unraised(); "
             "print(int(d), os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, 0))"]
    with raised_priority() as got:
        if got == "normal":
            pytest.skip("no permission to raise the priority here")
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        dropped, policy, child_nice = map(int, subprocess.run(
            probe, capture_output=True, text=True, check=True).stdout.split())
    assert policy == os.SCHED_OTHER
    assert dropped == (got == "SCHED_RR")
    assert child_nice == nice


def test_python_m_gfmav_agent_leaves_the_inherited_policy_before_importing_the_cli():
    """``gfmav/__main__.py`` reads the subcommand before importing anything heavy."""
    import ast
    from pathlib import Path

    tree = ast.parse((Path(__file__).resolve().parents[2] / "gfmav" / "__main__.py").read_text())
    calls = [n.lineno for n in ast.walk(tree)
             if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "start_unraised"]
    cli = [n.lineno for n in ast.walk(tree)
           if isinstance(n, ast.ImportFrom) and n.module == "gfmav.cli"]
    assert calls and cli and min(calls) < min(cli), (calls, cli)
