"""Stub vehicles of one profile integrated as arrays: the hot path of a large fleet.

A :class:`Fleet` takes over the stepping of every vehicle of one profile on a
:class:`sim_stub.server.StubServer` (``StubServer(fleet=True)``, ``python -m sim_stub
--count N``). Each vehicle is in one of two representations, handed over explicitly:

- **a row** of the fleet's arrays while it is in steady external flight: armed, in the air,
  in its external mode (OFFBOARD, GUIDED) flying a setpoint that carries the profile's input
  itself (a velocity, acceleration or attitude setpoint), no plan, no transfer, no
  signing, no second link. Then one physics step of all such vehicles is
  one array operation: the exact zero-order hold ``x ← Ad x + Bd u`` of the profile's model
  (the same ``zoh`` map the vehicle uses; a setpoint that arrived within a step splits it,
  as :meth:`sim_stub.physics.VehiclePhysics.sync_to` does), the altitude's rate-limited lag,
  and the 50 Hz streams (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE) encoded as
  MAVLink 2 frames row-wise (payloads as a numpy record array, trailing zeros trimmed,
  X.25 CRC over all rows at once). Its other streams (HEARTBEAT, SYS_STATUS, ...) fall due a
  few times a second and are built by the vehicle itself from its synced state.
- **the vehicle object** itself otherwise: every datagram it receives, every mode, command
  and transfer, takeoff, landing, failsafe. The fleet writes the row back into the vehicle
  (:meth:`Fleet.leave`) before anything reads or changes it, steps it with its own
  :meth:`~sim_stub.physics.VehiclePhysics._step`, and takes it back as a row once it is in
  steady flight again.

So the rules stay in one place (:mod:`sim_stub.vehicle`, :mod:`sim_stub.flavours`): a row
is a vehicle for which those rules, at this step, reduce to the array update. When a row's
setpoint would time out (the flavour's :meth:`~sim_stub.flavours.Flavour.setpoint_timeout`:
PX4's COM_OF_LOSS_T, ArduPilot's GUID_TIMEOUT) or it would come down to the ground, it
leaves before that step and the vehicle's own step carries out the rule.

All vehicles of a fleet share its step count: the fleet advances them together, and a
datagram first brings the whole fleet to its arrival time.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from typing import TYPE_CHECKING

import numpy as np

from gfmav.core.dynamics import _phis, zoh
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.codec import position_target_fields
from gfmav.vehicle import GRAVITY_M_S2
from sim_stub.clock import ManualClock
from sim_stub.modes import Behaviour
from sim_stub.physics import Setpoint
from sim_stub.protocol import STAMP_AHEAD_S, STAMP_WINDOW_S
from sim_stub.vehicle import AIR_M

if TYPE_CHECKING:
    from sim_stub.server import VehicleEndpoint

__all__ = ["Fleet", "FrameEncoder", "VECTOR_STREAMS", "x25_crc"]

_LPN = ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_GPI = ml.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_ATT = ml.MAVLINK_MSG_ID_ATTITUDE
_GPS = ml.MAVLINK_MSG_ID_GPS_RAW_INT
VECTOR_STREAMS = (_LPN, _GPI, _ATT, _GPS)
"""The streams a fleet encodes row-wise (the others stay the vehicle's)."""

_SPT = ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_READ_BURST = 64
"""Datagrams read from one socket per wake-up (the rest wait for the next)."""
_TS = struct.Struct("qq")


def _crc_tables() -> tuple[np.ndarray, np.ndarray]:
    table = np.zeros(256, dtype=np.uint16)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table[i] = c
    # two bytes at once: for a 16-bit register the state after bytes b0, b1 depends only on
    # crc ^ (b0 | b1 << 8), so one lookup in a 65,536-entry table does both
    w = np.arange(65536, dtype=np.uint32)
    c1 = (w >> 8) ^ table[w & 0xFF]
    wide = ((c1 >> 8) ^ table[c1 & 0xFF]).astype(np.uint16)
    return table, wide


_CRC_TABLE, _CRC_TABLE2 = _crc_tables()
"""CRC-16/MCRF4XX (MAVLink's X.25 checksum: reflected 0x1021, initial 0xFFFF), by byte and
by pair of bytes."""


def x25_crc(rows: np.ndarray, lengths: np.ndarray | None = None,
            extra: int | None = None) -> np.ndarray:
    """MAVLink's checksum of every row of ``rows`` (uint8, shape ``(R, L)``), over its first
    ``lengths[r]`` bytes (default all), then ``extra`` (the message's CRC_EXTRA). Rows of one
    length are done together, two bytes per table lookup."""
    n = rows.shape[0]
    crc = np.full(n, 0xFFFF, dtype=np.uint16)
    if lengths is None:
        groups = [(rows.shape[1], slice(None))]
    else:
        lengths = np.asarray(lengths)
        groups = [(int(k), lengths == k) for k in np.unique(lengths)]
    for length, sel in groups:
        data = rows[sel, :length]
        c = np.full(data.shape[0], 0xFFFF, dtype=np.uint16)
        pairs = length // 2
        if pairs:
            words = np.ascontiguousarray(data[:, :2 * pairs]).view("<u2")
            for j in range(pairs):
                c = _CRC_TABLE2[c ^ words[:, j]]
        if length % 2:
            c = (c >> 8) ^ _CRC_TABLE[(c ^ data[:, -1]) & 0xFF]
        crc[sel] = c
    if extra is not None:
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ np.uint16(extra)) & 0xFF]
    return crc


class FrameEncoder:
    """Unsigned MAVLink 2 frames of one message type, many at once.

    ``encode(fields, seq, sysid, compid)`` packs row ``r`` of every field array into the
    message's payload (wire order and types of pymavlink's dialect), trims trailing zero
    bytes (MAVLink 2, keeping one), frames it with ``seq[r]`` and the ids and appends the
    checksum: what :meth:`gfmav.mavlink.codec.Codec.encode` makes of the same message.
    Returns ``(frames, lengths)``: frame ``r`` is ``frames[r, :lengths[r]]``.
    """

    def __init__(self, cls):
        self.msg_id = int(cls.id)
        self.crc_extra = int(cls.crc_extra)
        codes = cls.unpacker.format.lstrip("<")
        if len(codes) != len(cls.ordered_fieldnames):
            raise ValueError(f"{cls.msgname}: array fields are not supported")
        self.dtype = np.dtype([(name, "<" + code) for name, code
                               in zip(cls.ordered_fieldnames, codes, strict=True)])
        self.size = self.dtype.itemsize

    def encode(self, fields: dict, seq: np.ndarray, sysid: np.ndarray,
               compid: int = 1) -> tuple[np.ndarray, np.ndarray]:
        n = len(seq)
        payload = np.zeros(n, dtype=self.dtype)
        for name, value in fields.items():
            payload[name] = value
        body = payload.view(np.uint8).reshape(n, self.size)
        nonzero = body != 0
        plen = np.where(nonzero.any(axis=1), self.size - np.argmax(nonzero[:, ::-1], axis=1), 1)
        frames = np.zeros((n, 12 + self.size), dtype=np.uint8)
        frames[:, 0] = 0xFD
        frames[:, 1] = plen
        frames[:, 4] = seq
        frames[:, 5] = sysid
        frames[:, 6] = compid
        frames[:, 7] = self.msg_id & 0xFF
        frames[:, 8] = (self.msg_id >> 8) & 0xFF
        frames[:, 9] = self.msg_id >> 16
        frames[:, 10:10 + self.size] = body
        crc = x25_crc(frames[:, 1:10 + self.size], 9 + plen, self.crc_extra)
        rows = np.arange(n)
        frames[rows, 10 + plen] = crc & 0xFF
        frames[rows, 11 + plen] = crc >> 8
        return frames, 12 + plen


_ENCODERS = {_LPN: FrameEncoder(ml.MAVLink_local_position_ned_message),
             _GPI: FrameEncoder(ml.MAVLink_global_position_int_message),
             _ATT: FrameEncoder(ml.MAVLink_attitude_message),
             _GPS: FrameEncoder(ml.MAVLink_gps_raw_int_message)}


class Fleet:
    """The vehicles of ``endpoints`` (one profile, one physics rate, one flavour) stepped
    together, in steady flight as rows of arrays (see the module docstring).

    ``fast_steps`` counts vehicle-steps integrated as rows, ``slow_steps`` those stepped
    by the vehicle itself, ``handovers`` the times a vehicle left its row.
    """

    def __init__(self, endpoints: list[VehicleEndpoint]):
        if not endpoints:
            raise ValueError("a fleet needs at least one vehicle")
        self.endpoints = list(endpoints)
        self.vehicles = [ep.vehicle for ep in self.endpoints]
        v0 = self.vehicles[0]
        for v in self.vehicles:
            if v.profile is not v0.profile or v.dt != v0.dt or type(v.flavour) is not type(v0.flavour):
                raise ValueError(f"{v.name}: a fleet holds vehicles of one profile, physics "
                                 f"rate and autopilot ({v0.name}: {v0.profile.name})")
            if v.steps != v0.steps:
                raise ValueError(f"{v.name}: the vehicles of a fleet start at one step")
        for i, ep in enumerate(self.endpoints):
            ep.fleet, ep.fleet_index = self, i
        self.dt = v0.dt
        self.steps = v0.steps
        N, n = len(self.vehicles), v0.profile.model.n
        self._A, self._B = v0._A, v0._B
        self._AdT, self._BdT = v0._Ad.T.copy(), v0._Bd.T.copy()
        self._prop = v0._prop
        if self._prop.ok:
            self._VB = self._prop.Vi @ self._B
        self._CT, self._CAT, self._CBT = v0._C.T.copy(), v0._CA.T.copy(), v0._CB.T.copy()
        self._decay = v0._alt_decay
        self._climb_step = v0.profile.limits.climb_m_s * self.dt
        self._attitude_input = v0.profile.input == "attitude"

        self.fast = np.zeros(N, dtype=bool)
        self.detached = np.zeros(N, dtype=bool)
        self.MOVING = np.zeros(N, dtype=bool)
        """Rows in flight (the others are idle on the ground: state held, input zero)."""
        self.X = np.zeros((N, n))
        self.U = np.zeros((N, 2))
        self.UC = np.zeros((N, 2))
        """The setpoint's input within the limits (what ``_control`` and ``_clamp_u`` give)."""
        self.ALT, self.ALT_T, self.RATE = np.zeros(N), np.zeros(N), np.zeros(N)
        self.ALT_SP = np.full(N, math.nan)
        self.CLIMB = np.full(N, math.nan)
        self.XT = np.zeros(N)
        self.YAW = np.zeros(N)
        self.LOSS_T0, self.LOSS_LIMIT = np.zeros(N), np.full(N, math.inf)
        self.ENTRY = np.zeros(N, dtype=np.int64)
        self.HOME = np.array([v.home_ne for v in self.vehicles], dtype=float).reshape(N, 2)
        self.SYSID = np.array([v.system_id for v in self.vehicles], dtype=np.uint8)
        self.LAT0 = np.array([v.plane.origin.lat_deg for v in self.vehicles])
        self.LON0 = np.array([v.plane.origin.lon_deg for v in self.vehicles])
        self.ALT0 = np.array([v.plane.origin.alt_m for v in self.vehicles])
        self.DPM = np.array([v._deg_per_m for v in self.vehicles], dtype=float).reshape(N, 2)
        self.next_due = {mid: np.full(N, math.inf) for mid in VECTOR_STREAMS}
        self.interval = {mid: np.full(N, math.inf) for mid in VECTOR_STREAMS}
        self.OTHER_DUE = np.full(N, math.inf)
        self.SEQ = np.zeros(N, dtype=np.uint8)
        """A row's next MAVLink sequence number (its codec's, handed back on sync)."""
        self.SENT = np.zeros(N, dtype=np.int64)
        """Frames a row sent since its last sync (added to its counters then)."""
        self._sendto: list = [None] * N
        self.TAKEN = np.zeros(N, dtype=np.int64)
        """Setpoints a row took in batches since its last sync (added to its counters then)."""
        self.TCLOCK = np.zeros(N)
        """A row's ``_t_clock``: the latest arrival time of a datagram (TIMESYNC)."""
        self.STAMP = np.full(N, math.nan)
        """A row's latest controller stamp since its last sync (NaN: none)."""
        self.STAMP0 = np.full(N, -math.inf)
        """The vehicle's ``stamp_t`` when the row was last synced (-inf: none)."""
        self.GATE_RESET = np.zeros(N, dtype=bool)
        self.SEQ2 = np.zeros(N, dtype=np.uint8)
        """The sequence number of a row's GCS link (its own MAVLink instance), if it has one."""
        self._gcs: list = [None] * N
        self.SP_T = np.zeros(N)
        """Simulated time a row's latest batched setpoint was taken (``Setpoint.t``)."""
        self.SP_DIRTY = np.zeros(N, dtype=bool)
        """Rows whose setpoint came in a batch (the vehicle's ``target`` is rebuilt on sync)."""
        self._velocity_input = v0.profile.input == "velocity"
        self._speed = v0.profile.limits.speed_m_s
        self._climb = v0.profile.limits.climb_m_s
        self._masks: dict[int, bool | None] = {}
        self._spt = FrameEncoder(ml.MAVLink_set_position_target_local_ned_message)
        self._socks: list = [None] * N
        self._epoll = None
        self._loop = None
        self._fd_index: dict[int, int] = {}
        self.batched_setpoints = 0
        """Setpoints taken as rows of a batch (the others went to the vehicle itself)."""
        self.fast_steps = 0
        self.slow_steps = 0
        self.handovers = 0

    # hand-over -------------------------------------------------------------------------
    def bind(self, loop=None) -> None:
        """Take the endpoints' sockets (after the server bound them); with ``loop``, read
        them all through one epoll set registered on it (:meth:`_on_readable`)."""
        for i, ep in enumerate(self.endpoints):
            self._socks[i] = ep.transport.get_extra_info("socket") if ep.transport else None
            self._sendto[i] = self._socks[i].sendto if self._socks[i] is not None else None
        if loop is None or not hasattr(select, "epoll"):
            return
        self._loop = loop
        self._epoll = select.epoll()
        for i, sock in enumerate(self._socks):
            if sock is None:
                continue
            fd = sock.fileno()
            loop.remove_reader(fd)
            self._epoll.register(fd, select.EPOLLIN)
            self._fd_index[fd] = i
        loop.add_reader(self._epoll.fileno(), self._on_readable)

    def close(self) -> None:
        if self._epoll is not None:
            self._loop.remove_reader(self._epoll.fileno())
            self._epoll.close()
            self._epoll = None

    def eligible(self, i: int) -> bool:
        """Whether vehicle ``i``'s rules reduce to the array step now: in steady external
        flight (a moving row) or disarmed on the ground with nothing to time out (an idle
        row)."""
        v, ep = self.vehicles[i], self.endpoints[i]
        if not (v.plan is None and v.missions.upload is None
                and self._links_ok(ep) and ep.codec.signing is None and self._socks[i] is not None
                and v.steps == self.steps):
            return False
        if not v.armed:
            return v.alt_m == 0.0 and v.flavour.setpoint_timeout(v) is None
        sp = v.target
        return (v.behaviour is Behaviour.EXTERNAL and v.in_air and sp is not None
                and sp.u is not None and sp.pos_ne is None)

    @staticmethod
    def _links_ok(ep) -> bool:
        """A row sends on its UDP port and on at most one GCS link (PX4); a TCP port may be
        served while no client is connected."""
        gcs = 0
        for link in ep.links:
            if hasattr(link, "connections"):
                if link.connections:
                    return False
            else:
                gcs += 1
        return gcs <= 1

    def enter(self, i: int) -> None:
        """Vehicle ``i`` becomes a row."""
        v = self.vehicles[i]
        self.X[i] = v.x
        self.U[i] = v.u
        self.MOVING[i] = v.armed
        if v.armed:
            sp = v.target
            self.UC[i] = v._clamp_u(sp.u)
            self.ALT_SP[i] = math.nan if sp.alt_m is None else sp.alt_m
            self.CLIMB[i] = math.nan if sp.climb_m_s is None else sp.climb_m_s
        else:
            self.UC[i] = 0.0
            self.ALT_SP[i] = self.CLIMB[i] = math.nan
        self.ALT[i], self.ALT_T[i], self.RATE[i] = v.alt_m, v.alt_target_m, v.alt_rate_m_s
        self.XT[i] = v._x_t
        self.YAW[i] = v.yaw_rad
        loss = v.flavour.setpoint_timeout(v)
        self.LOSS_T0[i], self.LOSS_LIMIT[i] = (0.0, math.inf) if loss is None else loss
        self.ENTRY[i] = self.steps
        ep = self.endpoints[i]
        self.SEQ[i] = ep.codec.mav.seq
        self.SENT[i] = 0
        self.TAKEN[i] = 0
        self.TCLOCK[i] = v._t_clock
        self.STAMP[i] = math.nan
        self.STAMP0[i] = -math.inf if v.stamp_t is None else v.stamp_t
        self.GATE_RESET[i] = False
        self._gcs[i] = next((ln for ln in ep.links if not hasattr(ln, "connections")), None)
        if self._gcs[i] is not None:
            self.SEQ2[i] = self._gcs[i].codec.mav.seq
        for mid in VECTOR_STREAMS:
            if mid in v._next_due:
                self.next_due[mid][i] = v._next_due.pop(mid)
                self.interval[mid][i] = v.streams[mid]
            else:
                self.next_due[mid][i] = self.interval[mid][i] = math.inf
        v._earliest_due = min(v._next_due.values(), default=math.inf)
        self.OTHER_DUE[i] = v._earliest_due
        self.fast[i] = True

    def sync(self, i: int) -> None:
        """Write row ``i`` into its vehicle (it stays a row)."""
        v = self.vehicles[i]
        if self.SP_DIRTY[i]:
            vel = self.UC[i].copy()
            v.target = Setpoint(t=float(self.SP_T[i]), vel_ne=vel, u=vel.copy(),
                                climb_m_s=float(self.CLIMB[i]), times_out=True)
            v.last_setpoint_t = float(self.SP_T[i])
            self.SP_DIRTY[i] = False
        v.x = self.X[i].copy()
        v.u = self.U[i].copy()
        v.alt_m, v.alt_target_m = float(self.ALT[i]), float(self.ALT_T[i])
        v.alt_rate_m_s = float(self.RATE[i])
        v._x_t = float(self.XT[i])
        v.counters.physics_steps += self.steps - int(self.ENTRY[i])
        self.ENTRY[i] = self.steps
        mav = self.endpoints[i].codec.mav
        mav.seq = int(self.SEQ[i])
        if self._gcs[i] is not None:
            self._gcs[i].codec.mav.seq = int(self.SEQ2[i])
        sent = int(self.SENT[i])
        mav.total_packets_sent += sent
        v.counters.tx_messages += sent
        self.SENT[i] = 0
        taken = int(self.TAKEN[i])
        if taken:
            v.counters.rx_messages += taken
            v.counters.setpoints += taken
            self.TAKEN[i] = 0
        v._t_clock = max(v._t_clock, float(self.TCLOCK[i]))
        if not math.isnan(self.STAMP[i]):
            if self.GATE_RESET[i]:
                v._gate_released = False
            v.stamp_t = float(self.STAMP[i])
            self.STAMP0[i] = v.stamp_t
            self.STAMP[i] = math.nan
            self.GATE_RESET[i] = False
        v.steps = self.steps
        v.t = self.steps * self.dt
        v._t_requested = max(v._t_requested, v.t)

    def leave(self, i: int) -> None:
        """Row ``i`` becomes its vehicle again (before anything reads or changes it)."""
        if not self.fast[i]:
            return
        self.sync(i)
        v = self.vehicles[i]
        for mid in VECTOR_STREAMS:
            if self.interval[mid][i] != math.inf:
                v._next_due[mid] = float(self.next_due[mid][i])
        v._earliest_due = min(v._next_due.values(), default=math.inf)
        self.fast[i] = False
        self.handovers += 1

    def gate_t(self, i: int) -> float:
        """Row ``i``'s lockstep gate (:meth:`sim_stub.vehicle.StubVehicle.gate_t` on the row's
        stamps: a moving row is armed in its external mode; an idle one holds nothing)."""
        v = self.vehicles[i]
        hold = v.lockstep_hold_s
        if hold is None or not self.MOVING[i]:
            return math.inf
        stamp = self.STAMP[i] if not math.isnan(self.STAMP[i]) else self.STAMP0[i]
        if stamp == -math.inf or (v._gate_released and not self.GATE_RESET[i]):
            return math.inf
        return float(stamp) + hold

    def reconsider(self, i: int) -> None:
        """After the vehicle itself handled something: a row again if it may be one."""
        if not self.fast[i] and not self.detached[i] and self.eligible(i):
            self.enter(i)

    def detach(self, i: int) -> None:
        """Vehicle ``i`` leaves the fleet for good (a reboot restarts its clock): the server
        steps it on its own from now on; its socket is still read here."""
        self.leave(i)
        self.detached[i] = True
        ep = self.endpoints[i]
        ep.fleet, ep.fleet_index = None, -1

    def sync_all(self) -> None:
        for i in np.flatnonzero(self.fast):
            self.sync(int(i))

    # time ------------------------------------------------------------------------------
    def advance_to(self, t: float) -> None:
        """Run every physics step of every vehicle up to simulated time ``t``."""
        target = int(math.floor(float(t) / self.dt + 1e-6))
        while self.steps < target:
            self._step()

    def _step(self) -> None:
        dt = self.dt
        t_old, t_new = self.steps * dt, (self.steps + 1) * dt
        rows = np.flatnonzero(self.fast)
        idx = rows[self.MOVING[rows]]
        if idx.size:
            # leave before the step whose start trips the setpoint timeout (check_setpoint_loss)
            trip = t_old - self.LOSS_T0[idx] > self.LOSS_LIMIT[idx]
            # the altitude step of sim_stub.physics._step_altitude in external flight
            old, at = self.ALT[idx], self.ALT_T[idx]
            sp_alt, climb = self.ALT_SP[idx], self.CLIMB[idx]
            at = np.where(np.isnan(sp_alt), np.where(np.isnan(climb), at, at + climb * dt), sp_alt)
            at = np.maximum(at, 0.0)
            new = at + (old - at) * self._decay
            alt = np.maximum(0.0, np.minimum(old + self._climb_step,
                                             np.maximum(old - self._climb_step, new)))
            ground = alt <= AIR_M       # not moving after this altitude step: the vehicle's
            out = trip | ground
            if out.any():
                for i in idx[out]:
                    self.leave(int(i))
                keep = ~out
                idx, old, at, alt = idx[keep], old[keep], at[keep], alt[keep]
            self.ALT_T[idx], self.ALT[idx] = at, alt
            self.RATE[idx] = (alt - old) / dt
            self._step_rows(idx, t_new)
        idle = rows[~self.MOVING[rows]]
        if idle.size:             # disarmed on the ground: held, no input, altitude 0
            self.U[idle] = 0.0
            self.XT[idle] = t_new
        for i in np.flatnonzero(~self.fast & ~self.detached):
            v = self.vehicles[i]
            v._step()
            self.slow_steps += 1
            if v.outbox:
                self.endpoints[i].flush()
        self.steps += 1
        rows = np.flatnonzero(self.fast)
        self.fast_steps += rows.size
        if rows.size:
            self._emit_rows(rows, t_new)
        for i in np.flatnonzero(~self.fast & ~self.detached):
            self.reconsider(int(i))

    def _step_rows(self, idx: np.ndarray, t_new: float) -> None:
        """The zero-order-hold step of rows ``idx`` up to ``t_new``."""
        X, UC = self.X[idx], self.UC[idx]
        h = t_new - self.XT[idx]
        whole = np.abs(h - self.dt) < 1e-12
        new = np.empty_like(X)
        new[whole] = X[whole] @ self._AdT + UC[whole] @ self._BdT
        if not whole.all():
            part = ~whole
            new[part] = self._propagate(X[part], UC[part], np.maximum(h[part], 0.0))
        finite = np.isfinite(np.einsum("ij,ij->i", new, new))
        if not finite.all():
            for i in idx[~finite]:
                self.vehicles[int(i)].counters.nonfinite_state += 1
            new[~finite] = X[~finite]
            UC = np.where(finite[:, None], UC, self.U[idx])
        self.X[idx] = new
        self.U[idx] = UC
        self.XT[idx] = t_new

    def _propagate(self, X: np.ndarray, U: np.ndarray, h: np.ndarray) -> np.ndarray:
        """``Ad(h) x + Bd(h) u`` row by row, each over its own ``h``."""
        p = self._prop
        if p.ok:
            z = p.lam[None, :] * h[:, None]
            ez, p1, _ = _phis(z)
            Vix = X @ p.Vi.T
            VBu = U @ self._VB.T
            return ((ez * Vix + (h[:, None] * p1) * VBu) @ p.V.T).real
        out = np.empty_like(X)
        for r in range(len(h)):
            Ad, Bd = zoh(self._A, self._B, float(h[r]))
            out[r] = Ad @ X[r] + Bd @ U[r]
        return out

    # telemetry -------------------------------------------------------------------------
    def _emit_rows(self, idx: np.ndarray, t: float) -> None:
        """The vector streams due at ``t`` for rows ``idx``, then the vehicles' others."""
        dt = self.dt
        for mid in VECTOR_STREAMS:
            due_all = self.next_due[mid]
            due = idx[due_all[idx] <= t + 1e-9]
            if not due.size:
                continue
            interval = self.interval[mid][due]
            nxt = due_all[due] + interval
            k = interval / dt
            grid = np.abs(k - np.round(k)) < 1e-6
            nxt = np.where(grid, np.round(nxt / dt) * dt, nxt)
            due_all[due] = np.where(nxt > t - interval, nxt, t + interval)
            self._send(mid, due, t)
        other = idx[self.OTHER_DUE[idx] <= t + 1e-9]
        for i in other:
            i = int(i)
            self.sync(i)
            v = self.vehicles[i]
            v._emit_due()
            self.OTHER_DUE[i] = v._earliest_due
            self.endpoints[i].flush()
            self.SEQ[i] = self.endpoints[i].codec.mav.seq
            if self._gcs[i] is not None:
                self.SEQ2[i] = self._gcs[i].codec.mav.seq

    def _fields(self, mid: int, rows: np.ndarray, t: float) -> dict:
        X, U, alt, rate = self.X[rows], self.U[rows], self.ALT[rows], self.RATE[rows]
        moving = self.MOVING[rows][:, None]
        boot_ms = int(round(t * 1000)) & 0xFFFFFFFF
        if mid == _ATT:
            if self._attitude_input:
                tilt = np.where(moving, U, 0.0)
            else:
                acc = (X @ self._A.T + U @ self._B.T) @ self._CAT
                tilt = np.where(moving, np.arctan(acc / GRAVITY_M_S2), 0.0)
            yaw = (self.YAW[rows] + math.pi) % (2 * math.pi) - math.pi
            return {"time_boot_ms": boot_ms, "roll": tilt[:, 1], "pitch": -tilt[:, 0], "yaw": yaw}
        vel = np.where(moving, X @ self._CAT + U @ self._CBT, 0.0)
        pos = X @ self._CT
        if mid == _LPN:
            local = pos - self.HOME[rows]
            return {"time_boot_ms": boot_ms, "x": local[:, 0], "y": local[:, 1], "z": -alt,
                    "vx": vel[:, 0], "vy": vel[:, 1], "vz": -rate}
        lat, lon = self._geodetic(rows, pos)
        if mid == _GPS:
            return self._gps_fields(rows, t, lat, lon, vel, alt)

        def i16(a):
            return np.clip(np.rint(a), -32768, 32767)

        return {"time_boot_ms": boot_ms, "lat": np.rint(lat * 1e7), "lon": np.rint(lon * 1e7),
                "alt": np.rint((self.ALT0[rows] + alt) * 1000), "relative_alt": np.rint(alt * 1000),
                "vx": i16(vel[:, 0] * 100), "vy": i16(vel[:, 1] * 100), "vz": i16(-rate * 100),
                "hdg": np.rint(np.degrees(self.YAW[rows]) * 100) % 36000}

    def _geodetic(self, rows, pos) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude of mission-frame positions, as the vehicle's ``_geodetic``."""
        lat = self.LAT0[rows] + pos[:, 0] * self.DPM[rows, 0]
        lon = (self.LON0[rows] + pos[:, 1] * self.DPM[rows, 1] + 180.0) % 360.0 - 180.0
        return lat, lon

    def _gps_fields(self, rows, t, lat, lon, vel, alt) -> dict:
        """GPS_RAW_INT as :meth:`sim_stub.telemetry.TelemetryStreams._msg_gps_raw_int` builds it."""
        g = self.vehicles[0].flavour.gps
        speed = np.hypot(vel[:, 0], vel[:, 1])
        cog = np.where(speed > 0, np.rint(np.degrees(np.arctan2(vel[:, 1], vel[:, 0])) * 100) % 36000,
                       0)
        alt_mm = np.rint((self.ALT0[rows] + alt) * 1000)
        return {"time_usec": int(round(t * 1e6)), "fix_type": ml.GPS_FIX_TYPE_3D_FIX,
                "lat": np.rint(lat * 1e7), "lon": np.rint(lon * 1e7), "alt": alt_mm,
                "eph": int(round(g.hdop * 100)), "epv": int(round(g.vdop * 100)),
                "vel": np.minimum(np.rint(speed * 100), 65534), "cog": cog,
                "satellites_visible": g.satellites, "alt_ellipsoid": alt_mm,
                "h_acc": int(round(g.h_acc_m * 1000)), "v_acc": int(round(g.v_acc_m * 1000)),
                "vel_acc": int(round(g.vel_acc_m_s * 1000))}

    def _send(self, mid: int, rows: np.ndarray, t: float) -> None:
        seq = self.SEQ[rows]
        frames, lengths = _ENCODERS[mid].encode(self._fields(mid, rows, t), seq, self.SYSID[rows])
        self.SEQ[rows] = seq + 1          # uint8: wraps at 256 as the codec's does
        self.SENT[rows] += 1
        width = frames.shape[1]
        data = memoryview(frames.reshape(-1))
        eps, sendto = self.endpoints, self._sendto
        # the latest LOCAL_POSITION_NED, which a lockstep wait repeats
        keep = mid == _LPN and self.vehicles[0].lockstep_hold_s is not None
        index = rows.tolist()
        for r, (i, n) in enumerate(zip(index, lengths.tolist(), strict=True)):
            buf = data[r * width:r * width + n]
            ep = eps[i]
            if keep:
                ep.last_position = bytes(buf)
            send = sendto[i]
            try:
                if ep._peers:
                    for addr in ep.targets():
                        send(buf, addr)
                else:
                    send(buf, ep.remote)
            except (BlockingIOError, InterruptedError):
                pass  # a full send buffer drops the datagram, as UDP may
            except OSError:
                self.vehicles[i].counters.tx_errors += 1
        linked = [r for r, i in enumerate(index) if self._gcs[i] is not None]
        if linked:
            self._send_gcs(mid, rows, t, np.array(linked))

    def _send_gcs(self, mid: int, rows: np.ndarray, t: float, linked: np.ndarray) -> None:
        """The same messages on the rows' GCS links, each with its own sequence numbers."""
        sub = rows[linked]
        seq = self.SEQ2[sub]
        frames, lengths = _ENCODERS[mid].encode(self._fields(mid, sub, t), seq, self.SYSID[sub])
        self.SEQ2[sub] = seq + 1
        for r, i in enumerate(sub.tolist()):
            link = self._gcs[i]
            link.send_frame(frames[r, :lengths[r]].tobytes())

    # setpoints -------------------------------------------------------------------------
    def _on_readable(self) -> None:
        """Read every ready socket; setpoints of moving rows go into one batch, anything else
        to its vehicle in arrival order (a vehicle's batch is applied before its next other
        message)."""
        try:
            events = self._epoll.poll(0)
        except (OSError, ValueError):
            return
        fast, moving, eps, socks = self.fast, self.MOVING, self.endpoints, self._socks
        batch: list = []
        pending: set[int] = set()
        for fd, _ in events:
            i = self._fd_index.get(fd)
            if i is None:
                continue
            sock, ep = socks[i], eps[i]
            for _ in range(_READ_BURST):
                try:
                    data, anc, _flags, addr = sock.recvmsg(2048, 64)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    ep.error_received(exc)
                    break
                rx = None
                if anc:
                    level, kind, payload = anc[0]
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                        sec, nsec = _TS.unpack_from(payload)
                        rx = sec + nsec * 1e-9
                if (moving[i] and fast[i] and len(data) >= 12 and data[0] == 0xFD
                        and len(data) == 12 + data[1] and data[2] == 0 and data[7] == _SPT
                        and data[8] == 0 and data[9] == 0 and addr == ep.remote):
                    batch.append((i, data, rx))
                    pending.add(i)
                    continue
                if i in pending:
                    self._apply(batch)
                    batch, pending = [], set()
                ep.rx_wall_s = rx
                ep.datagram_received(data, addr)
        if batch:
            self._apply(batch)

    def _mask_ok(self, mask: int) -> bool:
        """Whether a SET_POSITION_TARGET_LOCAL_NED with ``mask`` is, by the flavour's own
        parser, a velocity setpoint (north, east, down; a yaw rate may be given) that flies
        as the profile's input: checked once per mask, on a probe message."""
        ok = self._masks.get(mask)
        if ok is None:
            probe = ml.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, ml.MAV_FRAME_LOCAL_NED, mask, 1.0, 1.0, -1.0, 1.0, 1.0, 0.5,
                1.0, 1.0, 1.0, 1.0, 1.0)
            pt, _, _ = self.vehicles[0].flavour.position_target(position_target_fields(probe))
            ok = (self._velocity_input and pt is not None and pt.vel_ne is not None
                  and pt.vel_d is not None and pt.pos_ne is None and pt.pos_d is None
                  and pt.acc_ne is None and pt.acc_d is None and pt.yaw_rad is None
                  and not pt.force)
            self._masks[mask] = ok
        return ok

    def _apply(self, batch: list) -> None:
        """Take a batch of candidate setpoints: the rows whose frame, target, mask and values
        the vehicle itself would take as a plain velocity setpoint within its limits are
        applied here at their arrival times; every other one goes to its vehicle. The batch
        is taken in rounds: one physics step of arrivals, each vehicle once, in order."""
        clock = self.endpoints[0].clock
        now = clock.now() if clock is not None else self.steps * self.dt
        speedup = getattr(clock, "speedup", None)
        if speedup is not None and not isinstance(clock, ManualClock):
            # the kernel's receive time mapped onto the clock (VehicleEndpoint._arrival_time)
            wall = time.time()
            times = [now if rx is None else now - max(0.0, wall - rx) * speedup
                     for _, _, rx in batch]
        else:
            times = [now] * len(batch)
        step_of = [math.floor(t / self.dt + 1e-6) for t in times]
        order = sorted(range(len(batch)), key=lambda k: step_of[k])
        round_, seen, step = [], set(), None
        for k in order:
            i = batch[k][0]
            if round_ and (step_of[k] != step or i in seen):
                self._apply_round(round_)
                round_, seen = [], set()
            round_.append((*batch[k], times[k]))
            seen.add(i)
            step = step_of[k]
        if round_:
            self._apply_round(round_)

    def _apply_round(self, items: list) -> None:
        n = len(items)
        rows = np.fromiter((it[0] for it in items), dtype=np.int64, count=n)
        raw = np.frombuffer(b"".join(it[1].ljust(65, b"\0") for it in items),
                            dtype=np.uint8).reshape(n, 65)
        plen = raw[:, 1].astype(np.int64)
        crc = x25_crc(raw[:, 1:63], 9 + plen, self._spt.crc_extra)
        r = np.arange(n)
        sent_crc = (raw[r, np.minimum(10 + plen, 64)].astype(np.uint16)
                    | (raw[r, np.minimum(11 + plen, 64)].astype(np.uint16) << 8))
        good = (plen <= 53) & (sent_crc == crc)
        body = raw[:, 10:63].copy()
        body[np.arange(53)[None, :] >= plen[:, None]] = 0
        msg = body.view(self._spt.dtype).reshape(n)
        vx, vy, vz = (msg[k].astype(float) for k in ("vx", "vy", "vz"))
        masks, where = np.unique(msg["type_mask"], return_inverse=True)
        mask_ok = np.array([self._mask_ok(int(m)) for m in masks], dtype=bool)[where.reshape(-1)]
        good &= (mask_ok & (msg["coordinate_frame"] == ml.MAV_FRAME_LOCAL_NED)
                 & ((msg["target_system"] == 0) | (msg["target_system"] == self.SYSID[rows]))
                 & (msg["target_component"] <= 1)
                 & np.isfinite(vx) & np.isfinite(vy) & np.isfinite(vz)
                 & np.isfinite(msg["yaw_rate"].astype(float))
                 & ~(np.hypot(vx, vy) > self._speed) & ~(np.abs(-vz) > self._climb))
        ta = np.fromiter((it[3] for it in items), dtype=float, count=n)
        self.advance_to(float(ta.max()))   # one step's arrivals; may hand rows back
        good &= self.fast[rows] & self.MOVING[rows]
        # lockstep: a stamp older than one already taken (reordered on the way) is the
        # vehicle's to refuse (sim_stub.protocol: counted stale, not applied)
        t = self.steps * self.dt
        stamp_all = msg["time_boot_ms"] * 1e-3
        held = np.array([self.vehicles[i].lockstep_hold_s is not None for i in rows.tolist()])
        latest = np.where(np.isnan(self.STAMP[rows]), self.STAMP0[rows], self.STAMP[rows])
        fresh_all = ((stamp_all > 0) & (stamp_all - t >= -STAMP_WINDOW_S)
                     & (stamp_all - t <= STAMP_AHEAD_S))
        good &= ~(held & fresh_all & (stamp_all < latest))
        for k in np.flatnonzero(~good):
            i, data, rx, _ = items[k]
            ep = self.endpoints[i]
            ep.rx_wall_s = rx
            ep.datagram_received(data, ep.remote)
        if not good.any():
            return
        g = np.flatnonzero(good)
        rows, ta = rows[g], ta[g]
        # sync_to: the state to the arrival with the command in force, then the new command
        t_next = (self.steps + 1) * self.dt
        tc = np.minimum(ta, t_next)
        h = tc - self.XT[rows]
        split = h > 1e-9
        if split.any():
            sr = rows[split]
            x = self._propagate(self.X[sr], self.UC[sr], h[split])
            finite = np.isfinite(np.einsum("ij,ij->i", x, x))
            self.X[sr[finite]] = x[finite]
            self.U[sr[finite]] = self.UC[sr[finite]]
            self.XT[sr[finite]] = tc[split][finite]
        climb_before = ~np.isnan(self.CLIMB[rows])
        self.ALT_T[rows] = np.where(climb_before, self.ALT_T[rows], self.ALT[rows])
        self.CLIMB[rows] = -vz[g]
        self.ALT_SP[rows] = math.nan
        self.UC[rows, 0], self.UC[rows, 1] = vx[g], vy[g]
        self.SP_T[rows] = t
        self.SP_DIRTY[rows] = True
        self.LOSS_T0[rows] = t
        self.TAKEN[rows] += 1
        self.TCLOCK[rows] = np.maximum(self.TCLOCK[rows], ta)
        stamp = stamp_all[g]
        fresh = fresh_all[g]
        # with a lockstep hold, a stamp whose interval is already over holds nothing
        hold = np.array([self.vehicles[i].lockstep_hold_s or 0.0 for i in rows.tolist()])
        fresh &= ~held[g] | (stamp + hold >= t - 1e-9)
        if fresh.any():
            sr = rows[fresh]
            st = stamp[fresh]
            last = np.where(np.isnan(self.STAMP[sr]), self.STAMP0[sr], self.STAMP[sr])
            self.GATE_RESET[sr] |= ~(st <= last)      # a newer stamp (or the first)
            self.STAMP[sr] = st
        self.batched_setpoints += rows.size
        server = self.endpoints[0].server
        if server is not None:
            server.arrived()
