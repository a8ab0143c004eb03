"""``gfmav identify``: fly a short, bounded excitation and fit a vehicle profile to it.

Starting from an existing profile (autopilot, frame, input kind, limits), the command
connects to the vehicle, prepares it as the agent does (heartbeat, telemetry streams, arm,
take off to ``--altitude``), streams hold setpoints, engages the external mode
(OFFBOARD/GUIDED) and then streams an excitation of the profile's input kind at
``--rate-hz``, recording every setpoint it sends and every LOCAL_POSITION_NED sample. At
the end it lets the vehicle hold (HOLD/LOITER), fits the closed-loop model with
:func:`gfmav.core.identify.fit_closed_loop`, prints the fit and writes a profile that
:func:`gfmav.vehicle.load_vehicle` reads (the limits and stub parameters of the starting
profile, no gains: those of the old model would not fit the new one).

Times: a sample's time is the vehicle's ``time_boot_ms`` carried to the wall clock by the
line under the ``t_received − t_vehicle`` of the flight (the least-squares line through the
smallest of each :data:`CLOCK_BIN_S`, lowered to pass under them all: an offset and a rate,
so the samples stay in order; PX4 SIH's lockstep clock drifted 0.38 s against the wall clock
over a 40 s flight, which one offset took for a delay that changed sign); a setpoint's time is
when it was sent plus the link's one-way delay, the median over the flight of TIMESYNC
round trips on the same clock, i.e. when the vehicle acted on it. A millisecond of error
here is a millisecond of apparent delay: against the stub it moves a fitted ``tau`` of
0.5 s by 0.2 % and a drag of 0.3 1/s by 1 %.

The excitation, per axis, is ``u = amplitude · s(t) + feedback``:

- ``steps``: ``s = ±1``, alternating, each level held for 0.6-1.8 s drawn at random (north
  and east independently, ``--seed``); a level due while the vehicle is more than 40 % of
  ``--max-distance`` from the start along that axis points back towards it;
- ``chirp``: a logarithmic sweep from 0.1 to 2 Hz, north sweeping up and east down, with
  1 s ramps at either end;
- ``reversals`` (velocity inputs): large reversals and stops at the full amplitude
  (:data:`REVERSAL_BLOCK`, default amplitude ``--max-speed``), the regime in which an
  autopilot's acceleration and jerk bounds decide how fast a vehicle brakes; the fit keeps the
  starting profile's lag and delay and fits ``shaping_accel_m_s2`` and ``shaping_jerk_m_s3``
  (:func:`gfmav.core.identify.fit_shaping`), with the delay refitted when ``--delay`` is given;
- the feedback pulls towards the start point: ``−0.3 e`` (m/s per m) for a velocity input,
  ``−1.0 e − 1.4 v`` (m/s², divided by g for a tilt) for an acceleration or attitude input.

An ArduPilot velocity input is excited differently. ArduCopter's GUIDED mode passes each
velocity setpoint through jerk- and acceleration-limited shaping (one acceleration limit for
the horizontal vector) and tracks a position target built from the shaped velocity: a
reversal starts after ~0.3 s and takes well over a second to complete. So its steps are
smaller (0.8 m/s by default), held 2.5-4 s, and move one axis at a time: blocks of the levels
``s, −s, 0`` on north, then on east, and so on (``s`` pointing back to the start when the
vehicle is off it along that axis); the return-to-start pull is a dead zone, nothing within
half of ``--max-distance`` of the start along an axis and ``−0.3`` (m/s per m) beyond; the
delay search goes up to 1 s (:data:`ARDUPILOT_MAX_DELAY_S`, ``--max-delay``).

The written profile holds the delay-free lag as its ``(A, B, C)`` and the fitted input delay
as its top-level ``delay_s`` (applied by the offline twin); with ``--pade`` the delay is
instead folded into the model as a first-order Padé state per axis.

The command is bounded to the profile's limits and, for a velocity input, to
``--max-speed``. The flight is aborted (back to hold, no profile written) when the vehicle
gets farther than ``--max-distance`` from the start, faster than ``--max-speed`` (1.5 times
that for a velocity input, which may overshoot its setpoint), or when its telemetry stops
for 0.5 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gfmav.errors import ConfigError, GfmavError, LinkError
from gfmav.mavlink.geo import GeoPoint
from gfmav.runtime.lifecycle import HEARTBEAT_LOST_S
from gfmav.runtime.priority import raised_priority
from gfmav.vehicle import GRAVITY_M_S2, VehicleProfile, load_vehicle
from gfmav.vehicle import MAX_DELAY_S as PROFILE_MAX_DELAY_S

__all__ = ["IdentifyPlan", "Flight", "Excitation", "fly_excitation", "identify", "shaped_velocity",
           "default_max_delay", "profile_toml", "fit_json", "fit_text", "add_subcommands", "EXCITATIONS"]

EXCITATIONS = ("steps", "chirp", "reversals")
TELEMETRY_HZ = 50.0
"""Rate requested for LOCAL_POSITION_NED during the flight."""
HOLD_BEFORE_ENGAGE_S = 1.5
"""Hold setpoints streamed before the external mode is requested (PX4 needs 1 s)."""
SAMPLE_STALE_S = 0.5
"""Telemetry older than this aborts the excitation, judged by a loop that has been running:
after a stall of this process its telemetry waits in the socket, read one datagram per turn
of the event loop (a CI run beside a flying mission went 0.9-1.0 s without running and took
its vehicle's telemetry for lost)."""
DEFAULT_AMPLITUDE = {"velocity": 1.0, "acceleration": 1.0, "attitude": 0.08}
"""Default excitation amplitude per input kind (m/s, m/s², rad)."""
UNIT = {"velocity": "m/s", "acceleration": "m/s^2", "attitude": "rad"}
KP_VELOCITY = 0.3
"""Return-to-start gain of a velocity input, (m/s)/m."""
ARDUPILOT_VELOCITY_AMPLITUDE = 0.8
"""Default step of an ArduPilot velocity input, m/s: small enough that ArduCopter's jerk- and
acceleration-limited shaping stays close to a linear lag."""
ARDUPILOT_DEAD_ZONE_FRACTION = 0.5
"""For an ArduPilot velocity input the return-to-start pull acts only beyond this fraction of
``--max-distance`` from the start along an axis (and then as ``KP_VELOCITY`` times the excess):
inside, the held levels are the steps alone."""
ARDUPILOT_MAX_DELAY_S = 1.0
"""Default upper end of the delay search for an ArduPilot velocity input, s (GUIDED's shaping
and position tracker act like ~0.5 s of delay ahead of a ~0.45 s lag)."""
KP_ACCEL, KD_ACCEL = 1.0, 1.4
"""Return-to-start gains of an acceleration input, (m/s²)/m and (m/s²)/(m/s)."""
STEP_DWELL_S = (0.6, 1.8)
ARDUPILOT_STEP_DWELL_S = (2.5, 4.0)
"""Step dwell for an ArduPilot velocity input: its GUIDED setpoints go through jerk- and acceleration-limited
shaping and a position-stabilised tracker (a 3 m/s reversal takes ~1.4 s to complete, with
~0.3 s before it starts), so levels held 0.6-1.8 s never settle and the stabiliser's
accumulated position error drives the vehicle against the current level; a first-order fit
of such a flight is meaningless."""
STEP_BLOCK = (1.0, -1.0, 0.0)
"""Levels, times ``s``, of one block of a one-axis-at-a-time step excitation."""
REVERSAL_BLOCK = ((1.0, 1.0), (-1.0, 2.0), (1.0, 1.0), (0.0, 1.0))
"""Levels and holds, in units of the amplitude and :data:`REVERSAL_LEG_S`, of one block of the
``reversals`` excitation: out at full speed, back through the start at full speed the other
way (a reversal of twice the amplitude, as two followers meeting head-on brake), out again to
the start, and stop (a brake from full speed to rest). Blocks go north, east, then along the
diagonal."""
REVERSAL_LEG_S = 3.0
"""Hold of one leg of the ``reversals`` excitation, s: long enough to reach the full speed
under ArduCopter's acceleration bound (3 m/s at 2.5 m/s² takes 1.2 s, plus the jerk ramp)."""
CHIRP_HZ = (0.1, 2.0)
CHIRP_RAMP_S = 1.0
RETURN_FRACTION = 0.4
"""A step level due beyond this fraction of ``--max-distance`` points back to the start."""
VELOCITY_OVERSHOOT = 1.5
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class IdentifyPlan:
    """What to fly."""

    excitation: str = "steps"
    """``steps`` or ``chirp``."""
    amplitude: float | None = None
    """Excitation amplitude in the input's unit (default :data:`DEFAULT_AMPLITUDE`)."""
    duration_s: float = 20.0
    """Length of the excitation, s."""
    max_speed_m_s: float = 3.0
    """Largest commanded speed (velocity input) and abort threshold, m/s."""
    max_distance_m: float = 10.0
    """Abort beyond this horizontal distance from the start, m."""
    altitude_m: float = 5.0
    """Altitude above home to fly at (multirotors), m."""
    rate_hz: float = 50.0
    """Setpoint rate, Hz."""
    seed: int = 1
    """Seed of the step sequence."""
    heartbeat_timeout_s: float = 30.0
    """How long to wait for the vehicle's first heartbeat, s."""
    max_delay_s: float | None = None
    """Upper end of the delay search, s (default :func:`default_max_delay`)."""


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


class Excitation:
    """The excitation signal ``amplitude · s(t)`` per axis (see the module docstring).

    Parameters
    ----------
    kind : str
        ``steps`` or ``chirp``.
    amplitude : float
        In the input's unit.
    duration_s : float
    max_distance_m : float
        Steps due beyond :data:`RETURN_FRACTION` of it point back to the start.
    seed : int
    dwell_s : (float, float)
        Range of a step level's hold, s.
    one_axis : bool
        Steps on one axis at a time: blocks of :data:`STEP_BLOCK` times ``±1`` on north, then
        on east, alternating (the other axis at 0); ``s`` of a block points back to the start
        when the vehicle is more than 10 % of ``max_distance_m`` off it along that axis.
    """

    def __init__(self, kind: str, amplitude: float, duration_s: float, max_distance_m: float,
                 seed: int = 1, dwell_s: tuple[float, float] = STEP_DWELL_S, one_axis: bool = False):
        if kind not in EXCITATIONS:
            raise ConfigError(f"--excitation must be one of {', '.join(EXCITATIONS)}, got {kind!r}")
        self.kind = kind
        self.amplitude = float(amplitude)
        self.duration_s = float(duration_s)
        self.max_distance_m = float(max_distance_m)
        self.dwell_s = (float(dwell_s[0]), float(dwell_s[1]))
        self.one_axis = bool(one_axis)
        self._rng = np.random.default_rng(seed)
        self._sign = self._rng.choice([-1.0, 1.0], size=2)
        self._next = self._rng.uniform(*self.dwell_s, size=2) / 2
        # one axis at a time: the level index (within blocks), its end, the level now
        self._k, self._k_end, self._level, self._s = 0, 0.0, np.zeros(2), 1.0

    def __call__(self, t: float, offset_ne: np.ndarray) -> np.ndarray:
        """The excitation at ``t`` s after its start, with the vehicle ``offset_ne`` m from
        the start."""
        if not 0.0 <= t <= self.duration_s:
            return np.zeros(2)
        if self.kind == "chirp":
            return self.amplitude * self._chirp(t)
        if self.kind == "reversals":
            return self.amplitude * reversal_level(t)
        if self.one_axis:
            while t >= self._k_end:
                self._advance(offset_ne)
            return self.amplitude * self._level.copy()
        for j in range(2):
            while t >= self._next[j]:
                self._sign[j] = -self._sign[j]
                off = float(offset_ne[j])
                if abs(off) > RETURN_FRACTION * self.max_distance_m:
                    self._sign[j] = -math.copysign(1.0, off)
                self._next[j] += self._rng.uniform(*self.dwell_s)
        return self.amplitude * self._sign.copy()

    def _advance(self, offset_ne: np.ndarray) -> None:
        """The next level of a one-axis-at-a-time excitation."""
        block, i = divmod(self._k, len(STEP_BLOCK))
        j = block % 2
        off = float(offset_ne[j])
        if i == 0:
            far = abs(off) > 0.1 * self.max_distance_m
            self._s = -math.copysign(1.0, off) if far else float(self._rng.choice([-1.0, 1.0]))
        value = STEP_BLOCK[i] * self._s
        if value != 0 and abs(off) > RETURN_FRACTION * self.max_distance_m:
            value = -math.copysign(1.0, off)
        self._level = np.zeros(2)
        self._level[j] = value
        self._k_end += self._rng.uniform(*self.dwell_s)
        self._k += 1

    def _chirp(self, t: float) -> np.ndarray:
        f0, f1 = CHIRP_HZ
        T = self.duration_s
        r = math.log(f1 / f0) / T
        up = 2 * math.pi * f0 * math.expm1(r * t) / r
        # the down sweep: instantaneous frequency f1 e^{-r t}
        down = 2 * math.pi * f1 * -math.expm1(-r * t) / r
        ramp = min(1.0, t / CHIRP_RAMP_S, (T - t) / CHIRP_RAMP_S)
        return ramp * np.array([math.sin(up), math.sin(down)])


def reversal_level(t: float) -> np.ndarray:
    """``s(t)`` of the ``reversals`` excitation (north, east), ``t`` s after its start."""
    legs = [(level, hold * REVERSAL_LEG_S) for level, hold in REVERSAL_BLOCK]
    block_s = sum(h for _, h in legs)
    block, r = divmod(t, block_s)
    level = 0.0
    for value, hold in legs:
        level = value
        if r < hold:
            break
        r -= hold
    direction = (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 1.0]) / math.sqrt(2.0))
    return level * direction[int(block) % 3]


def shaped_velocity(profile: VehicleProfile) -> bool:
    """An ArduPilot velocity input: GUIDED's jerk- and acceleration-limited setpoint shaping
    (see the module's documentation)."""
    return profile.autopilot == "ardupilot" and profile.input == "velocity"


def default_max_delay(profile: VehicleProfile) -> float:
    """Upper end of the delay search: :data:`ARDUPILOT_MAX_DELAY_S` for an ArduPilot velocity
    input, else :data:`gfmav.core.identify.MAX_DELAY_S`."""
    from gfmav.core.identify import MAX_DELAY_S

    return ARDUPILOT_MAX_DELAY_S if shaped_velocity(profile) else MAX_DELAY_S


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


def default_amplitude(profile: VehicleProfile, plan: IdentifyPlan | None = None) -> float:
    """The excitation amplitude without ``--amplitude``, in the input's unit (``reversals``:
    ``--max-speed``)."""
    if plan is not None and plan.excitation == "reversals":
        return min(plan.max_speed_m_s, profile.limits.speed_m_s)
    return ARDUPILOT_VELOCITY_AMPLITUDE if shaped_velocity(profile) else DEFAULT_AMPLITUDE[profile.input]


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


def identify(profile: VehicleProfile, flight: Flight, order: int, estimate_delay: bool,
             max_delay_s: float | None = None):
    """The fit of a flight (:func:`gfmav.core.identify.fit_closed_loop`); the delay searched
    in ``[0, max_delay_s]`` (default :func:`default_max_delay`)."""
    from gfmav.core.identify import fit_closed_loop

    t = flight.t
    if t.shape[0] > 1:
        ok = np.concatenate([[True], np.diff(t) > 0])  # a repeated vehicle time stamp
        t, pos, vel = t[ok], flight.pos_ne[ok], flight.vel_ne[ok]
    else:
        pos, vel = flight.pos_ne, flight.vel_ne
    try:
        return fit_closed_loop(t, flight.u, pos, vel, t_u=flight.t_u, input_kind=profile.input,
                               order=order, estimate_delay=estimate_delay,
                               max_delay_s=default_max_delay(profile) if max_delay_s is None else max_delay_s)
    except ValueError as e:
        raise GfmavError(f"the flight's recording cannot be fitted: {e}") from None


def identify_shaping(profile: VehicleProfile, flight: Flight, fit_delay: bool,
                     max_delay_s: float | None = None):
    """The shaping bounds of a ``reversals`` flight (:func:`gfmav.core.identify.fit_shaping`),
    the profile's lag kept."""
    from gfmav.core.identify import fit_shaping

    t = flight.t
    ok = np.concatenate([[True], np.diff(t) > 0]) if t.shape[0] > 1 else np.ones(t.shape[0], bool)
    lim = profile.limits
    try:
        return fit_shaping(profile.model, flight.t_u, flight.u, t[ok], flight.pos_ne[ok], flight.vel_ne[ok],
                           delay_s=profile.delay_s, accel_m_s2=lim.shaping_accel_m_s2,
                           jerk_m_s3=lim.shaping_jerk_m_s3, fit_delay=fit_delay,
                           max_delay_s=default_max_delay(profile) if max_delay_s is None else max_delay_s)
    except ValueError as e:
        raise GfmavError(f"the flight's recording cannot be fitted: {e}") from None


# --------------------------------------------------------------------------- output


def _num(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise GfmavError(f"the fit gave a non-finite model entry ({x!r}); not written")
    if x == 0.0:
        return "0"
    return f"{x:.9g}"


def _matrix(a: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(_num(e) for e in row) + "]" for row in np.atleast_2d(a)) + "]"


def _params_text(fit) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in fit.params.items())


def _model_blocks(fit, pade: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The per-axis blocks written: the delay-free lag, or with ``pade`` the delay folded in."""
    return fit.pade_blocks() if pade else (fit.A_block, fit.B_block, fit.C_block)


def _state_names(fit, pade: bool = False) -> list[str]:
    names = ["p", "v"] + (["a"] if fit.order == 2 else [])
    if _model_blocks(fit, pade)[0].shape[0] > len(names):
        names.append("w")
    return names


def _when(flight: Flight | None, date: str | None) -> tuple[str, str]:
    """The date a profile is written (today by default) and ``"N s of "`` of its flight."""
    duration = f"{flight.t_end - flight.t_start:.1f} s of " if flight is not None else ""
    return date or time.strftime("%Y-%m-%d"), duration


def profile_toml(fit, profile: VehicleProfile, name: str, flight: Flight | None,
                 excitation: str, date: str | None = None, pade: bool = False) -> str:
    """The text of a vehicle profile holding ``fit``, with the limits of ``profile``.

    The model is the delay-free lag and the fitted delay the top-level ``delay_s``; with
    ``pade`` the delay (from :data:`gfmav.core.identify.DELAY_MIN_S` on) is a Padé state of
    the model instead, and no ``delay_s`` is written.
    """
    date, duration = _when(flight, date)
    description = (f"Identified by gfmav identify on {date} from {duration}{excitation} excitation "
                   f"of {profile.name} ({profile.input} input): order {fit.order}, {_params_text(fit)}; "
                   f"residual {fit.residual_vel_rms_m_s:.3g} m/s, {fit.residual_pos_rms_m:.3g} m; "
                   f"R2 {fit.r2_vel:.5f} (velocity), {fit.r2_pos:.5f} (position)")
    names = _state_names(fit, pade)
    A_block, B_block, C_block = _model_blocks(fit, pade)
    delay_key = not pade and fit.delay_s > 0
    state = ", ".join(f"{s}_{ax}" for ax in ("n", "e") for s in names)
    lines = [
        f"# Identified by gfmav identify on {date}: closed-loop model of the horizontal motion",
        f"# under {profile.input} setpoints, fitted to a {excitation} excitation flight of {profile.name}.",
        f"# Per axis: {_structure(fit)}.",
    ]
    if "w" in names:
        lines.append(f"# The input delay d = {fit.delay_s:.4g} s is a first-order Pade state w: "
                     f"w' = -(2/d) w + u, delayed input (4/d) w - u.")
    elif delay_key:
        lines.append("# The model is the delay-free lag; delay_s is the inner loop's input delay d "
                     "(applied by the offline twin).")
    lines += [
        f"name = {json.dumps(name)}",
        f"description = {json.dumps(description)}",
        f"autopilot = {json.dumps(profile.autopilot)}",
        f"frame = {json.dumps(profile.frame)}",
        f"input = {json.dumps(profile.input)}",
    ]
    if delay_key:
        lines.append(f"delay_s = {_num(fit.delay_s)}")
    lines += [
        "",
        "[model]",
        f"# state [{state}]",
        f"A = {{ kron_eye = 2, block = {_matrix(A_block)} }}",
        f"B = {{ kron_eye = 2, block = {_matrix(B_block)} }}",
        f"C = {{ kron_eye = 2, block = {_matrix(C_block)} }}",
        "",
        "[limits]",
    ]
    lim = profile.limits
    lines += [f"{k} = {_num(getattr(lim, k))}" for k in ("speed_m_s", "accel_m_s2", "tilt_rad", "climb_m_s")]
    lines += [f"{k} = {_num(getattr(lim, k))}" for k in ("shaping_accel_m_s2", "shaping_jerk_m_s3")
              if getattr(lim, k) is not None]
    lines += ["", "[stub]"]
    st = profile.stub
    lines += [f"{k} = {_num(getattr(st, k))}" for k in ("alt_tau_s", "tracker_kp", "tracker_kv", "boot_delay_s")]
    if flight is not None and flight.params:
        lines += ["", "[identified_at]"] + [f"{k} = {_num(val)}" for k, val in sorted(flight.params.items())]
    return "\n".join(lines) + "\n"


def _set_key(text: str, key: str, value: str, table: str | None, after: str | None = None) -> str:
    """``key = value`` in ``table`` (None: the top level) of a profile's text: replaced where
    it is, else inserted after the line starting with ``after`` or at the table's start."""
    lines = text.splitlines()
    current, first, anchor = None, None, None
    for k, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("[") and not stripped.startswith("[["):
            current = stripped.strip("[]").strip()
            if current == table:
                first = k
            continue
        if current == table and re.match(rf"{re.escape(key)}\s*=", stripped):
            lines[k] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
        if current == table and after is not None and stripped.startswith(after):
            anchor = k
    if anchor is None:
        if table is None:
            raise GfmavError(f"profile text has no line starting {after!r} to put {key} after")
        if first is None:
            lines += ["", f"[{table}]"]
            first = len(lines) - 1
        anchor = first
    lines.insert(anchor + 1, f"{key} = {value}")
    return "\n".join(lines) + "\n"


def shaping_profile_toml(fit, profile: VehicleProfile, name: str, flight: Flight | None,
                         fit_delay: bool, date: str | None = None) -> str:
    """The starting profile's text with the fitted shaping bounds (and delay), its name and
    description replaced, its model, limits and comments kept."""
    date, duration = _when(flight, date)
    description = (f"{profile.name} with the shaping bounds gfmav identify fitted on {date} to {duration}"
                   f"reversals: accel {fit.accel_m_s2:.4g} m/s^2, jerk {fit.jerk_m_s3:.4g} m/s^3, delay "
                   f"{fit.delay_s:.4g} s{'' if fit_delay else ' (kept)'}; velocity residual "
                   f"{fit.residual_vel_rms_m_s:.3g} m/s ({fit.start_residual_vel_rms_m_s:.3g} before)")
    text = Path(profile.path).read_text()
    header = (f"# Shaping bounds fitted by gfmav identify --excitation reversals on {date} "
              f"(the lag below kept from {profile.name}).\n")
    text = header + text
    text = _set_key(text, "name", json.dumps(name), None, after="name")
    text = _set_key(text, "description", json.dumps(description), None, after="name")
    if fit_delay:
        text = _set_key(text, "delay_s", _num(fit.delay_s), None, after="input")
    text = _set_key(text, "shaping_accel_m_s2", _num(fit.accel_m_s2), "limits")
    text = _set_key(text, "shaping_jerk_m_s3", _num(fit.jerk_m_s3), "limits")
    for key, value in sorted((flight.params if flight is not None else {}).items()):
        text = _set_key(text, key, _num(value), "identified_at")
    return text


def shaping_text(fit, profile: VehicleProfile, flight: Flight | None, plan: IdentifyPlan) -> str:
    from gfmav.core.identify import SHAPING_WINDOW_S

    out = [f"shaping bounds of {profile.name} from {plan.excitation} ({fit.windows} windows of "
           f"{SHAPING_WINDOW_S:g} s, each from the measured state)",
           f"  accel    : {fit.accel_m_s2:.4g} m/s^2 (was {_or_none(profile.limits.shaping_accel_m_s2)})",
           f"  jerk     : {fit.jerk_m_s3:.4g} m/s^3 (was {_or_none(profile.limits.shaping_jerk_m_s3)})",
           f"  delay    : {fit.delay_s:.4g} s (was {profile.delay_s:.4g})",
           f"  residual : velocity {fit.residual_vel_rms_m_s:.4g} m/s (the profile as it was: "
           f"{fit.start_residual_vel_rms_m_s:.4g}), R2 {fit.r2_vel:.5f}"]
    if fit.at_bound:
        out.append("  warning  : the search ended at a bound of a parameter: the flight does not "
                   "pin it down (a larger --amplitude, a longer --duration)")
    if flight is not None:
        out.append(f"  flight   : max distance {flight.max_distance_m:.2f} m (limit {plan.max_distance_m:g}), "
                   f"max speed {flight.max_speed_m_s:.2f} m/s (limit {plan.max_speed_m_s:g})")
    return "\n".join(out)


def _or_none(x) -> str:
    return "none" if x is None else f"{x:.4g}"


def _structure(fit) -> str:
    if fit.order == 1:
        return ("v' = (k u - v)/tau" if fit.input_kind == "velocity" else "v' = k u - c v") + \
            (", u delayed by d" if fit.delay_s > 0 else "")
    return ("v'' + 2 zeta omega v' + omega^2 v = k omega^2 u" if fit.input_kind == "velocity"
            else "tau a' = k u - c v - a") + (", u delayed by d" if fit.delay_s > 0 else "")


def _fit_dict(fit) -> dict:
    return {
        "params": fit.params, "den": fit.den.tolist(), "num": fit.num, "delay_s": fit.delay_s,
        "input_offset": fit.input_offset.tolist(),
        "poles": [[float(p.real), float(p.imag)] for p in fit.poles],
        "residual_vel_rms_m_s": fit.residual_vel_rms_m_s, "residual_pos_rms_m": fit.residual_pos_rms_m,
        "r2_vel": fit.r2_vel, "r2_pos": fit.r2_pos, "at_bound": fit.at_bound, "max_delay_s": fit.max_delay_s,
    }


def fit_json(fit, flight: Flight | None = None, profile_path: str | None = None) -> dict:
    """The JSON object of ``gfmav identify --json``."""
    out = {"input": fit.input_kind, "order": fit.order, **_fit_dict(fit),
           "per_axis": {a.axes: _fit_dict(a) for a in fit.per_axis},
           "A": fit.A.tolist(), "B": fit.B.tolist(), "C": fit.C.tolist(),
           "n_samples": fit.n_samples, "duration_s": fit.duration_s, "profile": profile_path}
    if flight is not None:
        out["flight"] = {"max_distance_m": flight.max_distance_m, "max_speed_m_s": flight.max_speed_m_s,
                         "setpoints": int(flight.t_u.shape[0]), "samples": int(flight.t.shape[0]),
                         "link_delay_s": flight.link_delay_s}
    return out


def _poles_text(poles) -> str:
    return ", ".join(f"{p.real:.4g}" if abs(p.imag) < 1e-12 else f"{p.real:.4g}{p.imag:+.4g}j" for p in poles)


def fit_text(fit, profile: VehicleProfile, flight: Flight | None, plan: IdentifyPlan) -> str:
    unit = UNIT[fit.input_kind]
    out = [f"identified {profile.name} ({fit.input_kind} input, order {fit.order}) from "
           f"{fit.duration_s:.1f} s of {plan.excitation} excitation, {fit.n_samples} samples",
           f"  both axes: {_params_text(fit)}"]
    out += [f"  {a.axes:9s}: {_params_text(a)}" for a in fit.per_axis]
    out += [f"  residual : velocity {fit.residual_vel_rms_m_s:.4g} m/s, position {fit.residual_pos_rms_m:.4g} m",
            f"  R2       : velocity {fit.r2_vel:.6f}, position {fit.r2_pos:.6f}",
            f"  poles    : {_poles_text(fit.poles)} 1/s" + (f", delay {fit.delay_s:.4g} s" if fit.delay_s else ""),
            "  offset   : " + ", ".join(f"{ax} {o:+.4g} {unit}" for ax, o in zip(("north", "east"), fit.input_offset,
                                                                               strict=True))]
    if fit.at_bound and fit.max_delay_s > 0 and fit.delay_s >= fit.max_delay_s * (1 - 1e-6):
        out.append(f"  warning  : the delay ended at the bound of its search, {fit.max_delay_s:g} s: "
                   f"widen it (--max-delay)")
    elif fit.at_bound:
        out.append(f"  warning  : the search ended at a bound (poles {_poles_text(fit.poles)}, delay "
                   f"{fit.delay_s:.3g} s): the flight does not support order {fit.order}"
                   + (" with a delay" if fit.delay_s else "") + "; try a lower order")
    if flight is not None:
        out.append(f"  flight   : max distance {flight.max_distance_m:.2f} m (limit {plan.max_distance_m:g}), "
                   f"max speed {flight.max_speed_m_s:.2f} m/s (limit {plan.max_speed_m_s:g}), "
                   f"link delay {flight.link_delay_s * 1e3:.2f} ms")
    return "\n".join(out)


# --------------------------------------------------------------------------- command line


def _plan(args, profile: VehicleProfile) -> IdentifyPlan:
    checks = [("--duration", args.duration, 3.0, None), ("--max-speed", args.max_speed, 0.0, None),
              ("--max-distance", args.max_distance, 0.0, None), ("--altitude", args.altitude, 0.0, None),
              ("--rate-hz", args.rate_hz, 10.0, 100.0), ("--timeout", args.timeout, 0.0, None)]
    for flag, value, lo, hi in checks:
        if not (math.isfinite(value) and value > lo and (hi is None or value <= hi)):
            bound = f"in ({lo:g}, {hi:g}]" if hi is not None else f"> {lo:g}"
            raise ConfigError(f"{flag} must be {bound}, got {value:g}")
    if args.order not in (1, 2):
        raise ConfigError(f"--order must be 1 or 2, got {args.order}")
    if args.excitation == "reversals" and profile.input != "velocity":
        raise ConfigError(f"--excitation reversals flies velocity setpoints; {profile.name} takes "
                          f"{profile.input} input")
    if args.max_delay is not None and not (math.isfinite(args.max_delay) and 0 < args.max_delay <= PROFILE_MAX_DELAY_S):
        raise ConfigError(f"--max-delay must be in (0, {PROFILE_MAX_DELAY_S:g}] s, got {args.max_delay:g}")
    if args.amplitude is not None:
        limit = {"velocity": min(profile.limits.speed_m_s, args.max_speed),
                 "acceleration": profile.limits.accel_m_s2, "attitude": profile.limits.tilt_rad}[profile.input]
        if not (math.isfinite(args.amplitude) and 0 < args.amplitude <= limit):
            raise ConfigError(f"--amplitude must be in (0, {limit:g}] {UNIT[profile.input]} for {profile.name} "
                              f"({profile.input} input), got {args.amplitude:g}")
    return IdentifyPlan(excitation=args.excitation, amplitude=args.amplitude, duration_s=args.duration,
                        max_speed_m_s=args.max_speed, max_distance_m=args.max_distance,
                        altitude_m=args.altitude, rate_hz=args.rate_hz, seed=args.seed,
                        heartbeat_timeout_s=args.timeout, max_delay_s=args.max_delay)


def _out_path(args, name: str) -> Path:
    out = Path(args.out) if args.out else Path("vehicles") / f"{name}.toml"
    if out.suffix != ".toml":
        raise ConfigError(f"--out must be a .toml file, got {out}")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists (--force replaces it)")
    return out


def cmd_identify(args) -> int:
    profile = load_vehicle(args.profile)
    plan = _plan(args, profile)
    name = args.name or (Path(args.out).stem if args.out else f"{profile.name}_identified")
    if not _NAME.match(name):
        raise ConfigError(f"--name must be letters, digits, '_', '-' or '.', got {name!r}")
    out = _out_path(args, name)
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    # a control loop while it flies, at the agents' priority (a CI run's at nice 10 beside a
    # flying mission went 0.9-1.0 s without running, and its fresh flight was predicted
    # 0.21-0.22 m/s RMS off instead of 0.12-0.155); the fits afterwards at the caller's
    with raised_priority():
        flight = asyncio.run(fly_excitation(profile, args.mavlink, plan, args.sysid, log))
    if args.save_data:
        flight.save(Path(args.save_data))
    reversals = plan.excitation == "reversals"
    if reversals:
        fit = identify_shaping(profile, flight, args.delay, plan.max_delay_s)
        text = shaping_profile_toml(fit, profile, name, flight, args.delay)
    else:
        fit = identify(profile, flight, args.order, args.delay, plan.max_delay_s)
        text = profile_toml(fit, profile, name, flight, plan.excitation, pade=args.pade)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.partial.toml")  # a profile file the loader reads
    tmp.write_text(text)
    try:
        load_vehicle(tmp)
    except GfmavError as e:
        tmp.unlink()
        raise GfmavError(f"the identified profile does not load: {e}") from None
    tmp.replace(out)
    if args.json:
        print(json.dumps({"profile": str(out), **dataclasses.asdict(fit)} if reversals
                         else fit_json(fit, flight, str(out))))
    else:
        print(shaping_text(fit, profile, flight, plan) if reversals else fit_text(fit, profile, flight, plan))
        print(f"profile written to {out}")
    return 0


def add_subcommands(sub) -> None:
    """Register ``gfmav identify`` on the CLI's subparsers."""
    p = sub.add_parser("identify", help="fly an excitation and fit a vehicle profile's closed-loop model",
                       description="Fly a short, bounded excitation and fit the vehicle's closed-loop "
                                   "model; write it as a vehicle profile (details: the gfmav.identify "
                                   "module's documentation).")
    p.add_argument("profile", metavar="PROFILE",
                   help="an existing vehicle profile (name or .toml): autopilot, frame, input kind, limits")
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="MAVLink connection string, e.g. udpin:127.0.0.1:14540")
    p.add_argument("--sysid", type=int, default=None, metavar="N", help="expected system id (default: the first heard)")
    p.add_argument("--order", type=int, default=1, metavar="1|2", help="order of the velocity response (default 1)")
    p.add_argument("--delay", action="store_true",
                   help="also estimate a pure input delay (0 to --max-delay), written as the profile's delay_s")
    p.add_argument("--max-delay", type=float, default=None, metavar="S",
                   help="upper end of the delay search, s (default 1 for an ArduPilot velocity input, else 0.5)")
    p.add_argument("--pade", action="store_true",
                   help="write the delay into the model as a first-order Pade state instead of delay_s")
    p.add_argument("--excitation", choices=EXCITATIONS, default="steps", help="excitation signal (default steps)")
    p.add_argument("--amplitude", type=float, default=None, metavar="A",
                   help="excitation amplitude in the input's unit (default 1 m/s, 0.8 m/s for ArduPilot, "
                        "1 m/s^2 or 0.08 rad)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="excitation length, s (default 20)")
    p.add_argument("--max-speed", type=float, default=3.0, metavar="M",
                   help="largest commanded speed and abort threshold, m/s (default 3)")
    p.add_argument("--max-distance", type=float, default=10.0, metavar="M",
                   help="abort beyond this distance from the start, m (default 10)")
    p.add_argument("--altitude", type=float, default=5.0, metavar="M", help="altitude above home, m (default 5)")
    p.add_argument("--rate-hz", type=float, default=50.0, metavar="HZ", help="setpoint rate (default 50)")
    p.add_argument("--seed", type=int, default=1, help="seed of the step sequence (default 1)")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S",
                   help="longest wait for the vehicle's heartbeat, s (default 30)")
    p.add_argument("--out", metavar="FILE", help="profile to write (default vehicles/NAME.toml)")
    p.add_argument("--name", help="profile name (default: the --out file's stem, or PROFILE_identified)")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.add_argument("--save-data", metavar="FILE.npz", help="also save the flight's recording")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object (progress on stderr)")
    p.set_defaults(func=cmd_identify)
