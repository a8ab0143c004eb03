"""Scheduling priority for control loops.

A formation controller that is descheduled for a few hundred milliseconds holds its last
command for that long; near the collision barrier, or with the paper's fast leaders, that is
enough to leave the safe band. Agents and stub vehicles therefore ask the kernel for
real-time round-robin scheduling (``SCHED_RR``, a low real-time priority) when they are
allowed to (root or CAP_SYS_NICE), else for ``nice -10``, and say so when neither is allowed.
The loops sleep between ticks, so they take only the CPU they need; the kernel's real-time
throttling (``sched_rt_runtime_us``) keeps the rest of the machine alive regardless.
"""

from __future__ import annotations

import os

__all__ = ["raise_priority", "RT_PRIORITY", "PRIORITY_NICE"]

RT_PRIORITY = 10
PRIORITY_NICE = -10


def raise_priority(log=None) -> str:
    """Raise this process's scheduling priority; returns what was obtained
    (``"SCHED_RR"``, ``"nice"`` or ``"normal"``). ``GFMAV_PRIORITY=nice`` or ``=normal`` in
    the environment asks for less."""
    want = os.environ.get("GFMAV_PRIORITY", "rr").lower()
    if want == "normal":
        return "normal"
    try:
        if want != "rr":
            raise PermissionError
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(RT_PRIORITY))
        return "SCHED_RR"
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        current = os.nice(0)
        if current > PRIORITY_NICE:
            os.nice(PRIORITY_NICE - current)
        return "nice"
    except (PermissionError, OSError, AttributeError):
        if log is not None:
            log("note: running at normal priority (no permission to raise it); "
                "a busy machine can delay ticks")
        return "normal"
