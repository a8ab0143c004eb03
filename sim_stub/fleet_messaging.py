"""The per-row messaging of a :class:`sim_stub.fleet.Fleet`: its sockets, the streams its
rows send, the setpoints its rows take.

Holds :class:`RowMessaging`, the part of :class:`~sim_stub.fleet.Fleet` that talks MAVLink:
it reads every vehicle's socket through one epoll set, takes the velocity setpoints of
moving rows in batches (what the vehicle itself would take, applied at their arrival times;
anything else goes to the vehicle), and sends the vector streams of the rows as frames
encoded row-wise (:mod:`sim_stub.fleet_frames`). It is a base class of
:class:`~sim_stub.fleet.Fleet` and works on the arrays :class:`~sim_stub.fleet.Fleet`
makes; it steps them through the fleet's own :meth:`~sim_stub.fleet.Fleet.advance_to`,
:meth:`~sim_stub.fleet.Fleet.sync` and :meth:`~sim_stub.fleet.Fleet._propagate`.

May import numpy, :mod:`gfmav.mavlink`, :mod:`gfmav.vehicle`, :mod:`sim_stub.clock`,
:mod:`sim_stub.protocol` and :mod:`sim_stub.fleet_frames`; not :mod:`sim_stub.fleet`
(which imports this module) nor :mod:`sim_stub.server`.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time

import numpy as np

from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.codec import position_target_fields
from gfmav.vehicle import GRAVITY_M_S2
from sim_stub.clock import ManualClock
from sim_stub.fleet_frames import _ATT, _ENCODERS, _GPS, _LPN, VECTOR_STREAMS, x25_crc
from sim_stub.protocol import STAMP_AHEAD_S, STAMP_WINDOW_S

__all__ = ["RowMessaging"]

_SPT = ml.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_READ_BURST = 64
"""Datagrams read from one socket per wake-up (the rest wait for the next)."""
_TS = struct.Struct("qq")


class RowMessaging:
    """The sockets, streams and setpoints of a fleet's rows: a base class of
    :class:`sim_stub.fleet.Fleet`, on the arrays its ``__init__`` makes (see the module
    docstring)."""

    # sockets ---------------------------------------------------------------------------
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
