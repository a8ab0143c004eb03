"""The links of a stub vehicle: its UDP endpoint, PX4's GCS link, a TCP port, and the UDP
transport that stamps each datagram with the kernel's receive time.

Each vehicle gets its own UDP socket (bound to its *local* address) and a
:class:`gfmav.mavlink.codec.Codec`; nothing here is a pymavlink connection. Every message
the vehicle emits goes to its *remote* address (where a client listens, e.g.
``udpin:0.0.0.0:14540``) and to every address that sent it something in the last
:data:`PEER_TTL_S` seconds, so commands are answered where they came from (as PX4 does).

With a :class:`sim_stub.signing.VehicleSigning` (``--mavlink-key``, or a key set by
SETUP_SIGNING) an endpoint signs what it sends and drops unsigned, badly signed and replayed
frames before the vehicle sees them (``Counters.rx_signing_rejected``).

Besides its UDP port a vehicle may serve the other ports of a SITL swarm
(:mod:`sim_stub.ports`): PX4's GCS link (a second UDP port that streams to 14550) and
ArduPilot's SERIAL0 on TCP (``tcp:127.0.0.1:5760+10 i``). Each is one more link of the same
vehicle: what it receives goes to the vehicle, what the vehicle sends goes out on every link.

May import :mod:`gfmav.mavlink`, :mod:`sim_stub.clock`, :mod:`sim_stub.signing` and
:mod:`sim_stub.vehicle`; :mod:`sim_stub.server` only under ``TYPE_CHECKING`` (the server
that binds the endpoints and drives the clock imports this module).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import struct
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from gfmav.mavlink.codec import Codec
from sim_stub.clock import Clock, ManualClock
from sim_stub.signing import VehicleSigning, rules_for
from sim_stub.vehicle import StubVehicle

if TYPE_CHECKING:
    from sim_stub.server import StubServer

__all__ = ["VehicleEndpoint", "EndpointInfo", "PEER_TTL_S"]

PEER_TTL_S = 10.0
"""A client that sent nothing for this long (real seconds) gets no more messages."""
_MAX_PEERS = 8
_TCP_BACKLOG = 1 << 20
"""Bytes queued for a TCP client beyond which its messages are dropped."""
_LOCAL_POSITION_NED = 32


@dataclass(frozen=True)
class EndpointInfo:
    """Where one stub vehicle listens and streams."""

    name: str
    system_id: int
    autopilot: str
    local: tuple[str, int]
    remote: tuple[str, int]
    gcs: tuple[tuple[str, int], tuple[str, int]] | None = None
    """The GCS link's ``(local, remote)`` UDP addresses, if served."""
    tcp: tuple[str, int] | None = None
    """The TCP address it serves MAVLink on, if any."""

    def describe(self) -> str:
        lh, lp = self.local
        rh, rp = self.remote
        text = (f"stub {self.name!r} sysid {self.system_id} ({self.autopilot}): listening on "
                f"udp {lh}:{lp}, streaming to {rh}:{rp} - connect with udpin:0.0.0.0:{rp} "
                f"(MAVSDK udpin://0.0.0.0:{rp})")
        if self.gcs is not None:
            (gh, gp), (qh, qp) = self.gcs
            text += f"; GCS link udp {gh}:{gp} streaming to {qh}:{qp}"
        if self.tcp is not None:
            text += f"; tcp:{self.tcp[0]}:{self.tcp[1]}"
        return text


class VehicleEndpoint(asyncio.DatagramProtocol):
    """The datagram protocol of one vehicle: decode, hand to the vehicle, send its outbox."""

    def __init__(self, vehicle: StubVehicle, remote: tuple[str, int],
                 local: tuple[str, int] = ("127.0.0.1", 0), signing: VehicleSigning | None = None):
        self.vehicle = vehicle
        self.codec = Codec(vehicle.system_id, 1)
        self.signing = VehicleSigning(rules=rules_for(vehicle.flavour.name)) \
            if signing is None else signing
        """The vehicle's signing (off until a key or SETUP_SIGNING), shared by its links."""
        self.signing.attach(self.codec)
        self.links: list[_GcsLink | _TcpServer] = []
        """The vehicle's other links (PX4's GCS link, a TCP port), bound by the server."""
        self.remote = (remote[0], int(remote[1]))
        self.local = (local[0], int(local[1]))
        self.last_position: bytes | None = None
        """The latest LOCAL_POSITION_NED frame sent (:meth:`repeat_position`)."""
        self.last_position_t: float | None = None
        """Its time stamp (vehicle time, s)."""
        self.last_position_sent = -math.inf
        """When it was last sent, new or repeated (the loop's clock, real s)."""
        self.last_new_position_sent = -math.inf
        """When a new one was last sent (the loop's clock, real s)."""
        self.transport = None
        self._peers: dict[tuple, float] = {}
        self._time = None
        self.clock: Clock | None = None
        """The server's clock; setpoints are applied at their arrival time on it."""
        self.rx_wall_s: float | None = None
        """Kernel receive time (unix s) of the datagram being handled, when known."""
        self.server: StubServer | None = None
        self.fleet = None
        """The :class:`sim_stub.fleet.Fleet` that steps this vehicle, if any."""
        self.fleet_index = -1
        self.boot_t = 0.0
        """Server time at which the vehicle's clock reads 0 (moves on at a reboot)."""
        self.down_until: float | None = None
        """While powered off (:meth:`StubServer.reboot`): the loop time it boots again."""
        self.reboots = 0

    def connection_made(self, transport) -> None:
        self.transport = transport
        self._time = asyncio.get_running_loop().time

    @property
    def local_address(self) -> tuple[str, int]:
        if self.transport is None:
            return self.local
        return self.transport.get_extra_info("sockname")[:2]

    def info(self) -> EndpointInfo:
        v = self.vehicle
        gcs = next((ln for ln in self.links if isinstance(ln, _GcsLink)), None)
        tcp = next((ln for ln in self.links if isinstance(ln, _TcpServer)), None)
        return EndpointInfo(v.name, v.system_id, v.flavour.name, self.local_address, self.remote,
                            gcs=None if gcs is None else (gcs.local_address, gcs.remote),
                            tcp=None if tcp is None else tcp.local_address)

    def datagram_received(self, data: bytes, addr) -> None:
        decoded = self.codec.decode(data)
        if addr[:2] != self.remote and (decoded.messages or addr in self._peers):
            self._peers[addr] = self._time()
            if len(self._peers) > _MAX_PEERS:
                del self._peers[min(self._peers, key=self._peers.get)]
        self.deliver(decoded)

    def deliver(self, decoded) -> None:
        """Hand what one of the vehicle's links decoded to the vehicle and send its replies."""
        if self.down_until is not None:
            return  # powered off: nothing is heard
        c = self.vehicle.counters
        c.rx_bad_frames += decoded.bad_frames
        c.rx_unknown_id += len(decoded.unknown)
        c.rx_truncated += decoded.truncated > 0
        c.rx_signing_rejected += len(decoded.rejected)
        fleet = self.fleet if decoded.messages else None
        if decoded.messages and self.clock is not None:
            t = self._arrival_time()
            if fleet is not None:
                fleet.advance_to(t)      # the whole fleet to the arrival, then this vehicle
                fleet.leave(self.fleet_index)
            self.vehicle.sync_to(t - self.boot_t)
        elif fleet is not None:
            fleet.leave(self.fleet_index)
        for msg in decoded.messages:
            if self.signing.handle(msg, self.vehicle.system_id):
                continue
            try:
                self.vehicle.handle(msg)
            except Exception:  # a bug must cost one message, not the endpoint
                c.internal_errors += 1
        self.flush()
        if fleet is not None:
            fleet.reconsider(self.fleet_index)
        if decoded.messages and self.server is not None:
            self.server.arrived()

    def error_received(self, exc) -> None:
        self.vehicle.counters.tx_errors += 1

    def _arrival_time(self) -> float:
        """Simulated time at which the datagram being handled arrived.

        With a real-time clock this is the kernel's receive time stamp mapped onto the
        clock, so a stub that was busy (or descheduled) when a setpoint came still applies
        it from when it came, as an autopilot would; otherwise the clock's time now.
        """
        now = self.clock.now()
        rx, self.rx_wall_s = self.rx_wall_s, None
        speedup = getattr(self.clock, "speedup", None)
        if rx is None or speedup is None or isinstance(self.clock, ManualClock):
            return now
        return now - max(0.0, time.time() - rx) * speedup

    def gate_t(self) -> float:
        """The vehicle's lockstep gate on the server's clock (``inf``: none, or powered off)."""
        if self.down_until is not None:
            return math.inf
        f = self.fleet
        if f is not None and f.fast[self.fleet_index]:
            return f.gate_t(self.fleet_index) + self.boot_t
        return self.vehicle.gate_t() + self.boot_t

    def sample_at_gate(self) -> None:
        """Lockstep, the clock stopped at this vehicle's gate: its controller ticks on the
        sample at that time, so send one unless the stream just did. A stream whose interval
        is not a whole number of physics steps (ArduPilot's 40 Hz is 25 ms, on 10 ms steps),
        or out of phase with the controller's ticks, has none there, and the clock and the
        controller would wait for each other until the gate timeout."""
        v = self.vehicle
        if (self.fleet is not None or self.down_until is not None
                or _LOCAL_POSITION_NED not in v.streams
                or (self.last_position_t is not None
                    and self.last_position_t >= v._time_boot_ms() * 1e-3 - 5e-4)):
            return
        v.outbox.append(v._BUILDERS[_LOCAL_POSITION_NED](v))
        self.flush()

    def repeat_position(self) -> None:
        """Send the latest LOCAL_POSITION_NED again (lockstep: a controller waiting for the
        sample that a lost datagram carried would otherwise hold the clock)."""
        if self.last_position is None or self.transport is None or self.transport.is_closing() \
                or self.down_until is not None:
            return
        for addr in [self.remote, *self._peers]:
            try:
                self.transport.sendto(self.last_position, addr)
            except OSError:
                self.vehicle.counters.tx_errors += 1
        self.last_position_sent = self._time()
        self.vehicle.counters.lockstep_repeats += 1

    def targets(self) -> list[tuple]:
        """Where what the vehicle sends goes: the stream address and every recent peer."""
        if not self._peers:
            return [self.remote]
        now = self._time()
        stale = [a for a, t in self._peers.items() if now - t > PEER_TTL_S]
        for a in stale:
            del self._peers[a]
        return [self.remote, *self._peers]

    def flush(self) -> None:
        """Encode and send everything the vehicle queued."""
        msgs = self.vehicle.drain()
        if not msgs or self.transport is None or self.transport.is_closing():
            return
        targets = self.targets()
        for msg in msgs:
            try:
                buf = self.codec.encode(msg)
            except Exception:  # a field out of its wire range: drop that message only
                self.vehicle.counters.tx_errors += 1
                continue
            if msg.get_msgId() == _LOCAL_POSITION_NED:
                # its own time: it may have been queued a step or more before this flush
                self.last_position, self.last_position_t = buf, msg.time_boot_ms * 1e-3
                self.last_position_sent = self.last_new_position_sent = self._time()
            for addr in targets:
                try:
                    self.transport.sendto(buf, addr)
                except OSError:
                    self.vehicle.counters.tx_errors += 1
        for link in self.links:
            link.send(msgs)


class _GcsLink(asyncio.DatagramProtocol):
    """PX4's GCS link of one vehicle: its own UDP port, streaming to the GCS port (and to
    whoever sent it something), with its own sequence numbers (a MAVLink instance of PX4's)."""

    def __init__(self, ep: VehicleEndpoint, local: tuple[str, int], remote: tuple[str, int]):
        self.ep = ep
        self.local, self.remote = local, remote
        self.codec = Codec(ep.vehicle.system_id, 1)
        ep.signing.attach(self.codec)
        self.transport = None
        self._peers: dict[tuple, float] = {}

    async def open(self, loop) -> None:
        self.remote = (socket.gethostbyname(self.remote[0]), int(self.remote[1]))
        await loop.create_datagram_endpoint(lambda: self, local_addr=self.local)

    def connection_made(self, transport) -> None:
        self.transport = transport

    @property
    def local_address(self) -> tuple[str, int]:
        return self.transport.get_extra_info("sockname")[:2] if self.transport else self.local

    def datagram_received(self, data: bytes, addr) -> None:
        decoded = self.codec.decode(data)
        if addr[:2] != self.remote and decoded.messages:
            self._peers[addr] = time.monotonic()
            if len(self._peers) > _MAX_PEERS:
                del self._peers[min(self._peers, key=self._peers.get)]
        self.ep.deliver(decoded)

    def error_received(self, exc) -> None:
        self.ep.vehicle.counters.tx_errors += 1

    def send(self, msgs: list) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        for msg in msgs:
            try:
                buf = self.codec.encode(msg)
            except Exception:  # a field out of its wire range: drop that message only
                continue
            self.send_frame(buf)

    def send_frame(self, buf: bytes) -> None:
        """One encoded frame to the GCS port and every recent peer of this link."""
        if self.transport is None or self.transport.is_closing():
            return
        if self._peers:
            now = time.monotonic()
            for a in [a for a, t in self._peers.items() if now - t > PEER_TTL_S]:
                del self._peers[a]
        for addr in (self.remote, *self._peers):
            self.transport.sendto(buf, addr)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class _TcpServer:
    """MAVLink on a TCP port of one vehicle (ArduPilot SITL's SERIAL0): every connected
    client gets the vehicle's messages and may command it; each connection has its own codec."""

    def __init__(self, ep: VehicleEndpoint, local: tuple[str, int]):
        self.ep = ep
        self.local = local
        self.server: asyncio.AbstractServer | None = None
        self.connections: list[_TcpConnection] = []

    async def open(self, loop) -> None:
        self.server = await loop.create_server(lambda: _TcpConnection(self), *self.local)

    @property
    def local_address(self) -> tuple[str, int]:
        if self.server is None or not self.server.sockets:
            return self.local
        return self.server.sockets[0].getsockname()[:2]

    def send(self, msgs: list) -> None:
        for conn in list(self.connections):
            conn.send(msgs)

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        for conn in list(self.connections):
            conn.transport.close()


class _TcpConnection(asyncio.Protocol):
    def __init__(self, owner: _TcpServer):
        self.owner = owner
        self.codec = Codec(owner.ep.vehicle.system_id, 1)
        owner.ep.signing.attach(self.codec)
        self.transport = None

    def connection_made(self, transport) -> None:
        self.transport = transport
        ep = self.owner.ep
        if ep.fleet is not None:
            ep.fleet.leave(ep.fleet_index)   # a row sends on UDP links only
        self.owner.connections.append(self)

    def connection_lost(self, exc) -> None:
        with contextlib.suppress(ValueError):
            self.owner.connections.remove(self)

    def data_received(self, data: bytes) -> None:
        self.owner.ep.deliver(self.codec.decode(data, datagram=False))

    def send(self, msgs: list) -> None:
        if self.transport.is_closing() or self.transport.get_write_buffer_size() > _TCP_BACKLOG:
            return  # a client that does not read loses messages, as on a full serial port
        for msg in msgs:
            try:
                self.transport.write(self.codec.encode(msg))
            except Exception:  # a field out of its wire range: drop that message only
                continue


# Linux's SO_TIMESTAMPNS (the control message it produces is SCM_TIMESTAMPNS, the same number);
# Python's socket module does not name it.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)


class _TimestampedUDP(asyncio.DatagramTransport):
    """A UDP transport that hands the kernel's receive time stamp (``SO_TIMESTAMPNS``) to its
    protocol as ``rx_wall_s`` before each datagram (asyncio's own transport drops it)."""

    _TS = struct.Struct("qq")

    def __init__(self, loop, sock: socket.socket, protocol):
        super().__init__()
        self._loop, self._sock, self._protocol = loop, sock, protocol
        self._closing = False
        # the innermost protocol (under fault-injection wrappers) takes the time stamp only
        # when it gets the datagram at once
        self._stamped = protocol if isinstance(protocol, VehicleEndpoint) else None
        loop.add_reader(sock.fileno(), self._read)
        protocol.connection_made(self)

    @classmethod
    def open(cls, loop, protocol, local: tuple[str, int]) -> _TimestampedUDP:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if _SO_TIMESTAMPNS is not None:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            sock.bind(local)
        except OSError:
            sock.close()
            raise
        return cls(loop, sock, protocol)

    def _read(self) -> None:
        for _ in range(256):
            try:
                data, anc, _flags, addr = self._sock.recvmsg(65536, 64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._protocol.error_received(exc)
                return
            if self._stamped is not None:
                for level, kind, payload in anc:
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS \
                            and len(payload) >= self._TS.size:
                        sec, nsec = self._TS.unpack_from(payload)
                        self._stamped.rx_wall_s = sec + nsec * 1e-9
            self._protocol.datagram_received(data, addr)

    def sendto(self, data, addr=None) -> None:
        if self._closing:
            return
        try:
            self._sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            pass  # a full send buffer drops the datagram, as UDP may
        except OSError as exc:
            self._protocol.error_received(exc)

    def get_extra_info(self, name, default=None):
        if name == "sockname":
            return self._sock.getsockname()
        if name == "socket":
            return self._sock
        return default

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        self._loop.remove_reader(self._sock.fileno())
        self._sock.close()
        self._loop.call_soon(self._protocol.connection_lost, None)

    def abort(self) -> None:
        self.close()
