"""An asyncio MAVLink endpoint on the ground-station side, with pymavlink connection strings.

``udpin:HOST:PORT`` listens (replies go to the last sender: the PX4-SITL layout, where the
vehicle streams to the port), ``udpout:HOST:PORT`` sends first, ``tcp:HOST:PORT`` connects,
and a device path (``/dev/ttyACM0[,BAUD]``) opens a serial port. The codec is
:class:`gfmav.mavlink.codec.Codec` (sans-I/O); this module only moves bytes.

Signing (MAVLink 2, :mod:`gfmav.mavlink.signing`): a link given a key signs everything it
sends and hands on only frames signed with that key, fresh and not replayed; the rest are
counted (:attr:`MavlinkLink.signing`) and the first one is reported as one line.
``gfmav agent --mavlink-key FILE`` sets the key for every link the command opens
(:func:`link_signing`), so that the agent's code between the CLI and the link needs no key.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import os
import socket
import termios
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

from gfmav.errors import LinkError
from gfmav.mavlink.codec import Codec
from gfmav.mavlink.signing import Signing

__all__ = ["LinkAddress", "parse_url", "MavlinkLink", "LinkKey", "link_signing"]

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER: what ground stations use


@dataclass(frozen=True)
class LinkKey:
    """The signing key links use, and where a link reports its first refused frame."""

    key: bytes
    """The 32-byte secret (:func:`gfmav.mavlink.signing.load_key`)."""
    link_id: int = 0
    """MAVLink link id written in each signature (one link per vehicle: 0)."""
    log: Callable[[str], None] | None = None


_LINK_KEY: contextvars.ContextVar[LinkKey | None] = contextvars.ContextVar(
    "gfmav_link_key", default=None)


@contextlib.contextmanager
def link_signing(key: LinkKey | None):
    """Within the block (and the asyncio tasks started in it), new links sign with ``key``."""
    token = _LINK_KEY.set(key)
    try:
        yield key
    finally:
        _LINK_KEY.reset(token)


@dataclass(frozen=True)
class LinkAddress:
    kind: str
    """``udpin``, ``udpout``, ``tcp`` or ``serial``."""
    host: str
    port: int
    device: str = ""
    baud: int = 57600


def parse_url(url: str) -> LinkAddress:
    """Parse a pymavlink connection string; one-line :class:`LinkError` when malformed."""
    u = url.strip()
    if u.startswith("/dev/") or u.startswith("COM"):
        dev, _, baud = u.partition(",")
        try:
            return LinkAddress("serial", "", 0, device=dev, baud=int(baud) if baud else 57600)
        except ValueError:
            raise LinkError(f"MAVLink link {url!r}: baud rate {baud!r} is not a number") from None
    kind, _, rest = u.partition(":")
    if kind == "udp":
        kind = "udpin"
    if kind not in ("udpin", "udpout", "tcp") or not rest:
        raise LinkError(f"MAVLink link {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                        "tcp:HOST:PORT or a serial device")
    host, _, port = rest.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise LinkError(f"MAVLink link {url!r}: port {port!r} is not a number") from None
    if not 0 < p < 65536:
        raise LinkError(f"MAVLink link {url!r}: port {p} out of range")
    return LinkAddress(kind, host or "0.0.0.0", p)


class _Datagram(asyncio.DatagramProtocol):
    def __init__(self, link: MavlinkLink):
        self.link = link

    def datagram_received(self, data, addr):
        self.link._received(data, addr, datagram=True)

    def error_received(self, exc):
        self.link.errors += 1


class _Stream(asyncio.Protocol):
    def __init__(self, link: MavlinkLink):
        self.link = link

    def data_received(self, data):
        self.link._received(data, None, datagram=False)

    def connection_lost(self, exc):
        self.link.connected = False


class MavlinkLink:
    """Bytes to and from one vehicle; messages are handed to ``on_message``.

    Parameters
    ----------
    url : str
        pymavlink connection string.
    on_message : callable(msg, t_rx)
        Called for each decoded message with its arrival time (``time.time()``).
    key : LinkKey, optional
        Sign and check frames with it (default: the one :func:`link_signing` set, if any).
    """

    def __init__(self, url: str, on_message: Callable, key: LinkKey | None = None):
        self.address = parse_url(url)
        self.url = url
        self.on_message = on_message
        key = key if key is not None else _LINK_KEY.get()
        self._key_log = None if key is None else key.log
        self.signing = None if key is None else Signing(key.key, link_id=key.link_id)
        """Signing state: ``signing.counts`` has the frames accepted and refused, by reason."""
        self.codec = Codec(GCS_SYSTEM_ID, GCS_COMPONENT_ID, signing=self.signing)
        self.transport = None
        self.peer = None
        """Where a ``udpin`` link sends: the address of the latest datagram that carried a
        message of its vehicle (:attr:`vehicle_sysid`), decoded and, when signing is on,
        accepted. Never set by a datagram that carried none: junk, another system's
        traffic (a PX4 GCS link shares port 14550) or a refused signature cannot take the
        vehicle's setpoints away."""
        self.vehicle_sysid: int | None = None
        """The vehicle's system id, once known (None: any system but a ground station)."""
        self.connected = False
        self.errors = 0
        self.bad_frames = 0
        self.unknown = 0
        self.rx_bytes = 0
        self.tx_messages = 0
        self._fd: int | None = None

    async def open(self) -> MavlinkLink:
        loop = asyncio.get_running_loop()
        a = self.address
        try:
            if a.kind == "udpin":
                self.transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagram(self), local_addr=(a.host, a.port))
            elif a.kind == "udpout":
                self.transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagram(self), family=socket.AF_INET)
                self.peer = (a.host, a.port)
            elif a.kind == "tcp":
                self.transport, _ = await asyncio.wait_for(loop.create_connection(
                    lambda: _Stream(self), a.host, a.port), 5.0)
                self.connected = True
            else:
                self._open_serial(loop)
        except OSError as e:
            raise LinkError(f"MAVLink link {self.url}: {e.strerror or e}") from None
        except TimeoutError:
            raise LinkError(f"MAVLink link {self.url}: connection timed out") from None
        return self

    def _open_serial(self, loop) -> None:
        a = self.address
        fd = os.open(a.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        speed = getattr(termios, f"B{a.baud}", None)
        if speed is None:
            os.close(fd)
            raise LinkError(f"MAVLink link {self.url}: unsupported baud rate {a.baud}")
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        self._fd = fd

        def readable():
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return
            except OSError:
                self.errors += 1
                return
            self._received(data, None, datagram=False)

        loop.add_reader(fd, readable)
        self.connected = True

    def _received(self, data: bytes, addr, datagram: bool) -> None:
        t = time.time()
        self.rx_bytes += len(data)
        dec = self.codec.decode(data, datagram=datagram)
        if addr is not None and self.address.kind == "udpin" and addr != self.peer \
                and any(self._from_vehicle(m) for m in dec.messages):
            self.peer = addr
        self.bad_frames += dec.bad_frames
        self.unknown += len(dec.unknown)
        if dec.rejected:
            self._report_rejected(dec.rejected)
        for m in dec.messages:
            try:
                self.on_message(m, t)
            except Exception:  # a handler bug must not stop the link
                self.errors += 1

    def _from_vehicle(self, m) -> bool:
        src = m.get_srcSystem()
        if self.vehicle_sysid is not None:
            return src == self.vehicle_sysid
        return src != GCS_SYSTEM_ID and not (
            m.get_msgId() == 0 and getattr(m, "type", None) == 6)  # MAV_TYPE_GCS heartbeat

    def _report_rejected(self, rejected: list) -> None:
        if self._key_log is None or self.signing.rejected > len(rejected):
            return  # reported already: the rest are counted only
        reason, m = rejected[0]
        self._key_log(f"MAVLink link {self.url}: dropped a {reason.replace('_', ' ')} "
                      f"{m.get_type()} from system {m.get_srcSystem()} (signing is on; further "
                      f"drops are counted, not reported)")

    def send(self, msg) -> bool:
        """Encode and send; False when there is nobody to send to yet."""
        data = self.codec.encode(msg)
        try:
            if self._fd is not None:
                os.write(self._fd, data)
            elif self.address.kind in ("udpin", "udpout"):
                if self.peer is None or self.transport is None:
                    return False
                self.transport.sendto(data, self.peer)
            else:
                if self.transport is None or self.transport.is_closing():
                    return False
                self.transport.write(data)
        except OSError:
            self.errors += 1
            return False
        self.tx_messages += 1
        return True

    @property
    def mav(self):
        """The dialect's message constructors (``link.mav.heartbeat_encode(...)``)."""
        return self.codec.mav

    def close(self) -> None:
        if self._fd is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._fd)
            except RuntimeError:
                pass
            os.close(self._fd)
            self._fd = None
        if self.transport is not None:
            self.transport.close()
            self.transport = None
