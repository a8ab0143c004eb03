"""``free_port``: a listening port outside the kernel's range for outgoing connections, so
that no connection made meanwhile takes it as its source port."""

from __future__ import annotations

import socket

from gfmav.runtime.supervisor import _ephemeral_low, free_port


def test_free_ports_are_below_the_range_outgoing_connections_take_and_can_be_bound():
    low = _ephemeral_low()
    with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
        assert low == int(f.read().split()[0])
    ports = [free_port() for _ in range(200)]
    assert all(20000 <= p < low for p in ports), [p for p in ports if not 20000 <= p < low]
    assert len(set(ports)) > 150  # spread, not one port handed out again and again
    with socket.socket() as s:
        s.bind(("127.0.0.1", ports[-1]))
        s.listen()
