"""An agent's vehicle from its boot to letting it go: streams asked for, prepared (armed,
climbed), hold setpoints, engaged in the external mode, watched (link lost, restarted,
behind real time, an operator's override), prepared and engaged again, released to
``--on-exit``'s mode.

:class:`VehicleLifecycle` is a part of :class:`gfmav.runtime.agent.AgentProcess`: it acts on
the agent's vehicle client, strategy and clocks, which the agent owns.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from gfmav.core.dynamics import state_from_output
from gfmav.errors import GfmavError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.runtime.preflight import PHASES, Verdict
from gfmav.runtime.vehicle import HEARTBEAT_TIMEOUT_S, VehicleClient
from gfmav.sampled_sim import bound_for

SAMPLE_STALE_S = 0.5
"""Vehicle telemetry older than this makes the agent degraded."""
CLOCK_SPREAD_S = 2.0
"""On the vehicles' clock, a start this much later than this agent proposed means the
vehicles' clocks differ (the barrier's wait is far shorter)."""
HOLD_STAMP_AHEAD_S = 0.5
"""Without ``AgentOptions.engage_early``, a hold setpoint is stamped with the start when that
is this close (the stub accepts stamps within 1 s behind its clock); with it, from the
agreement on."""


HEARTBEAT_LOST_S = 10.0
"""With fresh telemetry, a vehicle is lost only after this long without a heartbeat: ten
lost in a row at 1 Hz, one in 10 million on a link losing 20 % (about 1 in 3,000 an hour).
At 5 s (five in a row, one in 3,125) the 20 % loss fault test, about 100 heartbeats of nine
agents, would take a vehicle for lost about once in 30 runs (its CI run did); fresh
telemetry already says the link is up, and a heartbeat only adds its mode."""


EXPLAINED_S = 5.0
"""A vehicle that leaves the external mode, or is disarmed, within this long (real s) of its
agent's last interruption (the vehicle lost or restarted, the setpoints paused longer than
:data:`SETPOINT_PAUSE_S`) left it for that reason: the autopilot's setpoint-loss failsafe
(PX4 ``COM_OF_LOSS_T``, a restarted ArduCopter), and the agent takes it back. Otherwise
somebody else changed it (a pilot, a ground station, the autopilot's battery or geofence
failsafe): an operator override, which the agent does not fight."""


SETPOINT_PAUSE_S = 0.5
"""A gap between two setpoints longer than this is an interruption (PX4's ``COM_OF_LOSS_T``
is 1 s by default: half of it, so that an override is never taken for a failsafe)."""


REAL_TIME_MIN = 0.9
"""On the wall clock, a vehicle whose clock runs slower than this against ours (over
:class:`~gfmav.runtime.vehicle.ClockRate`'s window) is reported behind real time: a
simulated autopilot its host starves answers every command late, which no delay the
profile was identified with allows for."""


RELEASE_TIMEOUT_S = 8.0
"""The longest the end of a run waits for the vehicle to take ``--on-exit``'s mode (real s)."""




def _silence_cause(v: VehicleClient, wall: float, hb: float, vehicle_clock: bool) -> str:
    """Why a vehicle counts as lost: no heartbeat (``hb``: the age judged, on the vehicle's
    clock in its time), or heartbeats without fresh telemetry."""
    s = v.sample
    if s is None:
        return f"no position telemetry, heartbeat age {hb:.1f} s"
    age = wall - (s.t_rx if vehicle_clock else s.t_wall)
    if hb > HEARTBEAT_LOST_S:
        return f"no heartbeat for {hb:.1f} s, telemetry {age:.1f} s old"
    return f"telemetry {age:.1f} s old while heartbeats arrive (age {hb:.1f} s)"



class VehicleLifecycle:
    """The vehicle's side of :class:`gfmav.runtime.agent.AgentProcess` (see the module)."""

    async def _gcs_heartbeat(self) -> None:
        """HEARTBEAT at 1 Hz (a ground station's), TIMESYNC at ``timesync_hz`` (the link's
        delay)."""
        v = self.vehicle
        every = 1.0 / max(self.opt.timesync_hz, 1.0)
        next_hb = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                v.send(v.link.mav.heartbeat_encode(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID,
                                                   0, 0, ml.MAV_STATE_ACTIVE))
                next_hb = now + 1.0 - 1e-3
            v.send_timesync()
            await asyncio.sleep(every)

    async def _assemble(self, follower) -> Verdict:
        """Fly the supervisor's assembly (:mod:`gfmav.runtime.preflight`): a position target
        for each phase, streamed until the verdict is final; telemetry at 5 Hz says where the
        vehicle is. The external mode is asked for once targets stream (PX4's OFFBOARD needs
        them; ArduPilot is in GUIDED since its takeoff)."""
        v, a = self.vehicle, self.spec
        said = [0]

        async def stream():
            next_tele = 0.0
            while True:
                verdict = follower.latest
                if verdict.final:
                    return
                target = verdict.targets.get(a.id)
                if target is None:
                    raise GfmavError(f"agent {a.id}: the supervisor's assembly has no target "
                                     f"for it")
                if verdict.phase != said[0]:
                    said[0] = verdict.phase
                    self.log(f"assembling: phase {verdict.phase}/3 "
                             f"({PHASES[verdict.phase - 1]}), to {target[0]:.1f} m N, "
                             f"{target[1]:.1f} m E, {target[2]:.1f} m")
                if v.sample is not None:
                    self._last_frame = self.strategy.position_setpoint(
                        v, np.array(target[:2]), target[2])
                    v.send(self._last_frame)
                    self._publish_state(None, time.time(), pre_start=True)
                    if time.monotonic() >= next_tele:
                        next_tele = time.monotonic() + 0.2
                        self._publish_telemetry(0.0, time.time(), None)
                await asyncio.sleep(self.period)

        task = asyncio.create_task(stream())
        try:
            await asyncio.sleep(15 * self.period)
            if not task.done():
                await self._engage()
            await task
        finally:
            task.cancel()
        return follower.latest

    def _refuse_a_split_start(self) -> None:
        """Before the start: a start barrier that has seen two own proposals of one agent
        since it agreed (:mod:`gfmav.bus.barrier`) means the others may start at another
        time, or not at all; the vehicle holds (``--on-exit``) and the agent says why."""
        b = self._start_barrier
        why = b.conflict if b is not None else None
        if why is not None:
            raise GfmavError(f"agent {self.spec.id}: not starting: {why}")

    async def _engage(self) -> None:
        """The external mode, confirmed by a heartbeat or, on the vehicles' clock, no longer
        awaited once that clock is at the start: a lockstep clock parks there (and sends no
        heartbeat) until every first tick is in, so a confirmation still missing then would
        hold the whole clock for the stub's gate timeout and start this agent late."""
        v = self.vehicle
        parked = (lambda: self.epoch is not None and
                  self._now() >= self.epoch - self.period - 5e-4) if self.vehicle_clock else None
        if await self._until(self.strategy.engage(v, stop_waiting=parked)):
            self.log(f"{self.strategy.mode_name(v)} confirmed")

    async def _request_streams(self) -> None:
        await self.vehicle.request_streams(self.opt.telemetry_rate_hz or 2 * self.mission.rate_hz,
                                           self.log, only_these=self.opt.only_read_streams)

    def _hold_command(self, hold_ne: np.ndarray) -> np.ndarray:
        """A command of the profile's input kind that keeps the vehicle near ``hold_ne``:
        the equilibrium input of the model at the measured state plus a damping term."""
        s = self.vehicle.sample
        model = self.profile.model
        x = _state_from_output(model, s.pos_ne, s.vel_ne)
        target = _state_from_output(model, hold_ne, np.zeros(2))
        if x is None or target is None:
            return np.zeros(2)
        if self._hold_gains is None:
            self._hold_gains = (-np.linalg.pinv(model.B) @ model.A, self.controller.g.K1,
                                bound_for(self.profile))
        eq, K, bound = self._hold_gains
        return bound.apply(eq @ target + K @ (x - target))[0]

    async def _stream_hold(self, hold_ne: np.ndarray) -> None:
        v = self.vehicle
        while True:
            if v.sample is not None:
                self._send(self._hold_command(hold_ne), self._hold_stamp())
                self._publish_state(None, time.time(), pre_start=True)
            await asyncio.sleep(self.period)

    def _hold_stamp(self) -> float | None:
        """On the vehicle's clock, once the start is near: the hold holds until the start
        (a lockstep vehicle's clock then waits there for the first tick's command, so that
        every agent's first tick is at the start); otherwise unstamped."""
        if not self.vehicle_clock or self.epoch is None:
            return None
        stamp = self.epoch - self.period
        # engaged early, the agent stamps from the agreement on (the stub takes stamps up to
        # 10 s ahead of its clock, sim_stub.protocol.STAMP_AHEAD_S): the clock then waits at
        # the start for everybody, however late an agent's view of the clock is
        ahead = 8.0 if self.opt.engage_early else HOLD_STAMP_AHEAD_S
        return stamp if 0 < stamp - self._now() < ahead else None

    async def _wait_vehicle_resending(self, t: float, timeout_s: float) -> bool:
        """Wait for the vehicle's sample at ``t``; meanwhile repeat the last setpoint every
        :data:`RESEND_S` of real time. A lockstep vehicle's clock waits for that setpoint,
        so one lost datagram would otherwise cost the stub's whole gate timeout (and every
        other vehicle's clock with it)."""
        v = self.vehicle
        waited = 0.0
        while waited < timeout_s:
            step = min(self.opt.resend_s, timeout_s - waited)
            if await v.wait_vehicle_time(t, step):
                return True
            waited += step
            if self._last_frame is not None:
                v.send(self._last_frame)
                self.stats.resent += 1
        return False

    def _send(self, u: np.ndarray, stamp: float | None = None) -> None:
        """Stream ``u``; ``stamp`` (vehicle time, s) marks it as the command from then on."""
        v = self.vehicle
        if self.override is not None:
            self._send_hold()            # never the law's command to an overridden vehicle
            return
        now = time.time()
        if self._last_setpoint_wall is not None and self.started:
            self.stats.setpoint_gaps_ms.append((now - self._last_setpoint_wall) * 1e3)
            if now - self._last_setpoint_wall > SETPOINT_PAUSE_S:
                self._interrupted_at = now
        self._last_setpoint_wall = now
        self._cmd_hist.append((self._now() if stamp is None else stamp,
                               np.asarray(u, float).copy()))
        ms = 0 if stamp is None else int(round(stamp * 1e3)) & 0xFFFFFFFF
        self._last_frame = self.strategy.setpoint(
            v, self.profile.input, u, self.spec.altitude_m + self.alt_offset_m, ms,
            climb_max_m_s=self.climb_max_m_s)
        v.send(self._last_frame)

    def _hold_kind(self) -> str:
        return ("holding the last measured position (position target)"
                if self.vehicle.sample is not None else "no position known: nothing to hold")

    def _send_hold(self) -> None:
        """While degraded: a position target at the last measured position, so that the
        vehicle neither flies on a stale command nor waits out its setpoint timeout
        (ArduCopter GUID_TIMEOUT, PX4 COM_OF_LOSS_T) and its failsafe."""
        v = self.vehicle
        s = v.sample
        if s is None:
            return
        self._last_setpoint_wall = time.time()
        # what a wait for the vehicle repeats from now on: never an old command
        # at the altitude slot it may be in (a pair may still be below or above it)
        self._last_frame = self.strategy.position_setpoint(v, s.pos_ne,
                                                           self.spec.altitude_m + self.alt_offset_m)
        v.send(self._last_frame)

    def _check_real_time(self, wall: float) -> None:
        """Once a second on the wall clock: is the vehicle's clock keeping up with ours? Said
        when it falls below ``REAL_TIME_MIN`` and when it is back; the time spent behind and
        the slowest rate go into the summary."""
        last = self._rate_checked
        if last is not None and wall - last < 1.0:
            return
        self._rate_checked = wall
        rate = self.vehicle.clock_rate.rate()
        if rate is None:
            return
        st = self.stats
        st.vehicle_rate_min = rate if st.vehicle_rate_min is None else min(st.vehicle_rate_min, rate)
        slow = rate < REAL_TIME_MIN
        if slow and last is not None:
            st.behind_real_time_s += wall - last
        if slow != self._behind_real_time:
            self._behind_real_time = slow
            sysid = self.vehicle.sysid
            self.log(f"vehicle {sysid}'s clock runs at {rate:.2f}x real time over the last "
                     f"{self.vehicle.clock_rate.window_s:g} s: its commands act late (is the host "
                     f"starving its autopilot?)" if slow else
                     f"vehicle {sysid} keeps real time again ({rate:.2f}x)")

    def _check_link(self, wall: float, clock_behind_s: float = 0.0) -> None:
        """Degraded while the vehicle is silent (or, on its clock, when fresh samples come
        from a clock far behind the mission: a restarted vehicle)."""
        v = self.vehicle
        s = v.sample
        # fresh telemetry is the vehicle's pulse; heartbeats (1 Hz) only count once several
        # in a row are missing, so that a lossy link is not taken for a lost vehicle
        hb_age = self._heartbeat_age(wall)
        hb_fresh = hb_age <= HEARTBEAT_LOST_S
        silent = not hb_fresh or s is None or \
            wall - (s.t_rx if self.vehicle_clock else s.t_wall) > SAMPLE_STALE_S
        if silent and hb_fresh and not self._preparing and wall - self._streams_asked > 2.0:
            # heartbeats without samples: a restarted ArduPilot streams nothing unasked
            self._streams_asked = wall
            asyncio.ensure_future(self._request_streams())
        lost = silent or clock_behind_s > CLOCK_SPREAD_S
        if lost or v.reboots != self._reboots_seen:
            self._interrupted_at, self._reboots_seen = wall, v.reboots
        explained = wall - self._interrupted_at <= EXPLAINED_S
        if self.override is not None:
            self.degraded = lost
            if not lost and v.armed and self.strategy.in_mode(v, self.strategy.external):
                self.log(f"vehicle {v.sysid} handed back ({self.strategy.mode_name(v)}); "
                         f"flying the mission again")
                self.override = None
                self._resume = True
            return
        # back, but disarmed: restarted (or landed by a failsafe); degraded until prepared
        down = not lost and (self._preparing or not v.armed)
        if down and not self._preparing and not explained:
            self._take_override(v, "disarmed")
            return
        if lost and not self.degraded:
            self.log(f"vehicle {v.sysid} lost ({_silence_cause(v, wall, hb_age, self.vehicle_clock)}); "
                     f"degraded, {self._hold_kind()}" if silent else
                     f"vehicle {v.sysid}'s clock is {clock_behind_s:.1f} s behind the mission "
                     f"(restarted?); degraded, {self._hold_kind()}")
        elif not lost and not down and self.degraded:
            self.log(f"vehicle {v.sysid} back")
        self.degraded = lost or down
        if down and not self._preparing:
            self._preparing = True
            asyncio.ensure_future(self._prepare_again())
        elif not self.degraded and not self.strategy.in_mode(v, self.strategy.external) \
                and not self._reengaging:
            if not explained:
                self._take_override(v, f"switched to {self.strategy.mode_name(v)}")
                return
            self._reengaging = True
            asyncio.ensure_future(self._reengage())

    def _take_override(self, v: VehicleClient, what: str) -> None:
        """Somebody else took the vehicle: hands off until it is handed back."""
        self.override = what
        self.log(f"warning: vehicle {v.sysid} {what} by somebody else (no lost link, restart "
                 f"or pause of the setpoints within {EXPLAINED_S:g} s explains it): operator "
                 f"override, not taking it back; arm it and switch it to "
                 f"{self.strategy.external} to hand it back")

    async def _prepare_again(self) -> None:
        """A vehicle that is back but disarmed (restarted, or landed by a failsafe): the
        preparation of the start again (streams, arm, climb to the mission altitude), then
        the external mode; meanwhile the agent is degraded (its hold setpoints stream, its
        neighbours leave it out). A failed attempt is logged and tried again at the next
        check."""
        v = self.vehicle
        try:
            self.log(f"vehicle {v.sysid} is back disarmed"
                     + (f" (restarted {v.reboots}x)" if v.reboots else "")
                     + f"; preparing it again (arm, climb to {self.spec.altitude_m:g} m)")
            # from the ground to the group altitude: an altitude slot it flew before is over
            # (its hold would pull it there, and the climb waits for the group altitude)
            self.alt_offset_m = 0.0
            if getattr(self.controller, "vertical", None) is not None:
                self.controller.vertical.reset()
            await self._request_streams()
            await self.strategy.prepare(v, self.spec.altitude_m)
            await asyncio.sleep(self.period * 3)       # hold setpoints are streaming
            await self.strategy.engage(v)
            self.log(f"vehicle {v.sysid} prepared again; {self.strategy.mode_name(v)} confirmed")
        except GfmavError as e:
            self.log(f"preparing vehicle {v.sysid} again failed: {e}")
        finally:
            self._preparing = False

    async def _reengage(self) -> None:
        try:
            self.log(f"vehicle in {self.strategy.mode_name(self.vehicle)}; re-engaging "
                     f"{self.strategy.external}")
            await asyncio.sleep(1.0)  # setpoints are streaming again by now
            await self.strategy.engage(self.vehicle)
        except GfmavError as e:
            self.log(f"re-engage failed: {e}")
        finally:
            self._reengaging = False

    def _answers(self) -> bool:
        """Whether the vehicle is there to be released. On the vehicles' clock its heartbeats
        count in its time and its samples in real time: a lockstep clock parked at the end
        (waiting for every last setpoint) sends no heartbeat, only repeated samples, and one
        that ran slower than real time spaced its heartbeats out (judged in real time, the
        agents of the 20 % loss fault test left their vehicles in OFFBOARD, and the clock
        waited 5 s for each)."""
        v = self.vehicle
        age = v.heartbeat_vehicle_age() if self.vehicle_clock else None
        if age is None:
            return v.alive
        return age <= HEARTBEAT_LOST_S and time.time() - v.sample.t_rx <= HEARTBEAT_TIMEOUT_S

    async def _release(self) -> None:
        v = self.vehicle
        if self._released or v is None or v.heartbeat is None or not self._answers():
            return
        self._released = True
        if self.override is not None:
            self.log(f"vehicle {v.sysid} left to its operator ({self.override}, "
                     f"{self.strategy.mode_name(v)})")
            return
        try:
            left = await asyncio.wait_for(self.strategy.release(v, self.opt.on_exit),
                                          RELEASE_TIMEOUT_S)
            self.log(f"released in {left}")
        except TimeoutError:
            self.log(f"warning: could not switch to {self.opt.on_exit}: no confirmation "
                     f"within {RELEASE_TIMEOUT_S:g} s")
        except GfmavError as e:
            self.log(f"warning: could not switch to {self.opt.on_exit}: {e}")


_RECONSTRUCT: dict[int, np.ndarray | None] = {}

def _state_from_output(model, y, vel) -> np.ndarray | None:
    """The state with output ``y`` and output rate ``vel`` (``[C; C A] x = [y; y']``), when
    that determines it (position-velocity models); None otherwise."""
    key = id(model)
    if key not in _RECONSTRUCT:
        _RECONSTRUCT[key] = state_from_output(model)
    P = _RECONSTRUCT[key]
    return None if P is None else P @ np.concatenate([y, vel])
