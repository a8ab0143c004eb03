"""The flight of ``gfmav identify``: a first connection for the vehicle's home, then the
vehicle prepared (streams, arm, climb), hold setpoints, the external mode engaged, the
excitation streamed at the plan's rate within its bounds (:class:`_Streamer`, aborting on
distance, speed or lost telemetry), every sample and TIMESYNC reply recorded (:class:`_Tap`),
and the vehicle left holding; what was sent and measured, on the wall clock
(:func:`clock_map`), as a :class:`Flight` (:func:`fly_excitation`). The times are described in
the docstring of :mod:`gfmav.identify`, which "the module" means below.

Imports :mod:`gfmav.identify_excitation`, :mod:`gfmav.vehicle`, :mod:`gfmav.mavlink`,
:mod:`gfmav.runtime.lifecycle` and (deferred) the runtime's vehicle client and autopilot
strategies and :mod:`gfmav.sampled_sim`; nothing of the fits.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gfmav.errors import GfmavError, LinkError
from gfmav.identify_excitation import (
    ARDUPILOT_STEP_DWELL_S,
    STEP_DWELL_S,
    UNIT,
    Excitation,
    IdentifyPlan,
    default_amplitude,
    shaped_velocity,
)
from gfmav.mavlink.geo import GeoPoint
from gfmav.runtime.lifecycle import HEARTBEAT_LOST_S
from gfmav.vehicle import GRAVITY_M_S2, VehicleProfile

TELEMETRY_HZ = 50.0
"""Rate requested for LOCAL_POSITION_NED during the flight."""
HOLD_BEFORE_ENGAGE_S = 1.5
"""Hold setpoints streamed before the external mode is requested (PX4 needs 1 s)."""
SAMPLE_STALE_S = 0.5
"""Telemetry older than this aborts the excitation, judged by a loop that has been running:
after a stall of this process its telemetry waits in the socket, read one datagram per turn
of the event loop (a CI run beside a flying mission went 0.9-1.0 s without running and took
its vehicle's telemetry for lost)."""
KP_VELOCITY = 0.3
"""Return-to-start gain of a velocity input, (m/s)/m."""
ARDUPILOT_DEAD_ZONE_FRACTION = 0.5
"""For an ArduPilot velocity input the return-to-start pull acts only beyond this fraction of
``--max-distance`` from the start along an axis (and then as ``KP_VELOCITY`` times the excess):
inside, the held levels are the steps alone."""
KP_ACCEL, KD_ACCEL = 1.0, 1.4
"""Return-to-start gains of an acceleration input, (m/s²)/m and (m/s²)/(m/s)."""
VELOCITY_OVERSHOOT = 1.5


@dataclass
class Flight:
    """What was sent and measured during the excitation (wall-clock times, s)."""

    t_u: np.ndarray
    """(M,) times the setpoints took effect: when sent plus the link's one-way delay."""
    u: np.ndarray
    """(M, 2) setpoints sent, input units."""
    t: np.ndarray
    """(N,) sample times: the vehicle's time stamps on the wall clock (the clock line, see
    the module's text)."""
    pos_ne: np.ndarray
    """(N, 2) position, m (north, east)."""
    vel_ne: np.ndarray
    """(N, 2) velocity, m/s."""
    start_ne: np.ndarray
    """Where the excitation started, m."""
    t_start: float
    t_end: float
    max_distance_m: float
    """Largest distance from the start measured during the excitation, m."""
    max_speed_m_s: float
    """Largest horizontal speed measured during the excitation, m/s."""
    link_delay_s: float = 0.0
    """One-way delay of a setpoint to the vehicle (TIMESYNC), added to ``t_u``, s."""
    params: dict = dataclasses.field(default_factory=dict)
    """The autopilot parameters that shape its response (:data:`SHAPING_PARAMS`), as the
    vehicle answered them: written as the profile's ``[identified_at]``."""

    def save(self, path: Path) -> None:
        """The recording as ``.npz`` (``t_u, u, t, pos_ne, vel_ne, start_ne, link_delay_s``)."""
        np.savez(path, t_u=self.t_u, u=self.u, t=self.t, pos_ne=self.pos_ne, vel_ne=self.vel_ne,
                 start_ne=self.start_ne, link_delay_s=self.link_delay_s)


def _feedback(kind: str, offset_ne: np.ndarray, vel_ne: np.ndarray, dead_zone_m: float = 0.0) -> np.ndarray:
    """The weak return-to-start component of the command; for a velocity input nothing within
    ``dead_zone_m`` of the start along an axis, ``KP_VELOCITY`` times the excess beyond."""
    if kind == "velocity":
        excess = np.maximum(np.abs(offset_ne) - dead_zone_m, 0.0)
        return -KP_VELOCITY * np.sign(offset_ne) * excess
    acc = -KP_ACCEL * offset_ne - KD_ACCEL * vel_ne
    return acc if kind == "acceleration" else acc / GRAVITY_M_S2


def _bound(bound, kind: str, max_speed_m_s: float, u: np.ndarray) -> np.ndarray:
    """The profile's bound, and for a velocity input ``--max-speed``."""
    u = bound.apply(u)[0]
    if kind == "velocity":
        speed = float(np.linalg.norm(u))
        if speed > max_speed_m_s:
            u = u * (max_speed_m_s / speed)
    return u


class _Abort(GfmavError):
    """The excitation was stopped for safety."""


class _Streamer:
    """Streams setpoints at the plan's rate: hold until :meth:`start`, then the excitation
    until :meth:`stop`; records what it sends and checks the vehicle against the bounds."""

    def __init__(self, v, strategy, profile: VehicleProfile, plan: IdentifyPlan,
                 excitation: Excitation, centre_ne: np.ndarray, alt_m: float):
        from gfmav.sampled_sim import bound_for

        self.v, self.strategy, self.profile, self.plan = v, strategy, profile, plan
        self.bound = bound_for(profile)
        self.excitation = excitation
        self.centre = np.asarray(centre_ne, float).copy()
        self.alt_m = alt_m
        self.t_u: list[float] = []
        self.u: list[np.ndarray] = []
        self.t_start: float | None = None
        self.exciting = False
        self.abort: _Abort | None = None
        self.aborted = asyncio.Event()
        self.max_distance = 0.0
        self.max_speed = 0.0
        self.dead_zone_m = ARDUPILOT_DEAD_ZONE_FRACTION * plan.max_distance_m if shaped_velocity(profile) else 0.0

    def start(self) -> float:
        self.t_start = time.time()
        self.exciting = True
        return self.t_start

    def stop(self) -> None:
        self.exciting = False

    def _check(self, s, now: float | None) -> None:
        """The bounds, and at ``now`` (``None``: not now) the telemetry's age."""
        plan = self.plan
        if now is not None:
            if now - s.t_rx > SAMPLE_STALE_S:
                raise _Abort(f"vehicle telemetry lost for {now - s.t_rx:.1f} s during the excitation")
            # with fresh telemetry the link is up: only a long silence of the heartbeat counts
            # (an agent's rule; a 1 Hz heartbeat late under load is not a lost vehicle)
            hb = self.v.heartbeat_age(now)
            if hb > HEARTBEAT_LOST_S:
                raise _Abort(f"vehicle heartbeat lost for {hb:.1f} s during the excitation "
                             "(telemetry still arrives)")
        dist = float(np.linalg.norm(s.pos_ne - self.centre))
        speed = float(np.linalg.norm(s.vel_ne))
        self.max_distance = max(self.max_distance, dist)
        self.max_speed = max(self.max_speed, speed)
        if dist > plan.max_distance_m:
            raise _Abort(f"vehicle {dist:.2f} m from the start, beyond --max-distance "
                         f"{plan.max_distance_m:g} m")
        limit = plan.max_speed_m_s * (VELOCITY_OVERSHOOT if self.profile.input == "velocity" else 1.0)
        if speed > limit:
            raise _Abort(f"vehicle at {speed:.2f} m/s, beyond {limit:g} m/s (--max-speed "
                         f"{plan.max_speed_m_s:g})")

    def see(self, s) -> None:
        """Every sample the link hands over (:class:`_Tap`), not only the one a command reads:
        a sample between two commands once went 0.6 mm beyond --max-distance unchecked."""
        if self.exciting and self.abort is None:
            try:
                self._check(s, s.t_rx)
            except _Abort as e:
                self.abort = e
                self.aborted.set()

    def command(self, now: float, stalled: bool = False) -> np.ndarray:
        """The setpoint at ``now``; ``stalled``: this process has just not run for longer
        than a few periods, so the latest sample's age says nothing about the link."""
        s = self.v.sample
        offset = s.pos_ne - self.centre
        u = _feedback(self.profile.input, offset, s.vel_ne, self.dead_zone_m)
        if self.exciting and self.abort is None:
            try:
                self._check(s, None if stalled else now)
            except _Abort as e:
                self.abort = e
                self.aborted.set()
            else:
                u = u + self.excitation(now - self.t_start, offset)
        return _bound(self.bound, self.profile.input, self.plan.max_speed_m_s, u)

    async def run(self) -> None:
        period = 1.0 / self.plan.rate_hz
        loop = asyncio.get_running_loop()
        due = loop.time()
        last = None
        while True:
            if self.v.sample is not None:
                now = time.time()
                stalled = last is not None and now - last > max(3 * period, 0.1)
                last = now
                u = self.command(now, stalled)
                msg = self.strategy.setpoint(self.v, self.profile.input, u, self.alt_m, 0)
                self.t_u.append(time.time())
                self.u.append(u)
                self.v.send(msg)
            due += period
            delay = due - loop.time()
            if delay < -period:
                due = loop.time()  # a stalled loop does not send a burst to catch up
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))


class _Tap:
    """Records, while :attr:`recording`, every LOCAL_POSITION_NED sample the vehicle client
    makes and every TIMESYNC reply, as the link hands them over (none is missed)."""

    def __init__(self, v):
        from gfmav.mavlink.codec import mavlink2 as ml

        self.v = v
        self.recording = False
        self.samples: list = []
        self.on_sample = None
        """Called with every recorded sample (the streamer's limits)."""
        self.timesync: list[tuple[float, float]] = []
        """``(tc1, ts1)`` in s: when the vehicle handled our request (its clock), when we sent it."""
        self._local, self._sync = ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, ml.MAVLINK_MSG_ID_TIMESYNC
        self._handle = v.link.on_message
        v.link.on_message = self._on_message

    def _on_message(self, m, t_rx: float) -> None:
        before = self.v.sample
        self._handle(m, t_rx)
        if not self.recording:
            return
        mid = m.get_msgId()
        if mid == self._local and self.v.sample is not before:
            self.samples.append(self.v.sample)
            if self.on_sample is not None:
                self.on_sample(self.v.sample)
        elif (mid == self._sync and m.tc1 != 0 and m.ts1 > 0 and self.v.sysid is not None
              and m.get_srcSystem() == self.v.sysid):
            self.timesync.append((m.tc1 * 1e-9, m.ts1 * 1e-9))

    def clock_map(self):
        """Wall time of a vehicle time: ``t ↦ t + c0 + c1 t`` (see the module's text)."""
        return clock_map([s.t_vehicle for s in self.samples], [s.t_rx for s in self.samples])

    def link_delay(self, to_wall) -> float:
        """Median one-way delay of our messages to the vehicle's handling of them, on the
        clock ``to_wall(vehicle time)`` (0 without TIMESYNC replies)."""
        delays = [to_wall(tc1) - ts1 for tc1, ts1 in self.timesync]
        delays = [d for d in delays if -0.005 < d < 0.5]
        return max(float(np.median(delays)), 0.0) if delays else 0.0


SHAPING_PARAMS = {"ardupilot": ("WP_ACC", "PSC_JERK_NE", "WPNAV_ACCEL", "PSC_JERK_XY"),
                  "px4": ("MPC_ACC_HOR", "MPC_JERK_MAX")}
"""Parameters read before the excitation and recorded in the profile's ``[identified_at]``:
ArduCopter's GUIDED shaping (4.8 names, then the older ones), PX4's horizontal acceleration and
jerk limits of its offboard velocity control. Those a vehicle does not answer are left out."""
CLOCK_BIN_S = 2.0
"""Width of the bins whose smallest ``t_received − t_vehicle`` set the clock line, s."""


def clock_map(t_vehicle, t_received):
    """``t ↦ t + c0 + c1 t``: vehicle time to wall time, under every ``t_received − t_vehicle``
    and through the smallest of each :data:`CLOCK_BIN_S` (one offset when the flight spans
    fewer than two bins)."""
    tv = np.asarray(t_vehicle, float)
    if tv.size == 0:
        return lambda t: float(t)
    d = np.asarray(t_received, float) - tv
    bins = np.floor((tv - tv[0]) / CLOCK_BIN_S).astype(int)
    lows = [int(np.flatnonzero(bins == b)[np.argmin(d[bins == b])]) for b in np.unique(bins)]
    if len(lows) >= 2:
        c1, c0 = np.polyfit(tv[lows], d[lows], 1)
    else:
        c1, c0 = 0.0, float(d.min())
    c0 -= max(float(np.max(c0 + c1 * tv - d)), 0.0)
    return lambda t: float(t) + c0 + c1 * float(t)


async def _gcs_heartbeat(v, timesync: bool = False) -> None:
    """HEARTBEAT at 1 Hz (a ground station's); with ``timesync``, TIMESYNC at 4 Hz."""
    from gfmav.mavlink.codec import mavlink2 as ml

    k = 0
    while True:
        if k % 4 == 0:
            v.send(v.link.mav.heartbeat_encode(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0,
                                               ml.MAV_STATE_ACTIVE))
        if timesync:
            v.send_timesync()
        k += 1
        await asyncio.sleep(0.25)


def _check_autopilot(v, profile: VehicleProfile) -> None:
    from gfmav.mavlink.codec import mavlink2 as ml

    expected = {"px4": ml.MAV_AUTOPILOT_PX4, "stub": ml.MAV_AUTOPILOT_PX4,
                "ardupilot": ml.MAV_AUTOPILOT_ARDUPILOTMEGA}[profile.autopilot]
    if v.heartbeat.autopilot != expected:
        raise LinkError(f"vehicle {v.sysid} on {v.link.url} reports autopilot {v.heartbeat.autopilot}, "
                        f"the profile {profile.name} expects {profile.autopilot}")


async def _home(url: str, system_id: int | None, profile: VehicleProfile, plan: IdentifyPlan,
                log) -> tuple[GeoPoint, int]:
    """The vehicle's home (the frame's origin: altitudes are above it) and its system id.

    The runtime's vehicle client measures positions against an origin given when it is
    created; here there is no mission, so a first connection asks the vehicle for its home.
    """
    from gfmav.mavlink.codec import mavlink2 as ml
    from gfmav.runtime.autopilot import READY_TIMEOUT_S
    from gfmav.runtime.vehicle import VehicleClient

    v = VehicleClient(url, GeoPoint(0.0, 0.0, 0.0), system_id)
    await v.open()
    beat = asyncio.create_task(_gcs_heartbeat(v))
    try:
        await v.wait_heartbeat(plan.heartbeat_timeout_s)
        _check_autopilot(v, profile)
        with contextlib.suppress(LinkError):
            await v.set_message_interval(ml.MAVLINK_MSG_ID_HOME_POSITION, 0.5)
        deadline = time.time() + READY_TIMEOUT_S
        while v.home is None:
            if time.time() > deadline:
                raise LinkError(f"vehicle {v.sysid}: no HOME_POSITION within {READY_TIMEOUT_S:g} s")
            v.send(v.link.mav.command_long_encode(v.sysid, 1, ml.MAV_CMD_REQUEST_MESSAGE, 0,
                                                  ml.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
            for _ in range(20):
                if v.home is not None:
                    break
                await asyncio.sleep(0.05)
        log(f"vehicle {v.sysid} ({profile.autopilot}) home {v.home.lat_deg:.7f}, "
            f"{v.home.lon_deg:.7f}, {v.home.alt_m:.1f} m")
        return v.home, v.sysid
    finally:
        beat.cancel()
        v.close()
        await asyncio.sleep(0.05)  # the transport lets its socket go on the loop's next turns


async def _request_streams(v, log) -> None:
    await v.request_streams(TELEMETRY_HZ, log)


async def fly_excitation(profile: VehicleProfile, url: str, plan: IdentifyPlan,
                         system_id: int | None = None, log=print) -> Flight:
    """Prepare the vehicle, fly the excitation, leave it holding; the recording.

    Raises
    ------
    GfmavError
        No heartbeat, a refusal of the autopilot, or an abort (the vehicle is then holding).
    """
    from gfmav.runtime.autopilot import strategy_for
    from gfmav.runtime.vehicle import VehicleClient

    amplitude = plan.amplitude if plan.amplitude is not None else default_amplitude(profile, plan)
    shaped = shaped_velocity(profile)
    excitation = Excitation(plan.excitation, amplitude, plan.duration_s, plan.max_distance_m, plan.seed,
                            dwell_s=ARDUPILOT_STEP_DWELL_S if shaped else STEP_DWELL_S, one_axis=shaped)
    home, sysid = await _home(url, system_id, profile, plan, log)
    strategy = strategy_for(profile.autopilot, profile.frame, log)
    v = VehicleClient(url, home, sysid)
    await v.open()
    tasks = [asyncio.create_task(_gcs_heartbeat(v, timesync=True))]
    tap = _Tap(v)
    streamer = None
    try:
        await v.wait_heartbeat(plan.heartbeat_timeout_s)
        await _request_streams(v, log)
        alt = plan.altitude_m if strategy.takes_off else 0.0
        log(f"preparing vehicle {v.sysid} ({strategy.name}): arm"
            + (f", climb to {alt:g} m" if strategy.takes_off else ""))
        await strategy.prepare(v, alt)
        params = await v.read_params(SHAPING_PARAMS.get(profile.autopilot, ()), timeout_s=0.7, rounds=2)
        if params:
            log("parameters: " + ", ".join(f"{k} {val:g}" for k, val in params.items()))
        centre = v.sample.pos_ne.copy()
        streamer = _Streamer(v, strategy, profile, plan, excitation, centre, alt)
        tap.on_sample = streamer.see
        tasks.append(asyncio.create_task(streamer.run()))
        await asyncio.sleep(HOLD_BEFORE_ENGAGE_S)
        await strategy.engage(v)
        log(f"{strategy.mode_name(v)} confirmed; {plan.excitation} excitation of "
            f"{amplitude:g} {UNIT[profile.input]} for {plan.duration_s:g} s")
        tap.recording = True
        t_start = streamer.start()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(streamer.aborted.wait(), plan.duration_s)
        t_end = time.time()
        tap.recording = False
        streamer.stop()
        if streamer.abort is not None:
            raise streamer.abort
    finally:
        if streamer is not None and v.alive:
            try:
                await asyncio.wait_for(strategy.release(v, "hold"), 8.0)
                log(f"released in {strategy.mode_name(v)}")
            except (TimeoutError, GfmavError) as e:
                log(f"warning: could not switch to hold: {e}")
        for task in tasks:
            task.cancel()
        v.close()
    # one clock line for the whole flight (under the observed delays) keeps the vehicle's
    # time stamps in order on the wall clock; a setpoint acts when the vehicle handles it,
    # the link's one-way delay (TIMESYNC, on the same clock) after it was sent
    to_wall = tap.clock_map()
    keep = [s for s in tap.samples if t_start <= to_wall(s.t_vehicle) <= t_end]
    link = tap.link_delay(to_wall)
    t_u = np.array(streamer.t_u) + link
    sent = t_u <= t_end
    return Flight(
        t_u=t_u[sent], u=np.array(streamer.u)[sent].reshape(-1, 2),
        t=np.array([to_wall(s.t_vehicle) for s in keep]),
        pos_ne=np.array([s.pos_ne for s in keep]).reshape(-1, 2),
        vel_ne=np.array([s.vel_ne for s in keep]).reshape(-1, 2), start_ne=streamer.centre,
        t_start=t_start, t_end=t_end, max_distance_m=streamer.max_distance,
        max_speed_m_s=streamer.max_speed, link_delay_s=link, params=params)
