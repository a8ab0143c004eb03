"""Fault injection around a datagram endpoint: loss, delay, jitter, duplication.

Composition, not flags: :class:`LossyLink` wraps an ``asyncio.DatagramProtocol`` so that
the datagrams it receives, and the ones it sends through the transport it is given, pass
through the link first. The wrapped protocol and its transport are unchanged::

    link = LossyLink(loss=0.2, delay_s=0.05, seed=1)
    server.add(vehicle, remote=("127.0.0.1", port), link=link.wrap)

Delays are in real (loop) seconds. A seeded random generator makes the pattern of losses
reproducible for a given order of datagrams.
"""

from __future__ import annotations

import asyncio
import random
from dataclasses import dataclass

__all__ = ["LossyLink", "LinkStats"]


@dataclass
class LinkStats:
    """What the link did, per direction (``in`` = towards the wrapped protocol)."""

    passed_in: int = 0
    dropped_in: int = 0
    passed_out: int = 0
    dropped_out: int = 0
    duplicated: int = 0
    delayed: int = 0


class LossyLink:
    """A lossy, laggy link in both directions.

    Parameters
    ----------
    loss : float
        Probability that a datagram is dropped (each direction, independently).
    delay_s, jitter_s : float
        Each datagram is delivered after ``delay_s + U(0, jitter_s)`` seconds (reordering
        happens when the jitter exceeds the spacing of datagrams).
    duplicate : float
        Probability that a delivered datagram is delivered twice.
    seed : int
        Seed of the link's random generator.
    loss_in, loss_out : float, optional
        Per-direction loss, overriding ``loss``.
    """

    def __init__(self, loss: float = 0.0, delay_s: float = 0.0, jitter_s: float = 0.0,
                 duplicate: float = 0.0, seed: int = 0, loss_in: float | None = None,
                 loss_out: float | None = None):
        for name, p in (("loss", loss), ("duplicate", duplicate)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability, got {p!r}")
        if delay_s < 0 or jitter_s < 0:
            raise ValueError("delay_s and jitter_s must be >= 0")
        self.loss_in = loss if loss_in is None else loss_in
        self.loss_out = loss if loss_out is None else loss_out
        self.delay_s = delay_s
        self.jitter_s = jitter_s
        self.duplicate = duplicate
        self.rng = random.Random(seed)
        self.stats = LinkStats()

    def wrap(self, protocol: asyncio.DatagramProtocol) -> asyncio.DatagramProtocol:
        """A protocol that passes ``protocol``'s traffic through this link."""
        return _FaultyProtocol(protocol, self)

    def _deliver(self, fn, loss: float, *args) -> bool:
        if self.rng.random() < loss:
            return False
        copies = 2 if self.duplicate and self.rng.random() < self.duplicate else 1
        self.stats.duplicated += copies - 1
        for _ in range(copies):
            delay = self.delay_s + (self.rng.random() * self.jitter_s if self.jitter_s else 0.0)
            if delay > 0:
                self.stats.delayed += 1
                asyncio.get_running_loop().call_later(delay, fn, *args)
            else:
                fn(*args)
        return True

    def incoming(self, protocol, data: bytes, addr) -> None:
        if self._deliver(protocol.datagram_received, self.loss_in, data, addr):
            self.stats.passed_in += 1
        else:
            self.stats.dropped_in += 1

    def outgoing(self, transport, data: bytes, addr) -> None:
        if self._deliver(_send_if_open(transport), self.loss_out, data, addr):
            self.stats.passed_out += 1
        else:
            self.stats.dropped_out += 1


def _send_if_open(transport):
    def send(data, addr):
        if not transport.is_closing():
            transport.sendto(data, addr)
    return send


class _FaultyTransport:
    """A datagram transport whose ``sendto`` goes through a link; the rest is delegated."""

    def __init__(self, transport, link: LossyLink):
        self._transport = transport
        self._link = link

    def sendto(self, data, addr=None) -> None:
        self._link.outgoing(self._transport, data, addr)

    def __getattr__(self, name):
        return getattr(self._transport, name)


class _FaultyProtocol(asyncio.DatagramProtocol):
    def __init__(self, inner: asyncio.DatagramProtocol, link: LossyLink):
        self.inner = inner
        self.link = link

    def connection_made(self, transport) -> None:
        self.inner.connection_made(_FaultyTransport(transport, self.link))

    def datagram_received(self, data, addr) -> None:
        self.link.incoming(self.inner, data, addr)

    def error_received(self, exc) -> None:
        self.inner.error_received(exc)

    def connection_lost(self, exc) -> None:
        self.inner.connection_lost(exc)


class RebootSchedule:
    """Power-cycles named vehicles of a server (``gfmav stub --reboot NAME@T:DOWN``): vehicle
    NAME is rebooted (:meth:`sim_stub.server.StubServer.reboot`, silent for DOWN real
    seconds) once it has flown T simulated seconds under its controller, counted from when
    it first entered its external mode armed (the mission's start, seen from the vehicle)."""

    def __init__(self, reboots):
        self.pending = [(str(n), float(t), float(d)) for n, t, d in reboots]
        self._engaged: dict[str, float] = {}

    def check(self, server) -> None:
        """Called every tick of the server's loop."""
        if not self.pending:
            return
        from sim_stub.modes import Behaviour
        for ep in server.endpoints:
            v = ep.vehicle
            name = v.name
            if ep.down_until is not None or all(n != name for n, _, _ in self.pending):
                continue
            if name not in self._engaged and v.armed and v.behaviour is Behaviour.EXTERNAL:
                self._engaged[name] = v.t + ep.boot_t
            t0 = self._engaged.get(name)
            if t0 is None:
                continue
            now = v.t + ep.boot_t
            for item in list(self.pending):
                if item[0] == name and now - t0 >= item[1]:
                    self.pending.remove(item)
                    server.reboot(ep, item[2])
                    break
