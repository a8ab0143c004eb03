"""Whether a free-running run kept its rate: nine agents at 50 Hz on the wall clock need
0.12-0.17 of a core each on this 2-core machine, so on a slow day they and the stub vehicles
take all of it and the agents skip ticks. The twin skips none."""

from __future__ import annotations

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
