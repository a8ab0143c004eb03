"""Fixtures for the stub tests: free UDP ports, stub servers in a thread, pymavlink clients."""

from __future__ import annotations

import asyncio
import random
import socket
import time
from pathlib import Path

import pytest

from gfmav.mavlink.codec import Codec
from gfmav.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[2]
GCS_SYSID = 255


def udp_port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
    except OSError:
        return False
    finally:
        s.close()
    return True


def free_ports(count: int = 1, stride: int = 1, span: int = 1) -> int:
    """A base port in 20000-40000 with ``base + stride*i + j`` free (i < count, j < span)."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 40000 - stride * count - span)
        ports = [base + stride * i + j for i in range(count) for j in range(span)]
        if all(udp_port_free(p) for p in ports):
            return base
    raise RuntimeError("no free UDP port range found")


async def until(coro_fn, cond, timeout: float, what: str):
    """Await ``coro_fn()`` until ``cond(value)``, failing after ``timeout`` real seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = await coro_fn()
        if cond(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what} (last: {value})")
        await asyncio.sleep(0.02)


def wait_for(cond, timeout: float = 5.0, interval: float = 0.01, what: str = "condition"):
    """Poll ``cond()`` until it returns a truthy value or ``timeout`` s pass (then fail)."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


@pytest.fixture
def profile():
    def load(name: str):
        return load_vehicle(ROOT / "vehicles" / f"{name}.toml")
    return load


class Feeder:
    """Sends messages to a pure vehicle through a real codec round trip (as a GCS would)."""

    def __init__(self, vehicle, sysid: int = GCS_SYSID):
        self.vehicle = vehicle
        self.gcs = Codec(sysid, 190)
        self.rx = Codec(vehicle.system_id, 1)
        self.sent: list = []

    def send(self, msg) -> list:
        for m in self.rx.decode(self.gcs.encode(msg)).messages:
            self.vehicle.handle(m)
        out = self.vehicle.drain()
        self.sent.extend(out)
        return out

    def drain(self) -> list:
        out = self.vehicle.drain()
        self.sent.extend(out)
        return out


@pytest.fixture
def feeder():
    return Feeder


class Client:
    """A pymavlink client on ``udpin:127.0.0.1:PORT`` with helpers that wait on deadlines."""

    def __init__(self, port: int):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}",
                                               source_system=GCS_SYSID, source_component=190)
        self.seen: list = []

    @property
    def mav(self):
        """The connection's MAVLink object, read each time: pymavlink replaces it when the
        first MAVLink 2 frame arrives (a copy taken before would still send MAVLink 1,
        without extension fields such as ``mission_type``)."""
        return self.conn.mav

    def recv(self, types, timeout: float = 5.0, cond=None):
        """The next message of ``types`` (satisfying ``cond``) within ``timeout`` s."""
        types = [types] if isinstance(types, str) else list(types)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {types} within {timeout:g} s")
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.2))
            if m is None:
                continue
            self.seen.append(m)
            if m.get_type() in types and (cond is None or cond(m)):
                return m

    def drain(self) -> int:
        """Read whatever has arrived, without waiting."""
        n = 0
        while (m := self.conn.recv_match(blocking=False)) is not None:
            self.seen.append(m)
            n += 1
        return n

    def command(self, command: int, *params, target: int = 1, timeout: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(target, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == command)

    def close(self):
        self.conn.close()


@pytest.fixture
def client():
    made = []

    def make(port: int) -> Client:
        c = Client(port)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


@pytest.fixture
def stub_thread():
    """``stub_thread(server)`` starts the server in a background loop; closed at teardown."""
    from sim_stub.server import StubThread

    threads = []

    def start(server, run=None):
        t = StubThread(server, run=run)
        t.start()
        threads.append(t)
        return t

    yield start
    for t in threads:
        t.close()
