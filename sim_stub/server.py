"""UDP endpoints for stub vehicles: many vehicles on one asyncio loop.

Each vehicle gets its own UDP socket (bound to its *local* address) and a
:class:`gfmav.mavlink.codec.Codec`; nothing here is a pymavlink connection. Every message
the vehicle emits goes to its *remote* address (where a client listens, e.g.
``udpin:0.0.0.0:14540``) and to every address that sent it something in the last
:data:`PEER_TTL_S` seconds, so commands are answered where they came from (as PX4 does).

Time comes from a :class:`sim_stub.clock.Clock`. :meth:`StubServer.run` drives the
vehicles from a real-time clock (``speedup`` times faster), catching up missed physics
steps up to one simulated second, or in ``lockstep`` advancing exactly one tick of
simulated time per tick, so that a slow machine slows simulated time down instead of
skipping it. Without :meth:`run`, :meth:`StubServer.step` advances a
:class:`~sim_stub.clock.ManualClock` by whole physics steps (tests, deterministic runs).

With a :class:`sim_stub.signing.VehicleSigning` (``--mavlink-key``, or a key set by
SETUP_SIGNING) an endpoint signs what it sends and drops unsigned, badly signed and replayed
frames before the vehicle sees them (``Counters.rx_signing_rejected``).

Besides its UDP port a vehicle may serve the other ports of a SITL swarm
(:mod:`sim_stub.ports`): PX4's GCS link (a second UDP port that streams to 14550) and
ArduPilot's SERIAL0 on TCP (``tcp:127.0.0.1:5760+10 i``). Each is one more link of the same
vehicle: what it receives goes to the vehicle, what the vehicle sends goes out on every link.

:class:`StubThread` runs a server on a loop in a background thread for synchronous callers.

The links themselves (:class:`VehicleEndpoint`, the GCS link, the TCP port, the time-stamping
UDP transport) are in :mod:`sim_stub.endpoints`, :class:`StubThread` in
:mod:`sim_stub.stub_thread`; this module holds :class:`StubServer` (the clock that drives
the vehicles, lockstep included) and is where the names of all three are imported from. It
may import :mod:`gfmav.errors`, :mod:`sim_stub.endpoints`, :mod:`sim_stub.stub_thread`,
:mod:`sim_stub.fleet`, :mod:`sim_stub.clock`, :mod:`sim_stub.signing` and
:mod:`sim_stub.vehicle`.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
from collections.abc import Callable

from gfmav.errors import ConfigError, LinkError
from sim_stub.clock import Clock, ManualClock, RealTimeClock
from sim_stub.endpoints import PEER_TTL_S, EndpointInfo, VehicleEndpoint, _GcsLink, _TcpServer, _TimestampedUDP
from sim_stub.fleet import Fleet
from sim_stub.signing import VehicleSigning
from sim_stub.stub_thread import StubThread
from sim_stub.vehicle import StubVehicle

__all__ = ["VehicleEndpoint", "StubServer", "StubThread", "PEER_TTL_S", "EndpointInfo",
           "GATE_TIMEOUT_S"]


REPEAT_S = 0.02
"""Lockstep: while a gate waits this long (real s) without a setpoint it waits for, or twice
the controllers' usual answer time if longer, each vehicle waited for repeats its latest
position sample."""
ALIVE_REPEAT_S = 0.05
"""Lockstep: while a gate waits, every other vehicle repeats its latest position sample this
often (real s): ten times within a controller's staleness limit (0.5 s), so that a lossy
link (20 %) does not make it take its vehicle for lost."""
LEAN_ALIVE_S = 0.2
"""Lockstep with many controllers (``lean_repeats``): while a gate waits, a vehicle not waited
for repeats its latest position sample once it has sent no new one for this long (real s),
then every :data:`ALIVE_REPEAT_S` until it does: six times within a controller's staleness
limit (0.5 s) while the clock stands still, and not at all while steps take less. Each step
sends every vehicle a new sample; repeating after 0.1 s, steps of 130-150 ms (a 100-agent
host on a slow day) made every vehicle repeat once a step, 1.6-1.9 samples per agent-tick
for that host to read instead of 1.0, and the host slower still."""

GATE_TIMEOUT_S = 5.0
"""Lockstep: a controller that sends no newer stamp for this long (real s) is released. Longer
than a host stall the simulation absorbs (an agent's process stopped for 3 s: the whole
simulated world waits for it, as it waits for a slow tick), short enough that a dead
controller costs seconds; a lost setpoint is repeated within :data:`REPEAT_S` by its
controller and never comes near it."""

CATCH_UP_S = 0.05
"""A lockstep clock late by up to this catches up (a timer that woke late); beyond, it
slows down instead: after a stall the vehicles do not run a burst of steps."""


class StubServer:
    """Stub vehicles sharing one asyncio loop and one clock.

    Parameters
    ----------
    clock : Clock, optional
        Default: a :class:`RealTimeClock` with ``speedup``, or a :class:`ManualClock`
        with ``lockstep``.
    speedup : float
        Simulated seconds per real second in :meth:`run`.
    lockstep : bool
        :meth:`run` advances simulated time by exactly one tick per tick (never skips).
    hold_s : float, optional
        With ``lockstep``: the controllers' period. A vehicle whose controller stamps its
        setpoints holds the clock at its latest stamp plus ``hold_s`` until the next one
        arrives (:meth:`StubVehicle.gate_t`), or for ``gate_timeout_s`` real seconds, after
        which it is released (and counted) until it sends a newer stamp.
    """

    def __init__(self, clock: Clock | None = None, *, speedup: float = 1.0, lockstep: bool = False,
                 tick_s: float = 0.01, hold_s: float | None = None,
                 gate_timeout_s: float = GATE_TIMEOUT_S, fleet: bool = False,
                 lean_repeats: bool = False):
        if clock is None:
            clock = ManualClock() if lockstep else RealTimeClock(speedup)
        if hold_s is not None and not (lockstep and hold_s > 0 and isinstance(clock, ManualClock)):
            raise ValueError(f"hold_s needs lockstep (a ManualClock) and must be > 0, got {hold_s!r}")
        self.clock = clock
        self.speedup = float(speedup)
        self.lockstep = lockstep
        self.tick_s = float(tick_s)
        """Real seconds between two ticks of :meth:`run`."""
        self.hold_s = hold_s
        self.gate_timeout_s = float(gate_timeout_s)
        self.gate_waits = 0
        """Ticks :meth:`run` waited for a controller's setpoint (lockstep)."""
        self._answer_s = 0.0
        """Smoothed real time the controllers take to answer a lockstep step."""
        self._arrived: asyncio.Event | None = None
        self._t_ns = 0
        self.log: Callable[[str], None] | None = None
        """Where lockstep releases are reported (one line each)."""
        self.endpoints: list[VehicleEndpoint] = []
        self.use_fleets = fleet
        self.lean_repeats = lean_repeats
        """Lockstep: while a gate waits, repeat the samples of the vehicles waited for after
        twice the controllers' usual answer time (at least REPEAT_S) without a setpoint, and
        the others' once they have sent no new one for LEAN_ALIVE_S
        (:meth:`_wait_gates_lean`), instead of every
        vehicle's every REPEAT_S: for the controllers of many vehicles in one process."""
        self.fleets: list[Fleet] = []
        """With ``fleet``: the vehicles of each profile stepped as arrays (:mod:`sim_stub.fleet`),
        formed by :meth:`start`."""
        self._wrappers: dict[int, Callable] = {}
        self.overruns = 0
        """Times :meth:`run` gave up simulated time it could not catch up with."""
        self.reboots = None
        """A :class:`sim_stub.faults.RebootSchedule` checked every tick (fault injection)."""
        self._running = False

    def add(self, vehicle: StubVehicle, remote: tuple[str, int],
            local: tuple[str, int] = ("127.0.0.1", 0),
            link: Callable[[asyncio.DatagramProtocol], asyncio.DatagramProtocol] | None = None,
            signing: VehicleSigning | None = None,
            gcs: tuple[tuple[str, int], tuple[str, int]] | None = None,
            tcp: tuple[str, int] | None = None) -> VehicleEndpoint:
        """Register a vehicle; ``link`` wraps its protocol (e.g. a
        :class:`sim_stub.faults.LossyLink`); ``signing`` holds its MAVLink 2 key (default:
        none until a SETUP_SIGNING); ``gcs`` = ``(local, remote)`` adds a GCS link on a
        second UDP port (PX4), ``tcp`` = ``(host, port)`` a TCP port (ArduPilot SERIAL0)."""
        ep = VehicleEndpoint(vehicle, remote, local, signing)
        if gcs is not None:
            ep.links.append(_GcsLink(ep, (gcs[0][0], int(gcs[0][1])),
                                     (gcs[1][0], int(gcs[1][1]))))
        if tcp is not None:
            ep.links.append(_TcpServer(ep, (tcp[0], int(tcp[1]))))
        ep.clock = self.clock
        ep.server = self
        if self.hold_s is not None:
            if abs(self.hold_s / vehicle.dt - round(self.hold_s / vehicle.dt)) > 1e-6:
                raise ConfigError(f"{vehicle.name}: the lockstep hold {self.hold_s:g} s is not a "
                                  f"whole number of physics steps ({vehicle.dt:g} s)")
            vehicle.lockstep_hold_s = self.hold_s
        self.endpoints.append(ep)
        if link is not None:
            self._wrappers[id(ep)] = link
        return ep

    @property
    def vehicles(self) -> list[StubVehicle]:
        """The vehicles, their state current (a fleet writes its rows back first)."""
        for fleet in self.fleets:
            fleet.sync_all()
        return [ep.vehicle for ep in self.endpoints]

    def _form_fleets(self) -> None:
        """Group the endpoints by profile, physics rate and autopilot into fleets; a vehicle
        behind a fault-injecting link stays on its own."""
        groups: dict[tuple, list[VehicleEndpoint]] = {}
        for ep in self.endpoints:
            if ep.fleet is not None or id(ep) in self._wrappers:
                continue
            v = ep.vehicle
            groups.setdefault((id(v.profile), v.dt, type(v.flavour), v.steps), []).append(ep)
        loop = asyncio.get_running_loop()
        for eps in groups.values():
            fleet = Fleet(eps)
            fleet.bind(loop)
            self.fleets.append(fleet)

    async def start(self) -> list[EndpointInfo]:
        """Bind every endpoint; :class:`LinkError` (one line) when an address is taken."""
        loop = asyncio.get_running_loop()
        for ep in self.endpoints:
            if ep.transport is not None:
                continue
            try:
                # once, so that sendto never resolves a name and peers compare by address
                ep.remote = (socket.gethostbyname(ep.remote[0]), ep.remote[1])
            except OSError as e:
                await self.close()
                raise LinkError(f"cannot resolve stream host {ep.remote[0]!r} for "
                                f"{ep.vehicle.name!r}: {e.strerror or e}") from None
            wrap = self._wrappers.get(id(ep))
            factory = (lambda ep=ep, wrap=wrap: wrap(ep)) if wrap else (lambda ep=ep: ep)
            try:
                _TimestampedUDP.open(loop, factory(), ep.local)
            except OSError as e:
                await self.close()
                host, port = ep.local
                raise LinkError(f"cannot listen on udp {host}:{port} for "
                                f"{ep.vehicle.name!r}: {e.strerror or e}") from None
            for link in ep.links:
                try:
                    await link.open(loop)
                except OSError as e:
                    await self.close()
                    kind = "tcp" if isinstance(link, _TcpServer) else "udp (GCS link)"
                    host, port = link.local
                    raise LinkError(f"cannot listen on {kind} {host}:{port} for "
                                    f"{ep.vehicle.name!r}: {e.strerror or e}") from None
        if self.use_fleets:
            self._form_fleets()
            if isinstance(self.clock, RealTimeClock) and self._sim_t() == 0.0:
                # simulated time starts now, not when the server object was made: setting
                # up a thousand vehicles takes seconds the fleet would otherwise run at once
                self.clock.slip(self.clock.now())
        self.advance_to(self.clock.now())
        return [ep.info() for ep in self.endpoints]

    def advance_to(self, t: float) -> None:
        """Run every vehicle up to simulated time ``t`` and send what fell due."""
        for fleet in self.fleets:
            fleet.advance_to(t)
        for ep in self.endpoints:
            if ep.fleet is None:
                if ep.down_until is not None:
                    if time.monotonic() < ep.down_until:
                        continue
                    self._boot(ep, t)
                ep.vehicle.advance_to(t - ep.boot_t)
                ep.flush()

    def step(self, n: int = 1) -> float:
        """Lockstep: advance a :class:`ManualClock` by ``n`` physics steps; the new time."""
        if not isinstance(self.clock, ManualClock):
            raise TypeError("step() needs a ManualClock (StubServer(lockstep=True))")
        dt = self.endpoints[0].vehicle.dt if self.endpoints else 0.01
        t = self.clock.advance(n * dt)
        self.advance_to(t)
        return t

    def reboot(self, ep: VehicleEndpoint, down_s: float) -> None:
        """Power-cycle one vehicle (a fault to survive): for ``down_s`` real seconds it sends
        nothing and hears nothing, then it boots as it was made (:meth:`StubVehicle.rebooted`:
        on the ground at home, disarmed, booting for its boot delay), on the same ports, with
        fresh MAVLink sequence numbers. Its clock starts from 0, as a restarted autopilot's
        own clock does; in lockstep it reads the simulation's time, as a SITL instance
        restarted under a lockstep simulator takes its time from the simulator. A vehicle of
        a fleet leaves the fleet for good."""
        if not down_s >= 0:
            raise ValueError(f"down_s must be >= 0, got {down_s!r}")
        if ep.fleet is not None:
            ep.fleet.detach(ep.fleet_index)
        ep.down_until = time.monotonic() + float(down_s)
        ep.last_position = ep.last_position_t = None
        if self.log is not None:
            self.log(f"{ep.vehicle.name!r} powered off for {down_s:g} s")

    def _boot(self, ep: VehicleEndpoint, t: float) -> None:
        old = ep.vehicle
        v = old.rebooted()
        v.lockstep_hold_s = old.lockstep_hold_s
        v.counters.physics_steps = 0
        if self.lockstep:
            # the simulation's clock goes on: the vehicle boots at its time
            v.start_at(t - ep.boot_t)
        else:
            ep.boot_t = t
        ep.vehicle = v
        ep.down_until = None
        ep.reboots += 1
        ep.codec.mav.seq = 0
        for link in ep.links:
            for codec in [getattr(link, "codec", None)] + [c.codec for c in
                                                           getattr(link, "connections", [])]:
                if codec is not None:
                    codec.mav.seq = 0
        if self.log is not None:
            self.log(f"{v.name!r} booted again (reboot {ep.reboots}), "
                     + ("at the simulation's time" if self.lockstep else "its clock from 0"))

    def _sim_t(self) -> float:
        """Simulated time the first vehicle has reached."""
        if not self.endpoints:
            return self.clock.now()
        ep = self.endpoints[0]
        return ep.fleet.steps * ep.fleet.dt if ep.fleet is not None else ep.vehicle.t + ep.boot_t

    def arrived(self) -> None:
        """A datagram was handled: a lockstep wait may be over."""
        if self._arrived is not None:
            self._arrived.set()

    def _gate_ns(self) -> int | None:
        """The earliest gate of any vehicle (lockstep), in integer nanoseconds; None: none."""
        g = min((ep.gate_t() for ep in self.endpoints), default=math.inf)
        return None if g == math.inf else round(g * 1e9)

    def _blocking(self, now_ns: int) -> list[VehicleEndpoint]:
        """Endpoints whose vehicle may not run past ``now_ns`` yet (lockstep)."""
        return [ep for ep in self.endpoints if (g := ep.gate_t()) != math.inf
                and round(g * 1e9) <= now_ns]

    async def _wait_gates(self, now_ns: int) -> None:
        """Lockstep: wait until every vehicle may run past ``now_ns``; a controller silent for
        ``gate_timeout_s`` is released (its vehicle flies on what it last received)."""
        if self.lean_repeats:
            # the controllers of a large mission (a host of many agents) answer a step over
            # tens of milliseconds: repeat only what is waited for
            return await self._wait_gates_lean(now_ns)
        loop = asyncio.get_running_loop()
        since = loop.time()
        repeat_at = since + REPEAT_S
        while self._running and (blocked := self._blocking(now_ns)):
            for ep in blocked:  # a vehicle can join the wait (a stamp that came late)
                ep.sample_at_gate()
            left = self.gate_timeout_s - (loop.time() - since)
            if left <= 0:
                self._release(blocked, now_ns)
                return
            if loop.time() >= repeat_at:
                # still waiting: the controller may be waiting for a sample that was lost;
                # every other vehicle's controller sees its vehicle alive (a frozen clock
                # sends no telemetry) instead of taking it for lost
                for ep in self.endpoints:
                    ep.repeat_position()
                repeat_at = loop.time() + REPEAT_S
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(),
                                       max(0.0, min(left, repeat_at - loop.time())))
            except TimeoutError:
                pass

    def _release(self, blocked: list[VehicleEndpoint], now_ns: int) -> None:
        """Give up waiting for the controllers of ``blocked``: their vehicles fly on what they
        last received (a fleet row's stamps are written to its vehicle first)."""
        for ep in blocked:
            if ep.fleet is not None and ep.fleet.fast[ep.fleet_index]:
                ep.fleet.sync(ep.fleet_index)
            ep.vehicle.release_gate()
            ep.vehicle.counters.lockstep_releases += 1
            if self.log is not None:
                self.log(f"lockstep: no setpoint from {ep.vehicle.name!r}'s controller "
                         f"for {self.gate_timeout_s:g} s at t = {now_ns * 1e-9:.2f} s; "
                         f"its clock runs on without it")

    async def _wait_gates_lean(self, now_ns: int) -> None:
        """Lockstep: wait until every vehicle may run past ``now_ns``; a controller silent for
        ``gate_timeout_s`` is released (its vehicle flies on what it last received)."""
        loop = asyncio.get_running_loop()
        since = loop.time()
        # a host of many agents answers a step over tens of milliseconds, in bursts: repeat
        # only after twice the usual answer time without a setpoint (a repeat sooner would
        # only add to what that host has to read)
        repeat_s = max(REPEAT_S, 2.0 * self._answer_s)
        repeat_at = since + repeat_s
        alive_at = since + ALIVE_REPEAT_S
        waiting_for = math.inf
        repeated = False
        blocked = self._blocking(now_ns)
        # a gate only moves on (a newer stamp) or opens (released, disarmed): only the
        # vehicles still waited for need looking at again
        while self._running and (blocked := [ep for ep in blocked if (g := ep.gate_t()) != math.inf
                                             and round(g * 1e9) <= now_ns]):
            if waiting_for == math.inf:
                for ep in blocked:
                    ep.sample_at_gate()
            elif len(blocked) < waiting_for:
                repeat_at = loop.time() + repeat_s
            waiting_for = len(blocked)
            left = self.gate_timeout_s - (loop.time() - since)
            if left <= 0:
                self._release(blocked, now_ns)
                return
            now = loop.time()
            if now >= repeat_at:
                # no setpoint for a while: a waited-for controller may be waiting for a
                # sample that was lost
                for ep in blocked:
                    ep.repeat_position()
                repeat_at = now + repeat_s
                repeated = True
            if now >= alive_at:
                # every other vehicle's controller sees its vehicle alive (a frozen clock
                # sends no telemetry) instead of taking it for lost
                waited = {id(ep) for ep in blocked}
                for ep in self.endpoints:
                    if id(ep) not in waited and now - ep.last_new_position_sent >= LEAN_ALIVE_S \
                            and now - ep.last_position_sent >= ALIVE_REPEAT_S - 1e-3:
                        ep.repeat_position()
                alive_at = now + ALIVE_REPEAT_S
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(),
                                       max(0.0, min(left, repeat_at - now, alive_at - now)))
            except TimeoutError:
                pass
        # the step's answer time, smoothed over about ten steps; only of steps answered
        # without a repeat (a lost datagram's wait says nothing about the controllers)
        if not repeated:
            self._answer_s += 0.1 * (min(loop.time() - since, 1.0) - self._answer_s)

    async def run(self, duration_s: float | None = None) -> None:
        """Drive the vehicles from the clock until cancelled (or ``duration_s`` real seconds)."""
        loop = asyncio.get_running_loop()
        start = loop.time()
        deadline = start
        self._running = True
        self._arrived = asyncio.Event()
        dt = self.endpoints[0].vehicle.dt if self.endpoints else 0.01
        # lockstep time in integer nanoseconds: no drift over hours of 10 ms ticks
        step_ns = round(self.tick_s * self.speedup * 1e9)
        self._t_ns = round(self.clock.now() * 1e9)
        try:
            while self._running:
                if duration_s is not None and loop.time() - start >= duration_s:
                    break
                if self.lockstep:
                    if isinstance(self.clock, ManualClock):
                        await self._lockstep_tick(step_ns)
                else:
                    behind = self.clock.now() - self._sim_t()
                    if behind > 1.0 and isinstance(self.clock, RealTimeClock):
                        self.clock.slip(behind - dt)
                        self.overruns += 1
                self.advance_to(self.clock.now())
                if self.reboots is not None:
                    self.reboots.check(self)
                deadline += self.tick_s
                now = loop.time()
                if deadline < now - CATCH_UP_S:
                    deadline = now  # a long stall (or wait): slow down rather than rush
                await asyncio.sleep(max(deadline - now, 0.0))
        finally:
            self._running = False

    async def _lockstep_tick(self, step_ns: int) -> None:
        """Advance the ManualClock by one tick, or up to the earliest controller gate (with
        ``hold_s``), waiting at a gate until its setpoint comes."""
        target = self._t_ns + step_ns
        if self.hold_s is not None:
            gate = self._gate_ns()
            if gate is not None and gate <= self._t_ns:
                self.gate_waits += 1
                await self._wait_gates(self._t_ns)
                gate = self._gate_ns()
            if gate is not None and self._t_ns < gate < target:
                target = gate  # a tick longer than the hold (--speedup): stop at the gate
        self._t_ns = target
        self.clock.advance_to(target * 1e-9)

    def stop(self) -> None:
        """End :meth:`run` (on the server's loop; from another thread, through
        ``loop.call_soon_threadsafe``): a lockstep wait at a gate ends at once."""
        self._running = False
        self.arrived()

    async def close(self) -> None:
        self._running = False
        for fleet in self.fleets:
            fleet.close()
        for ep in self.endpoints:
            if ep.transport is not None:
                ep.transport.close()
            for link in ep.links:
                link.close()
        await asyncio.sleep(0)
