"""What an agent knows of its vehicle: the latest telemetry in the mission frame, link
health, and request/acknowledge of commands over a :class:`~gfmav.runtime.link.MavlinkLink`.

Positions are converted into the mission frame, never assuming a shared local origin: the
offset between the vehicle's LOCAL_POSITION_NED origin and the mission origin is measured
from GLOBAL_POSITION_INT (absolute) against LOCAL_POSITION_NED (precise), averaged over
samples. Sample times are the vehicle's ``time_boot_ms`` mapped to wall time through the
smallest observed delay.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import statistics
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from gfmav.errors import LinkError
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.runtime.link import MavlinkLink

__all__ = ["VehicleClient", "Sample", "ClockRate", "HEARTBEAT_TIMEOUT_S"]

HEARTBEAT_TIMEOUT_S = 2.0
"""A vehicle silent for longer than this is reported lost (issue: detected within 2 s)."""


@dataclass
class Sample:
    """One LOCAL_POSITION_NED sample, in the mission frame."""

    t_wall: float
    """Wall-clock time the sample refers to (vehicle time mapped to ours), s."""
    t_vehicle: float
    """The vehicle's own time stamp (``time_boot_ms``), s."""
    t_rx: float
    """Wall-clock time it was received, s."""
    pos_ne: np.ndarray
    vel_ne: np.ndarray
    alt_m: float
    """Altitude above the mission origin, m."""
    climb_m_s: float = 0.0
    """Climb rate (``-vz``), m/s."""


@dataclass
class Heartbeat:
    t_rx: float
    autopilot: int
    type: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass
class _Offset:
    """Running estimate of ``local origin − mission origin`` (north, east, up)."""

    sum_ne: np.ndarray = field(default_factory=lambda: np.zeros(2))
    sum_up: float = 0.0
    n: int = 0

    def add(self, ne: np.ndarray, up: float) -> None:
        if self.n < 200:
            self.sum_ne += ne
            self.sum_up += up
            self.n += 1

    @property
    def ne(self) -> np.ndarray | None:
        return None if self.n == 0 else self.sum_ne / self.n

    @property
    def up(self) -> float | None:
        return None if self.n == 0 else self.sum_up / self.n


UNREAD_STREAMS = (ml.MAVLINK_MSG_ID_ATTITUDE, ml.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  ml.MAVLINK_MSG_ID_ALTITUDE, ml.MAVLINK_MSG_ID_VFR_HUD, ml.MAVLINK_MSG_ID_ODOMETRY,
                  ml.MAVLINK_MSG_ID_GPS_RAW_INT)
"""Fast streams an autopilot may send unasked that a controller does not read."""


class _WindowMin:
    """The minimum of the latest ``n`` values, in constant time per value (a deque of the
    candidates, increasing)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._k = 0
        self._q: deque = deque()  # (index, value), values increasing

    def append(self, value: float) -> None:
        q = self._q
        while q and q[-1][1] >= value:
            q.pop()
        q.append((self._k, value))
        if q[0][0] <= self._k - self.n:
            q.popleft()
        self._k += 1

    def min(self) -> float:
        return self._q[0][1]

    def clear(self) -> None:
        self._q.clear()

    def __bool__(self) -> bool:
        return bool(self._q)


class ClockRate:
    """How fast the vehicle's clock (``time_boot_ms``) runs against ours over the last
    ``window_s``: 1 for an autopilot that keeps real time, less for a simulated one its host
    starves (a SITL process behind other work runs its physics and its controllers slower
    than the wall clock an agent ticks on, so every command acts late). One point per
    ``every_s``; ``rate()`` is None until the window spans ``min_span_s``, and after a
    restart (the clock went back) it starts again."""

    def __init__(self, window_s: float = 5.0, every_s: float = 0.1, min_span_s: float = 4.0):
        self.window_s, self.every_s, self.min_span_s = window_s, every_s, min_span_s
        self._points: deque = deque()

    def add(self, t_vehicle: float, t_rx: float) -> None:
        pts = self._points
        if pts and t_vehicle < pts[-1][0]:
            pts.clear()
        if pts and t_rx - pts[-1][1] < self.every_s:
            return
        pts.append((t_vehicle, t_rx))
        while t_rx - pts[0][1] > self.window_s:
            pts.popleft()

    def rate(self) -> float | None:
        pts = self._points
        if len(pts) < 2:
            return None
        span = pts[-1][1] - pts[0][1]
        if span < self.min_span_s:
            return None
        return (pts[-1][0] - pts[0][0]) / span


class VehicleClient:
    """The agent's view of one vehicle.

    Parameters
    ----------
    url : str
        MAVLink connection string.
    origin : GeoPoint
        Mission origin.
    system_id : int or None
        Expected system id (None: the first autopilot heard).
    """

    def __init__(self, url: str, origin: GeoPoint, system_id: int | None = None,
                 clock=time.time):
        self.link = MavlinkLink(url, self._on_message)
        self.plane = LocalTangentPlane(origin)
        self.origin = origin
        self.expected_sysid = system_id
        self.link.vehicle_sysid = system_id  # the link answers only this system's address
        self.sysid: int | None = None
        self.clock = clock
        self.heartbeat: Heartbeat | None = None
        self.sample: Sample | None = None
        self.landed_state: int | None = None
        self.heartbeat_vehicle_t: float | None = None
        """Time stamp of the latest sample when the latest heartbeat came."""
        self.home: GeoPoint | None = None
        self._offset = _Offset()
        self._last_global = None
        self._boot_offsets = _WindowMin(200)  # a 2 s window at 100 Hz follows drift
        self._acks: dict[int, asyncio.Future] = {}
        self.statustexts: deque = deque(maxlen=50)
        self.new_text = asyncio.Event()
        self.foreign = 0
        self.samples = 0
        self.new_sample = asyncio.Event()
        self.link_delays: deque = deque(maxlen=21)
        """One-way delays (s) of our messages to the vehicle, from TIMESYNC."""
        self.reboots = 0
        """Times the vehicle's clock (``time_boot_ms``) started again: it was restarted."""
        self._last_boot_ms: int | None = None
        self.clock_rate = ClockRate()
        """The vehicle's clock against ours (:class:`ClockRate`)."""
        self.params: dict[str, tuple[float, int]] = {}
        """PARAM_VALUE heard: name → (the float on the wire, ``MAV_PARAM_TYPE``)."""
        self.new_param = asyncio.Event()

    async def open(self) -> VehicleClient:
        await self.link.open()
        return self

    def close(self) -> None:
        self.link.close()

    # ------------------------------------------------------------------ incoming
    def _on_message(self, m, t_rx: float) -> None:
        src = m.get_srcSystem()
        mid = m.get_msgId()
        if mid == ml.MAVLINK_MSG_ID_HEARTBEAT:
            if m.type == ml.MAV_TYPE_GCS or m.autopilot == ml.MAV_AUTOPILOT_INVALID:
                return  # another ground station
            if self.sysid is None and (self.expected_sysid in (None, src)):
                self.sysid = src
                self.link.vehicle_sysid = src
            if src != self.sysid:
                self.foreign += 1
                return
            self.heartbeat_vehicle_t = None if self.sample is None else self.sample.t_vehicle
            self.heartbeat = Heartbeat(t_rx, m.autopilot, m.type, m.base_mode, m.custom_mode,
                                       m.system_status)
            return
        if self.sysid is None or src != self.sysid:
            self.foreign += 1
            return
        if mid == ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self._on_local(m, t_rx)
        elif mid == ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self._last_global = (m.time_boot_ms, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        elif mid == ml.MAVLINK_MSG_ID_COMMAND_ACK:
            fut = self._acks.get(m.command)
            if fut is not None and not fut.done():
                if m.result == ml.MAV_RESULT_IN_PROGRESS:
                    return
                fut.set_result(m.result)
        elif mid == ml.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 != 0 and m.ts1 > 0 and self._boot_offsets:
                # the vehicle handled our request at tc1 (its clock): the one-way delay of a
                # message from us, setpoints included, is that time minus when we sent it
                handled = m.tc1 * 1e-9 + self._boot_offsets.min()
                delay = handled - m.ts1 * 1e-9
                if -0.005 < delay < 0.5:
                    self.link_delays.append(max(delay, 0.0))
        elif mid == ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.landed_state = m.landed_state
        elif mid == ml.MAVLINK_MSG_ID_PARAM_VALUE:
            name = m.param_id if isinstance(m.param_id, str) else bytes(m.param_id).decode("ascii", "replace")
            self.params[name.rstrip("\x00")] = (float(m.param_value), int(m.param_type))
            self.new_param.set()
        elif mid == ml.MAVLINK_MSG_ID_HOME_POSITION:
            try:
                self.home = GeoPoint(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            except ValueError:
                pass
        elif mid == ml.MAVLINK_MSG_ID_STATUSTEXT:
            text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
            self.statustexts.append((t_rx, m.severity, text.rstrip("\x00")))
            self.new_text.set()

    def _vehicle_time(self, time_boot_ms: int, t_rx: float) -> float:
        """Wall time of a vehicle timestamp: ``t_boot + min(t_rx − t_boot)``."""
        tb = time_boot_ms * 1e-3
        self._boot_offsets.append(t_rx - tb)
        return tb + self._boot_offsets.min()

    def _restarted(self, time_boot_ms: int) -> None:
        """The vehicle's clock went back by more than a second: it rebooted. What was learnt
        from its old clock and its old estimator goes (the boot-time offset, the frame offset,
        the last fix, the landed state); the next samples start them again."""
        self.reboots += 1
        self._boot_offsets.clear()
        self._offset = _Offset()
        self._last_global = None
        self.landed_state = None
        self.sample = None
        self.heartbeat_vehicle_t = None

    def _on_local(self, m, t_rx: float) -> None:
        vals = (m.x, m.y, m.z, m.vx, m.vy)
        if not all(math.isfinite(v) for v in vals):
            return
        last = self._last_boot_ms
        self._last_boot_ms = m.time_boot_ms
        if last is not None and m.time_boot_ms + 1000 < last:
            self._restarted(m.time_boot_ms)
        self.clock_rate.add(m.time_boot_ms * 1e-3, t_rx)
        local_ne = np.array([m.x, m.y])
        vel = np.array([m.vx, m.vy])
        g = self._last_global
        if g is not None and abs(g[0] - m.time_boot_ms) <= 50:
            n, e, d = self.plane.to_ned(g[1], g[2], g[3])
            dt = (g[0] - m.time_boot_ms) * 1e-3
            self._offset.add(np.array([n, e]) - (local_ne + vel * dt), -d - (-m.z))
        off_ne, off_up = self._offset.ne, self._offset.up
        if off_ne is None:
            return  # no absolute fix yet: the mission frame is unknown
        t = self._vehicle_time(m.time_boot_ms, t_rx)
        self.sample = Sample(t_wall=t, t_vehicle=m.time_boot_ms * 1e-3, t_rx=t_rx,
                             pos_ne=local_ne + off_ne, vel_ne=vel, alt_m=-m.z + off_up,
                             climb_m_s=-float(m.vz) if math.isfinite(m.vz) else 0.0)
        self.samples += 1
        self.new_sample.set()

    # ------------------------------------------------------------------ state
    def heartbeat_vehicle_age(self) -> float | None:
        """Vehicle time since the latest heartbeat came (its latest sample's time stamp then
        and now): on a lockstep vehicle's clock, which may run slower than real time."""
        if self.heartbeat_vehicle_t is None or self.sample is None:
            return None
        return self.sample.t_vehicle - self.heartbeat_vehicle_t

    def heartbeat_age(self, now: float | None = None) -> float:
        if self.heartbeat is None:
            return math.inf
        return (self.clock() if now is None else now) - self.heartbeat.t_rx

    @property
    def alive(self) -> bool:
        return self.heartbeat_age() <= HEARTBEAT_TIMEOUT_S

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and self.heartbeat.armed

    def local_down_for(self, alt_m: float) -> float:
        """LOCAL_NED ``z`` of an altitude above the mission origin."""
        up = self._offset.up or 0.0
        return -(alt_m - up)

    @property
    def link_delay_s(self) -> float | None:
        """Median one-way delay from us to the vehicle's handling of a message."""
        return float(statistics.median(self.link_delays)) if self.link_delays else None

    def send_timesync(self) -> None:
        self.send(self.link.mav.timesync_encode(0, time.time_ns()))

    def local_ne_for(self, pos_ne) -> np.ndarray:
        """LOCAL_NED north/east of a mission-frame position."""
        off = self._offset.ne
        return np.asarray(pos_ne, float) - (0.0 if off is None else off)

    def texts_since(self, t: float) -> list[str]:
        return [txt for (tt, _, txt) in self.statustexts if tt >= t]

    # ------------------------------------------------------------------ outgoing
    def send(self, msg) -> bool:
        return self.link.send(msg)

    async def command(self, command: int, *params: float, timeout_s: float = 1.5,
                      retries: int = 5, done=None) -> int:
        """COMMAND_LONG with retransmission (the confirmation field counts the tries, as the
        MAVLink command protocol says); returns the MAV_RESULT, LinkError when unanswered.

        ``done``: a predicate on the vehicle's reported state telling that the command has
        taken effect. On a lossy link an ACK can be lost while the command was carried out,
        and the retry is then refused (already armed, already taking off): when ``done()``
        holds, an unanswered try or a refused retry counts as accepted."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries):
            fut = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            self.send(self.link.mav.command_long_encode(self.sysid or 1, 1, command, attempt, *p))
            try:
                res = await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                if done is not None and done():
                    return ml.MAV_RESULT_ACCEPTED
                continue
            finally:
                self._acks.pop(command, None)
            if res != ml.MAV_RESULT_ACCEPTED and attempt > 0 and done is not None:
                # a refused retry may be the duplicate of a try that was carried out (its ACK
                # lost): the vehicle's state shows it within a moment (the takeoff's climb,
                # the landed state's next report)
                with contextlib.suppress(LinkError):
                    await self.wait_for(done, timeout_s, "the command's effect")
                    return ml.MAV_RESULT_ACCEPTED
            return res
        raise LinkError(f"vehicle {self.sysid}: no COMMAND_ACK for command {command} "
                        f"after {retries} tries")

    async def read_params(self, names, timeout_s: float = 1.0, rounds: int = 3) -> dict[str, float | int]:
        """The values of the parameters ``names`` (PARAM_REQUEST_READ by name, asked again
        for those unanswered, ``rounds`` times ``timeout_s``); a parameter the vehicle does
        not have is left out. Integers decoded as the autopilot sends them (PX4 bytewise,
        ArduPilot cast: :func:`gfmav.mavlink.codec.param_from_wire`)."""
        from gfmav.mavlink.codec import param_from_wire

        names = list(dict.fromkeys(names))
        for _ in range(rounds):
            missing = [n for n in names if n not in self.params]
            if not missing:
                break
            for n in missing:
                self.send(self.link.mav.param_request_read_encode(self.sysid or 1, 1, n.encode(), -1))
            deadline = asyncio.get_running_loop().time() + timeout_s
            while any(n not in self.params for n in missing):
                left = deadline - asyncio.get_running_loop().time()
                if left <= 0:
                    break
                self.new_param.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.new_param.wait(), left)
        bytewise = self.heartbeat is not None and self.heartbeat.autopilot == ml.MAV_AUTOPILOT_PX4
        out: dict[str, float | int] = {}
        for n in names:
            if n in self.params:
                wire, kind = self.params[n]
                with contextlib.suppress(ValueError):
                    out[n] = param_from_wire(wire, kind, bytewise)
        return out

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> int:
        return await self.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz)

    async def request_streams(self, position_rate_hz: float, log=print,
                              only_these: bool = False) -> None:
        """Ask for what a controller reads (ArduPilot sends nothing unasked): LOCAL_POSITION_NED
        at ``position_rate_hz``, GLOBAL_POSITION_INT (the mission frame), EXTENDED_SYS_STATE,
        SYS_STATUS and HOME_POSITION; a refusal is logged, not fatal. ``only_these``: also
        stop the fast streams a controller does not read (PX4 sends ATTITUDE, its quaternion,
        ALTITUDE, VFR_HUD, ODOMETRY and GPS_RAW_INT at 8 Hz unasked; interval -1 stops a stream on both
        autopilots): a process hosting many agents reads every datagram of every vehicle."""
        wanted = [(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, position_rate_hz),
                  (ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0),
                  (ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0),
                  (ml.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
                  (ml.MAVLINK_MSG_ID_HOME_POSITION, 0.5)]
        if only_these:
            wanted += [(mid, None) for mid in UNREAD_STREAMS]
        for mid, hz in wanted:
            try:
                if hz is None:
                    await self.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, mid, -1)
                else:
                    await self.set_message_interval(mid, hz)
            except LinkError as e:
                log(f"warning: {e}")

    async def wait_heartbeat(self, timeout_s: float) -> Heartbeat:
        deadline = self.clock() + timeout_s
        while self.heartbeat is None:
            if self.clock() > deadline:
                who = f"system id {self.expected_sysid}" if self.expected_sysid else "any vehicle"
                raise LinkError(f"no heartbeat from {who} on {self.link.url} within {timeout_s:g} s")
            await asyncio.sleep(0.05)
        return self.heartbeat

    async def wait_vehicle_time(self, t: float, timeout_s: float) -> bool:
        """Wait for a sample stamped ``t`` or later on the vehicle's clock (within half a
        millisecond, its resolution); False after ``timeout_s`` real seconds without one."""
        if self.sample is not None and self.sample.t_vehicle >= t - 5e-4:
            return True
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        try:
            # a timeout on this task, not wait_for's task per wait (a host of many agents
            # waits once per agent and tick)
            async with asyncio.timeout_at(deadline):
                while self.sample is None or self.sample.t_vehicle < t - 5e-4:
                    self.new_sample.clear()
                    await self.new_sample.wait()
        except TimeoutError:
            return False
        return True

    async def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        deadline = self.clock() + timeout_s
        while not predicate():
            if self.clock() > deadline:
                raise LinkError(f"vehicle {self.sysid}: {what} not reached within {timeout_s:g} s")
            await asyncio.sleep(0.05)
