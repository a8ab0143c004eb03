"""Whether a free-running run kept its rate: nine agents at 50 Hz on the wall clock need
0.12-0.17 of a core each on this 2-core machine, so on a slow day they and the stub vehicles
take all of it and the agents skip ticks. The twin skips none."""

from __future__ import annotations

from pathlib import Path

from gfmav.runtime.supervisor import read_tick_log

KEPT_UP = 0.03
"""The agents kept their rate when they skipped less than this of their ticks."""
FLOWN = 0.25
"""A run whose agents skipped more than this of their ticks did not fly the mission at its
rate: it fails whatever its figures (a slow day's CI run skipped 14-21 %)."""


def skipped_fraction(loop: dict) -> float:
    """The fraction of all agents' ticks skipped, from ``RunResult.loop``."""
    agents = loop["agents"].values()
    return sum(a["skipped_ticks"] for a in agents) / max(
        1, sum(a["ticks"] + a["skipped_ticks"] for a in agents))


def skipped_ticks(mission, logs: Path) -> tuple[tuple[int, float, float], ...]:
    """The runs of ticks each follower skipped, from the gaps in its tick log's ``k``, as
    :func:`gfmav.sampled_sim.simulate_sampled`'s ``agent_stalls``: a stalled free-running
    agent skips the ticks it missed while its vehicle flies its last command and its
    neighbours see its last state age, which is what the twin does for a stopped agent.
    (The leaders' skips cost nothing: their states are the reference, which the followers
    propagate to their own time.)"""
    dt = 1.0 / mission.rate_hz
    stalls = []
    for i, a in enumerate(mission.followers):
        last = -1
        for row in read_tick_log(logs / f"{a.id}.jsonl")[0]:
            k = row.get("k")
            if k is None:
                continue
            if k > last + 1:
                stalls.append((i, (last + 1) * dt, (k - last - 1) * dt))
            last = max(last, k)
    return tuple(stalls)
