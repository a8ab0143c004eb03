"""Fault injection composed around an endpoint: loss, delay and duplication over real UDP."""

from __future__ import annotations

import time

import pytest

from sim_stub.cli import add_vehicle
from sim_stub.clock import ManualClock
from sim_stub.faults import LossyLink
from sim_stub.server import StubServer

from .conftest import free_ports, wait_for

pytestmark = pytest.mark.timeout(60)


def test_lost_and_duplicated_datagrams_are_exactly_what_the_link_reports(profile, client,
                                                                         stub_thread):
    base = free_ports(1, span=41)
    link = LossyLink(loss_out=0.3, loss_in=0.0, duplicate=0.2, seed=7)
    server = StubServer(ManualClock())
    add_vehicle(server, profile("multirotor_velocity"), 0, base_port=base, link=link.wrap,
                telemetry_rate_hz=5)
    stub = stub_thread(server)
    c = client(base)
    got = [0]
    for _ in range(20):
        stub.step(50)
        got[0] += c.drain()
    expected = link.stats.passed_out + link.stats.duplicated

    def all_in():
        got[0] += c.drain()
        return got[0] >= expected

    wait_for(all_in, what="every delivered datagram")
    assert link.stats.dropped_out > 0 and link.stats.duplicated > 0
    assert got[0] == expected


def test_delay_holds_replies_back_and_loss_in_silences_commands(profile, client, stub_thread):
    base = free_ports(1, span=41)
    link = LossyLink(delay_s=0.25, seed=1)
    server = StubServer()
    vehicle = add_vehicle(server, profile("multirotor_velocity"), 0, base_port=base,
                          link=link.wrap)
    stub_thread(server)
    c = client(base)
    c.recv("HEARTBEAT")
    t0 = time.monotonic()
    assert c.command(400, 1).result == 0
    assert time.monotonic() - t0 >= 0.45          # 0.25 s each way
    link.loss_in = 1.0
    c.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: link.stats.dropped_in >= 1, what="command dropped")
    assert vehicle.armed
