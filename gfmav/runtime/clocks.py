"""An agent's clocks: the mission's time on this computer's clock (staggered phases, real
vehicles) or on its vehicle's time stamps (a lockstep simulation waits for each setpoint);
when a command acts (the lead), how long it may be held (the barrier's horizon), and how old
the vehicle's heartbeat and samples are on the clock the agent ticks on.

:class:`AgentClocks` is a part of :class:`gfmav.runtime.agent.AgentProcess`.
"""

from __future__ import annotations

import asyncio
import math
import statistics
import time

import numpy as np

from gfmav.errors import GfmavError, LinkError
from gfmav.runtime.lifecycle import SAMPLE_STALE_S

PRESTART_SILENCE_S = 10.0
"""On the vehicle's clock, no telemetry this long before the start is an error."""
FREE_RUNNING_HOLD_S = 0.2
"""On the wall clock a command may be held this long (a stalled host): the barrier is
predicted over it. The offline twin with a 160 ms stall at the worst moment of the default
mission leaves the band with one period's horizon and holds with 0.2 s
(``tests/core/test_sampled.py``); the nominal tracking error is unchanged."""


class _Stopped(GfmavError):
    """Raised inside the agent when Ctrl-C/SIGTERM asks it to stop."""


class AgentClocks:
    """The clocks of :class:`gfmav.runtime.agent.AgentProcess` (see the module)."""

    def _lead(self) -> float:
        """Expected time from a tick to its command acting: our compute until the send plus
        the link's one-way delay (TIMESYNC); bounded by half a period."""
        if self.opt.lead_s is not None:
            return self.opt.lead_s
        if self.vehicle_clock:
            return 0.0  # a stamped command acts from its stamp on (lockstep)
        # statistics.median: the same value as np.median, without making an array per tick
        send = statistics.median(self._send_delays) if self._send_delays else 0.0
        link = self.vehicle.link_delay_s or 0.0
        return float(np.clip(send + link, 0.0, self.period / 2))

    def _barrier_hold(self) -> float:
        if self.opt.barrier_hold_s is not None:
            return self.opt.barrier_hold_s
        if self.vehicle_clock:
            return self.period
        recent = self.stats.periods_ms[-500:]
        longest = max(recent) * 1e-3 if recent else 0.0
        return min(max(FREE_RUNNING_HOLD_S, longest), SAMPLE_STALE_S)

    async def _until(self, aw):
        """Await ``aw`` unless a stop is requested first."""
        task = asyncio.ensure_future(aw)
        stop = asyncio.ensure_future(self._stop.wait())
        done, _ = await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            stop.cancel()
            return task.result()
        task.cancel()
        raise _Stopped()

    async def _sleep_until(self, wall: float) -> None:
        delay = wall - time.time()
        if delay > 0:
            await asyncio.sleep(delay)

    def _now(self) -> float:
        """Now on the agent's clock: unix time, or the latest vehicle time stamp."""
        if not self.vehicle_clock:
            return time.time()
        s = self.vehicle.sample
        return 0.0 if s is None else s.t_vehicle

    def _barrier_clock(self) -> float:
        """The agent's clock for its start proposal (which adds the barrier's lead); on the
        vehicle's clock such that the proposal is a whole number of periods, so that every
        tick falls on a sample."""
        if not self.vehicle_clock:
            return time.time()
        lead = self.opt.barrier_lead_s
        return math.ceil((self._now() + lead) / self.period - 1e-9) * self.period - lead

    async def _wait_clock(self, t: float) -> None:
        """Until ``t`` on the agent's clock."""
        if not self.vehicle_clock:
            return await self._sleep_until(t)
        v = self.vehicle
        for _ in range(int(PRESTART_SILENCE_S / SAMPLE_STALE_S)):
            if await v.wait_vehicle_time(t, SAMPLE_STALE_S):
                return
            if v.sample is None or time.time() - v.sample.t_rx > SAMPLE_STALE_S:
                self.log("waiting for the vehicle's clock (no telemetry)")
        raise LinkError(f"vehicle {self.vehicle.sysid}: no telemetry for {PRESTART_SILENCE_S:g} s "
                        f"before the start")

    def _sample_time(self, s) -> float:
        return s.t_vehicle if self.vehicle_clock else s.t_wall

    def _mission_time_without_vehicle(self, t_tick: float, wall: float) -> float:
        """On the vehicles' clock with the own vehicle silent: the latest mission time a
        neighbour has published (a lockstep clock that waits for a stalled agent stops for
        everybody, and real time would run ahead of it), never less than the last sample's;
        with no neighbour heard, the last sample's plus the real time since it came."""
        s = self.vehicle.sample
        latest = self._table.latest_stamp() if self._table is not None else None
        if latest is not None:
            return max(latest, t_tick if s is None else self._sample_time(s) - self.epoch)
        return t_tick if s is None else s.t_vehicle - self.epoch + wall - s.t_rx

    def _heartbeat_age(self, wall: float) -> float:
        """Since the latest heartbeat: on the vehicle's clock in its time (a lockstep clock
        slowed by lost datagrams spaces its 1 Hz heartbeats out in real time), else real."""
        v = self.vehicle
        if self.vehicle_clock and (age := v.heartbeat_vehicle_age()) is not None:
            return age
        return v.heartbeat_age(wall)
