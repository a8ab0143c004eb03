"""Scheduling priority for control loops.

A formation controller that is descheduled for a few hundred milliseconds holds its last
command for that long; near the collision barrier, or with the paper's fast leaders, that is
enough to leave the safe band. Agents and stub vehicles therefore ask the kernel for
real-time round-robin scheduling (``SCHED_RR``, a low real-time priority) when they are
allowed to (root or CAP_SYS_NICE), else for ``nice -10``, and say so when neither is allowed.
The loops sleep between ticks, so they take only the CPU they need; the kernel's real-time
throttling (``sched_rt_runtime_us``) keeps the rest of the machine alive regardless.

A process that hosts a stub vehicle in a thread next to raised agents (a test, a notebook,
a benchmark) needs the same priority for all of its threads, not only the stub's: a thread
at normal priority that holds the interpreter lock when it is preempted stalls every other
thread of the process behind it. :func:`raised_priority` raises them all for a ``with`` block.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["raise_priority", "raised_priority", "normal_priority", "autopilot_priority",
           "start_unraised", "RT_PRIORITY", "PRIORITY_NICE", "AUTOPILOT_RT_PRIORITY", "AUTOPILOT_NICE"]

RT_PRIORITY = 10
PRIORITY_NICE = -10
AUTOPILOT_RT_PRIORITY = RT_PRIORITY + 10
AUTOPILOT_NICE = PRIORITY_NICE - 5
"""A simulated autopilot on the agents' host runs above them: its clock is the vehicle's,
and an agent that takes its CPU makes every command act late (issue: agents at real-time
priority slowed SITL to 0.53-0.88x real time on a loaded host)."""


def _wanted() -> str:
    return os.environ.get("GFMAV_PRIORITY", "rr").lower()


def _raise(tid: int, want: str) -> str:
    """Raise one thread (``tid`` 0: the calling one) as far as ``want`` and the permissions
    allow; returns what was obtained."""
    if want == "normal":
        return "normal"
    try:
        if want != "rr":
            raise PermissionError
        os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(RT_PRIORITY))
        return "SCHED_RR"
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        # os.nice() would change the calling thread only; setpriority takes a thread id
        current = os.getpriority(os.PRIO_PROCESS, tid)
        if current > PRIORITY_NICE:
            os.setpriority(os.PRIO_PROCESS, tid, PRIORITY_NICE)
        return "nice"
    except (PermissionError, OSError, AttributeError):
        return "normal"


def raise_priority(log=None) -> str:
    """Raise the calling thread's scheduling priority (and so that of the threads it starts
    later); returns what was obtained (``"SCHED_RR"``, ``"nice"`` or ``"normal"``).
    ``GFMAV_PRIORITY=nice`` or ``=normal`` in the environment asks for less."""
    want = _wanted()
    got = _raise(0, want)
    if got == "normal" and want != "normal" and log is not None:
        log("note: running at normal priority (no permission to raise it); "
            "a busy machine can delay ticks")
    return got


def autopilot_priority(pid: int) -> str:
    """Put process ``pid`` (a SITL autopilot, before it starts its threads) above the agents:
    ``SCHED_RR`` at ``AUTOPILOT_RT_PRIORITY`` where the agents get ``SCHED_RR``, else nice
    ``AUTOPILOT_NICE``; returns what was obtained. Only for an autopilot that keeps real time
    and sleeps between its steps: one running as fast as it can would take every CPU."""
    want = _wanted()
    if want == "normal":
        return "normal"
    if want == "rr":
        try:
            os.sched_setscheduler(pid, os.SCHED_RR, os.sched_param(AUTOPILOT_RT_PRIORITY))
            return "SCHED_RR"
        except (PermissionError, OSError, AttributeError):
            pass
    try:
        if os.getpriority(os.PRIO_PROCESS, pid) > AUTOPILOT_NICE:
            os.setpriority(os.PRIO_PROCESS, pid, AUTOPILOT_NICE)
        return "nice"
    except (PermissionError, OSError, AttributeError):
        return "normal"


def normal_priority(nice: int = 0) -> None:
    """The calling thread back to the default policy, at least ``nice`` (never raised): the
    ``preexec_fn`` of a process started within :func:`raised_priority` that is no control
    loop, such as a computation that must not take a loop's CPU."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError):
        pass  # already the default policy (only a privileged thread can be real-time)
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if nice > current:
        os.setpriority(os.PRIO_PROCESS, 0, nice)


def start_unraised() -> bool:
    """Leave a real-time policy inherited from the parent (an agent started by a supervisor
    at ``SCHED_RR``) for the default one, keeping the nice value; True if it did.

    What a process does before its loop (the interpreter, numpy, the design) is computation:
    a dozen agents starting at once at ``SCHED_RR`` took both CPUs for seconds (the kernel
    leaves the rest 5 %: ``sched_rt_runtime_us``), starving every process at the default
    policy beside them (an autopilot, a lockstep stub, a second run). The agent raises its
    own priority once it flies (:func:`raise_priority`)."""
    try:
        if os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) not in (
                os.SCHED_RR, os.SCHED_FIFO):
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (PermissionError, OSError, AttributeError):
        return False


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # not Linux: the calling thread only
        return [0]


def _priority(tid: int) -> tuple[int, os.sched_param, int]:
    return (os.sched_getscheduler(tid), os.sched_getparam(tid),
            os.getpriority(os.PRIO_PROCESS, tid))


@contextmanager
def raised_priority() -> Iterator[str]:
    """Every thread of this process, and every thread started within the block, at the
    agents' priority (as :func:`raise_priority` would give each); afterwards each thread is
    back at the priority it had, and a thread started within the block at the calling
    thread's. Yields what was obtained.

    A process started within the block inherits the priority too, as processes do: right for
    agents (they raise theirs anyway) and for what judges their silence in real time (a
    monitor); anything else should drop it first (``preexec_fn``)."""
    want = _wanted()
    before: dict[int, tuple] = {}
    for tid in [0, *_threads()]:
        try:
            before[tid] = _priority(tid)
        except OSError:  # a thread that ended meanwhile
            pass
    got = _raise(0, want)  # first: threads started from here on inherit it
    for tid in _threads():
        _raise(tid, want)
    try:
        yield got
    finally:
        for tid in _threads():
            policy, param, nice = before.get(tid, before[0])
            try:
                os.sched_setscheduler(tid, policy, param)
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            except (PermissionError, OSError):
                pass  # a thread that ended meanwhile, or a nice value not ours to lower
