"""Injected time for the stub: real time (optionally sped up) or a clock a test advances."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["Clock", "RealTimeClock", "ManualClock"]


class Clock(Protocol):
    """Simulated seconds since the vehicles were switched on."""

    def now(self) -> float: ...


class RealTimeClock:
    """Simulated time running ``speedup`` times faster than ``time_fn`` (monotonic seconds)."""

    def __init__(self, speedup: float = 1.0, time_fn: Callable[[], float] = time.monotonic):
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        self.speedup = float(speedup)
        self._time_fn = time_fn
        self._t0 = time_fn()
        self._offset = 0.0

    def now(self) -> float:
        return (self._time_fn() - self._t0) * self.speedup - self._offset

    def real_delay(self, sim_dt: float) -> float:
        """Real seconds that ``sim_dt`` simulated seconds take."""
        return sim_dt / self.speedup

    def slip(self, sim_dt: float) -> None:
        """Give up ``sim_dt`` of simulated time (the process fell behind and will not catch up)."""
        self._offset += sim_dt


class ManualClock:
    """A clock that only moves when told to (lockstep and tests)."""

    def __init__(self, t0: float = 0.0):
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def advance_to(self, t: float) -> float:
        """Set the time to ``t`` (not earlier than now)."""
        if not t >= self._t:
            raise ValueError(f"a clock cannot go back, from {self._t!r} to {t!r}")
        self._t = float(t)
        return self._t

    def advance(self, dt: float) -> float:
        if not dt >= 0:
            raise ValueError(f"a clock cannot go back, got dt = {dt!r}")
        self._t += float(dt)
        return self._t
