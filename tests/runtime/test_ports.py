"""``free_port``: a listening port outside the kernel's range for outgoing connections, so
that no connection made meanwhile takes it as its source port."""

from __future__ import annotations

import socket

import pytest

from gfmav.errors import ConfigError
from gfmav.runtime.supervisor import _HANDED_OUT, _ephemeral_low, free_port


def test_free_ports_are_below_the_range_outgoing_connections_take_and_can_be_bound(monkeypatch):
    monkeypatch.delenv("GFMAV_TCP_PORTS", raising=False)
    low = _ephemeral_low()
    with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
        assert low == int(f.read().split()[0])
    ports = [free_port() for _ in range(200)]
    assert all(20000 <= p < low for p in ports), [p for p in ports if not 20000 <= p < low]
    assert len(set(ports)) > 150  # spread, not one port handed out again and again
    with socket.socket() as s:
        s.bind(("127.0.0.1", ports[-1]))
        s.listen()


def test_a_port_is_never_handed_out_twice_and_a_range_of_ones_own_is_kept(monkeypatch):
    """Two agents of one run given the same port: the second cannot listen. Jobs sharing a
    machine (the suite's two workers) draw from ranges of their own."""
    monkeypatch.setenv("GFMAV_TCP_PORTS", "24000-24299")
    ports = [free_port() for _ in range(150)]
    assert len(set(ports)) == 150 and all(24000 <= p <= 24299 for p in ports)
    assert all(p in _HANDED_OUT for p in ports)
    for bad in ("24000", "9-20", "30000-20000", "20000-70000"):
        monkeypatch.setenv("GFMAV_TCP_PORTS", bad)
        with pytest.raises(ConfigError, match="GFMAV_TCP_PORTS"):
            free_port()
