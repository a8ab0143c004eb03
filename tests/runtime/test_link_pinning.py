"""A ``udpin`` MAVLink link answers only its vehicle: the reply address is taken from a
datagram that carried a decoded (and, with signing, accepted) message of the vehicle's system,
never from junk, from another system's traffic (a PX4 instance's GCS link sends to 14550, the
port an ArduCopter agent of a mixed fleet listens on) or from a frame whose signature was
refused. Real UDP sockets on loopback; the vehicle and the intruder are sockets of their own."""

from __future__ import annotations

import asyncio
import socket

import pytest

from gfmav.mavlink.codec import Codec
from gfmav.mavlink.codec import mavlink2 as ml
from gfmav.mavlink.signing import Signing
from gfmav.runtime.link import LinkKey, MavlinkLink
from gfmav.runtime.supervisor import free_udp_base

KEY = bytes(range(32))


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.3)
    return s


def _heartbeat(sysid: int, signing: Signing | None = None) -> bytes:
    c = Codec(sysid, 1, signing=signing)
    return c.encode(ml.MAVLink_heartbeat_message(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4,
                                                 0, 0, ml.MAV_STATE_STANDBY, 3))


def _got(s: socket.socket) -> bool:
    try:
        return bool(s.recv(4096))
    except TimeoutError:
        return False


@pytest.mark.parametrize("signed", [False, True])
def test_the_reply_address_is_the_vehicles_whatever_else_arrives(signed):
    port = free_udp_base(1)
    vehicle, intruder = _sock(), _sock()
    target = ("127.0.0.1", port)

    async def run():
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", lambda m, t: None,
                           key=LinkKey(KEY) if signed else None)
        link.vehicle_sysid = 1
        await link.open()
        try:
            vehicle.sendto(_heartbeat(1, Signing(KEY) if signed else None), target)
            await asyncio.sleep(0.1)
            pinned = link.peer
            assert pinned == vehicle.getsockname()
            for junk in (b"\x00", b"\xfd\x09garbage", _heartbeat(2), _heartbeat(255)):
                intruder.sendto(junk, target)
            if signed:
                intruder.sendto(_heartbeat(1), target)            # the vehicle's id, unsigned
                intruder.sendto(_heartbeat(1, Signing(bytes(32))), target)  # another key
            else:
                intruder.sendto(_heartbeat(1), target)            # the vehicle's id: believed
            await asyncio.sleep(0.1)
            after = link.peer
            link.send(link.mav.heartbeat_encode(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID,
                                                0, 0, ml.MAV_STATE_ACTIVE))
            return pinned, after
        finally:
            link.close()

    pinned, after = asyncio.run(run())
    if signed:
        # nothing the intruder sent moved the link: the vehicle gets our message
        assert after == pinned
        assert _got(vehicle) and not _got(intruder)
    else:
        # unsigned, a datagram in the vehicle's name is the vehicle's (what MAVLink signing is
        # for); junk, other systems and ground stations did not move the link before it
        assert after == intruder.getsockname()
        assert _got(intruder) and not _got(vehicle)
    vehicle.close()
    intruder.close()


def test_junk_and_other_systems_alone_never_pin_a_link():
    port = free_udp_base(1)
    intruder = _sock()

    async def run():
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", lambda m, t: None)
        link.vehicle_sysid = 1
        await link.open()
        try:
            for junk in (b"\x00", _heartbeat(2), _heartbeat(255)):
                intruder.sendto(junk, ("127.0.0.1", port))
            await asyncio.sleep(0.1)
            return link.peer, link.send(link.mav.heartbeat_encode(
                ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE))
        finally:
            link.close()

    peer, sent = asyncio.run(run())
    assert peer is None and sent is False and not _got(intruder)
    intruder.close()
