"""A busy stub still applies a setpoint from when it arrived: the kernel's receive time stamp
reaches the vehicle endpoint."""

import asyncio
import socket
import time

from sim_stub.server import VehicleEndpoint, _TimestampedUDP


class _Probe(VehicleEndpoint):
    def __init__(self):  # no vehicle: only the time stamps are looked at
        self.rx_wall_s = None
        self.seen: list[tuple[float | None, float]] = []

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        self.seen.append((self.rx_wall_s, time.time()))
        self.rx_wall_s = None


def test_receive_time_stamp_survives_a_busy_loop():
    async def main():
        loop = asyncio.get_running_loop()
        probe = _Probe()
        transport = _TimestampedUDP.open(loop, probe, ("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            sent = time.time()
            s.sendto(b"x", ("127.0.0.1", port))
            time.sleep(0.1)  # the loop is busy: it reads the datagram 100 ms late
            deadline = time.time() + 2.0
            while not probe.seen and time.time() < deadline:
                await asyncio.sleep(0.001)
        transport.close()
        return sent, probe.seen

    sent, seen = asyncio.run(main())
    assert seen, "the datagram never arrived"
    rx, handled = seen[0]
    assert handled - sent >= 0.1
    assert rx is not None and abs(rx - sent) < 0.02, (rx - sent, handled - sent)
