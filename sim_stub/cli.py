"""Command line of the stub: ``python -m sim_stub`` (one vehicle) and ``gfmav stub`` (a mission).

``stub_main(argv)`` is ``python -m sim_stub``; ``run_mission_stubs(mission, ...)`` is what
``gfmav stub [MISSION]`` calls: one stub per agent of the mission, leaders and followers,
instance ``i`` = the agent's position in ``mission.agents``. Both print one line per
vehicle saying where it listens and run until interrupted (or ``duration_s``). Errors
(bad profile, port in use) are :class:`gfmav.errors.GfmavError`; ``stub_main`` prints them
as one line and returns 1.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from gfmav.errors import ConfigError, GfmavError
from gfmav.mavlink.geo import GeoPoint
from gfmav.mavlink.signing import load_key
from gfmav.vehicle import VehicleProfile, load_vehicle
from sim_stub.faults import LossyLink, RebootSchedule
from sim_stub.flavours import flavour_for
from sim_stub.ports import (
    ARDUPILOT_TCP_BASE,
    MAVLINK_GCS_PORT,
    PX4_GCS_LOCAL_BASE,
    ardupilot_sitl_tcp_port,
    px4_sitl_ports,
)
from sim_stub.server import EndpointInfo, StubServer
from sim_stub.signing import VehicleSigning, rules_for
from sim_stub.vehicle import DEFAULT_ORIGIN, StubVehicle

__all__ = ["stub_main", "run_mission_stubs", "mission_server", "add_vehicle", "build_parser"]


def add_vehicle(server: StubServer, profile: VehicleProfile, instance: int, *,
                origin: GeoPoint = DEFAULT_ORIGIN, x0=None, name: str | None = None,
                system_id: int | None = None, base_port: int | None = None,
                host: str = "127.0.0.1", bind: str = "127.0.0.1",
                boot_delay_s: float | None = None, telemetry_rate_hz: float = 10.0,
                physics_rate_hz: float = 100.0, link=None,
                mavlink_key: bytes | None = None, gcs_port: int | None = None,
                gcs_local_base: int = PX4_GCS_LOCAL_BASE, tcp_base_port: int | None = None,
                px4_shared_port: bool = False, local_offset: int | None = None) -> StubVehicle:
    """Create a vehicle at the flavour's port layout for ``instance`` and register it.

    ``link`` optionally wraps its endpoint (e.g. ``sim_stub.faults.LossyLink(...).wrap``);
    ``mavlink_key`` (32 bytes) makes it sign and demand signed messages from the start.
    The other ports of a SITL swarm (:mod:`sim_stub.ports`), off unless asked for: a PX4
    vehicle's GCS link on udp ``gcs_local_base + i`` streaming to ``gcs_port`` (PX4: 18570+i
    to 14550); an ArduPilot vehicle's SERIAL0 on tcp ``tcp_base_port + 10 i`` (5760+10 i);
    ``px4_shared_port``: a PX4 instance from 10 on streams to base+9 (14549), as PX4 SITL.
    ``local_offset`` moves the port the vehicle listens on relative to its stream port
    (default the flavour's: PX4 +40, ArduPilot +5).
    """
    if instance < 0:
        raise ConfigError(f"instance must be >= 0, got {instance}")
    flavour = flavour_for(profile.autopilot, profile.frame)
    layout = flavour.ports if base_port is None else replace(flavour.ports, base_port=base_port)
    if local_offset is not None:
        layout = replace(layout, local_offset=local_offset)
    remote, local = layout.remote_port(instance), layout.local_port(instance)
    px4_like = flavour.name in ("px4", "stub")
    if px4_shared_port and px4_like:
        remote = px4_sitl_ports(instance, offboard_base=layout.base_port).offboard_remote
    gcs = tcp = None
    if gcs_port is not None and px4_like:
        p = px4_sitl_ports(instance, gcs_local_base=gcs_local_base, gcs_remote=gcs_port)
        gcs = ((bind, p.gcs_local), (host, p.gcs_remote))
    if tcp_base_port is not None and flavour.name == "ardupilot":
        tcp = (bind, ardupilot_sitl_tcp_port(instance, tcp_base_port))
    if not (0 < remote < 65536 and 0 < local < 65536):
        raise ConfigError(f"instance {instance} with base port {layout.base_port} gives "
                          f"ports {remote}/{local} outside 1..65535")
    # MAVLink has 255 system ids; from instance 255 on they repeat (each vehicle has its own
    # port, which is how a client of a large fleet tells them apart)
    vehicle = StubVehicle(profile, system_id=instance % 255 + 1 if system_id is None else system_id,
                          origin=origin, x0=x0, flavour=flavour, boot_delay_s=boot_delay_s,
                          telemetry_rate_hz=telemetry_rate_hz, physics_rate_hz=physics_rate_hz,
                          name=name)
    server.add(vehicle, remote=(host, remote), local=(bind, local), link=link,
               signing=VehicleSigning(mavlink_key, rules_for(flavour.name)), gcs=gcs, tcp=tcp)
    return vehicle


LEAN_REPEATS_FROM_AGENTS = 20
"""A lockstep mission stub of more agents repeats only the samples waited for
(``StubServer(lean_repeats=True)``): its controllers are likely many in one process."""


def private_local_offset(profile: VehicleProfile, count: int, base_port: int | None) -> int | None:
    """Where a private layout (``base_port``) of ``count`` vehicles listens, relative to each
    stream port: after the whole block of stream ports when they do not fit below the
    flavour's first listening port (no vehicle streams into another's port); None: the
    flavour's own offset."""
    ports = flavour_for(profile.autopilot, profile.frame).ports
    if base_port is not None and ports.local_offset % ports.stride == 0 \
            and count * ports.stride > ports.local_offset:
        return count * ports.stride
    return None


def _origin(origin) -> GeoPoint:
    if isinstance(origin, GeoPoint):
        return origin
    if hasattr(origin, "lat_deg"):
        return GeoPoint(float(origin.lat_deg), float(origin.lon_deg),
                        float(getattr(origin, "alt_m", 0.0)))
    lat, lon, alt = origin
    return GeoPoint(float(lat), float(lon), float(alt))


def mission_server(mission, *, base_port: int | None = None, host: str = "127.0.0.1",
                   bind: str = "127.0.0.1", speedup: float = 1.0, lockstep: bool = False,
                   boot_delay_s: float | None = None, telemetry_rate_hz: float = 10.0,
                   physics_rate_hz: float = 100.0, clock=None,
                   mavlink_key: bytes | None = None, gcs_port: int | None = None,
                   gcs_local_base: int = PX4_GCS_LOCAL_BASE,
                   tcp_base_port: int | None = None, mavlink_loss: float = 0.0,
                   loss_seed: int = 1) -> StubServer:
    """A server with one stub per agent of ``mission`` (not started).

    ``mavlink_loss``: fault injection, every vehicle's link drops this fraction of the
    datagrams in each direction (:class:`sim_stub.faults.LossyLink`, seeded per vehicle).

    Each agent is placed at the mission origin plus the output ``C x0`` of its initial
    state; its system id is its instance + 1. With ``lockstep`` the clock waits for the
    controllers' stamped setpoints, one per tick of the mission's rate. ``gcs_port`` and
    ``tcp_base_port``: the SITL swarm's extra ports (:func:`add_vehicle`); every PX4 vehicle
    keeps its own stream port (agents bind one each), even from instance 10 on.
    """
    hold = 1.0 / float(mission.rate_hz) if lockstep and hasattr(mission, "rate_hz") else None
    server = StubServer(clock, speedup=speedup, lockstep=lockstep, hold_s=hold,
                        lean_repeats=len(mission.agents) > LEAN_REPEATS_FROM_AGENTS)
    origin = _origin(mission.origin)
    count = len(mission.agents)
    for index, agent in enumerate(mission.agents):
        instance = getattr(agent, "instance", index)
        add_vehicle(server, agent.vehicle, instance, origin=origin, x0=agent.x0,
                    local_offset=private_local_offset(agent.vehicle, count, base_port),
                    name=str(agent.id), base_port=base_port, host=host, bind=bind,
                    boot_delay_s=boot_delay_s, telemetry_rate_hz=telemetry_rate_hz,
                    physics_rate_hz=physics_rate_hz, mavlink_key=mavlink_key,
                    link=LossyLink(loss=mavlink_loss, seed=loss_seed + index).wrap
                    if mavlink_loss else None,
                    gcs_port=gcs_port, gcs_local_base=gcs_local_base,
                    tcp_base_port=tcp_base_port)
    _check_ports(server)
    return server


def _check_ports(server: StubServer) -> None:
    seen: dict[int, str] = {}
    for ep in server.endpoints:
        for port in (ep.remote[1], ep.local[1]):
            if port in seen and port != 0:
                raise ConfigError(f"vehicles {seen[port]!r} and {ep.vehicle.name!r} would share "
                                  f"udp port {port}; choose another base port")
            seen[port] = ep.vehicle.name


async def _watch_parent(server: StubServer, out: Callable[[str], None]) -> None:
    """Stop the server once the process that started it is gone (it was killed and could
    not stop its vehicles): no orphaned vehicles holding their ports."""
    parent = os.getppid()
    while os.getppid() == parent:
        await asyncio.sleep(0.5)
    out(f"the process that started the stubs ({parent}) is gone; stopping")
    server.stop()


async def _serve(server: StubServer, duration_s: float | None, out: Callable[[str], None],
                 exit_with_parent: bool = False) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):  # end cleanly, with the summary
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, server.stop)
    server.log = out
    infos: list[EndpointInfo] = await server.start()
    for info in infos:
        out(info.describe())
    watch = asyncio.create_task(_watch_parent(server, out)) if exit_with_parent else None
    try:
        await server.run(duration_s)
    finally:
        if watch is not None:
            watch.cancel()
        await server.close()


def _run(server: StubServer, duration_s: float | None, out: Callable[[str], None],
         exit_with_parent: bool = False) -> None:
    try:
        asyncio.run(_serve(server, duration_s, out, exit_with_parent))
    except KeyboardInterrupt:
        pass
    for v in server.vehicles:
        c = v.counters
        out(f"stub {v.name!r}: {c.rx_messages} messages in, {c.tx_messages} out, "
            f"{c.rx_bad_frames} bad frames, {c.setpoints} setpoints "
            f"({c.setpoints_clamped} clamped, {c.setpoints_rejected} refused), "
            f"{c.failsafes} failsafes"
            + (f", {c.lockstep_releases} lockstep releases" if server.hold_s else "")
            + (f", {c.rx_signing_rejected} dropped by signing" if c.rx_signing_rejected else ""))
    for f in server.fleets:
        total = max(1, f.fast_steps + f.slow_steps)
        out(f"fleet of {len(f.vehicles)} {f.vehicles[0].profile.name!r}: "
            f"{100.0 * f.fast_steps / total:.1f} % of vehicle-steps as array rows, "
            f"{f.batched_setpoints} setpoints taken in batches, {f.handovers} hand-overs")


def run_mission_stubs(mission, *, base_port: int | None = None, host: str = "127.0.0.1",
                      bind: str = "127.0.0.1", speedup: float = 1.0, lockstep: bool = False,
                      boot_delay_s: float | None = None, telemetry_rate_hz: float = 10.0,
                      duration_s: float | None = None,
                      out: Callable[[str], None] = lambda s: print(s, flush=True),
                      mavlink_key: bytes | None = None, gcs_port: int | None = None,
                      tcp_base_port: int | None = None, mavlink_loss: float = 0.0,
                      reboots=(), exit_with_parent: bool = False) -> None:
    """Run one stub per agent of ``mission`` until interrupted (``gfmav stub [MISSION]``);
    ``reboots``: ``(agent, t, down_s)`` power cycles (:class:`sim_stub.faults.RebootSchedule`).

    Raises
    ------
    GfmavError
        A profile the stub cannot fly, two vehicles on one port, or a port in use.
    """
    server = mission_server(mission, base_port=base_port, host=host, bind=bind,
                            speedup=speedup, lockstep=lockstep, boot_delay_s=boot_delay_s,
                            telemetry_rate_hz=telemetry_rate_hz, mavlink_key=mavlink_key,
                            gcs_port=gcs_port, tcp_base_port=tcp_base_port,
                            mavlink_loss=mavlink_loss)
    if mavlink_loss:
        out(f"fault injection: every vehicle drops {mavlink_loss:.0%} of its datagrams each way")
    if reboots:
        names = {ep.vehicle.name for ep in server.endpoints}
        for name, t, down in reboots:
            if name not in names:
                raise ConfigError(f"--reboot: mission {mission.name} has no agent {name!r}")
            out(f"fault injection: vehicle {name!r} power-cycled {t:g} s into its flight, "
                f"off for {down:g} s")
        server.reboots = RebootSchedule(reboots)
    if lockstep:
        out(f"lockstep: the clock waits for stamped setpoints every {server.hold_s:g} s "
            f"(at most {server.gate_timeout_s:g} s per controller)")
    _run(server, duration_s, out, exit_with_parent)


def _floats(text: str, n: int | None = None) -> list[float]:
    try:
        vals = [float(s) for s in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") \
            from None
    if n is not None and len(vals) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return vals


COUNT_SPACING_M = 3.0
"""``--count``: vehicle k starts this far east of vehicle k-1 (a stub choice: no two start on
top of each other)."""
MAX_COUNT = 1000


def fleet_states(profile: VehicleProfile, count: int, x0, system_id: int | None) -> list:
    """The initial states of ``--count`` vehicles: ``x0`` (default zeros) shifted by
    ``COUNT_SPACING_M`` east per vehicle (the output ``C x`` moves, the rest stays)."""
    if not 1 <= count <= MAX_COUNT:
        raise ConfigError(f"--count must be 1..{MAX_COUNT}, got {count}")
    if count > 1 and system_id is not None:
        raise ConfigError("--sysid names one vehicle: with --count the system ids are "
                          "instance + 1")
    n = profile.model.n
    base = np.zeros(n) if x0 is None else np.asarray(x0, float)
    if base.shape != (n,):
        raise ConfigError(f"--x0 must be {n} numbers for {profile.name}, got {len(base)}")
    if count == 1:
        return [None if x0 is None else base]
    shift = np.linalg.pinv(profile.model.C) @ np.array([0.0, COUNT_SPACING_M])
    return [base + k * shift for k in range(count)]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_stub",
        description="MAVLink stub vehicles of one profile: one, or --count N (see the sim_stub "
                    "module docstring).")
    p.add_argument("--profile", required=True, help="vehicle profile: a .toml path or a name")
    p.add_argument("--instance", type=int, default=0,
                   help="0-based instance: ports and system id (default 0)")
    p.add_argument("--count", type=int, default=1, metavar="N",
                   help=f"N vehicles of this profile in one process: instances INSTANCE to "
                        f"INSTANCE+N-1, each on its own ports, {COUNT_SPACING_M:g} m apart "
                        f"eastwards (default 1)")
    p.add_argument("--base-port", type=int, default=None,
                   help="first remote port (default 14540 for PX4/stub, 14550 for ArduPilot)")
    p.add_argument("--host", default="127.0.0.1", help="where the stream goes (default 127.0.0.1)")
    p.add_argument("--bind", default="127.0.0.1",
                   help="local address to listen on (default 127.0.0.1; 0.0.0.0 for a remote GCS)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default instance+1)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per real second")
    p.add_argument("--lockstep", action="store_true",
                   help="advance simulated time by fixed ticks, never skipping (slows down "
                        "instead when the machine is busy); with --control-hz, also wait for "
                        "the controller's stamped setpoints")
    p.add_argument("--control-hz", type=float, default=None, metavar="HZ",
                   help="with --lockstep: the controller's rate; a setpoint stamped with the "
                        "vehicle's time_boot_ms holds the clock for 1/HZ s")
    p.add_argument("--home", type=lambda s: _floats(s, 3), default=None, metavar="LAT,LON,ALT",
                   help="geodetic origin; the vehicle's home is this shifted by C x0")
    p.add_argument("--x0", type=_floats, default=None, metavar="X1,X2,...",
                   help="initial state in the origin's frame (default zeros)")
    p.add_argument("--boot-delay", type=float, default=None, metavar="S",
                   help="seconds before the vehicle is armable (default from the profile)")
    p.add_argument("--rate-hz", type=float, default=10.0,
                   help="position/attitude stream rate when streaming from start (default 10)")
    p.add_argument("--physics-hz", type=float, default=100.0,
                   help="physics step rate (default 100)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S real seconds (default: run until interrupted)")
    p.add_argument("--gcs-port", type=int, default=None, metavar="PORT",
                   help=f"PX4: the GCS link (udp {PX4_GCS_LOCAL_BASE}+instance) streams here "
                        f"(default {MAVLINK_GCS_PORT}, as PX4 SITL; with --base-port only when "
                        "given)")
    p.add_argument("--gcs-local-base", type=int, default=PX4_GCS_LOCAL_BASE, metavar="PORT",
                   help=f"PX4: the GCS link listens on PORT+instance (default "
                        f"{PX4_GCS_LOCAL_BASE})")
    p.add_argument("--no-gcs-link", action="store_true", help="PX4: no GCS link")
    p.add_argument("--tcp-base-port", type=int, default=None, metavar="PORT",
                   help=f"ArduPilot: serve MAVLink on tcp PORT+10*instance (default "
                        f"{ARDUPILOT_TCP_BASE}, SITL's SERIAL0; with --base-port only when given)")
    p.add_argument("--no-tcp", action="store_true", help="ArduPilot: no TCP port")
    p.add_argument("--mavlink-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key file (64 hex digits, mode 0600): sign every "
                        "message, drop unsigned ones (default: off until SETUP_SIGNING)")
    return p


def stub_main(argv: list[str] | None = None) -> int:
    """``python -m sim_stub``: exit code 0, or 1 with a one-line error."""
    args = build_parser().parse_args(argv)
    try:
        if not args.speedup > 0:
            raise ConfigError(f"--speedup must be > 0, got {args.speedup:g}")
        profile = load_vehicle(args.profile)
        key = None if args.mavlink_key is None else load_key(args.mavlink_key)
        origin = DEFAULT_ORIGIN if args.home is None else GeoPoint(*args.home)
        if args.control_hz is not None and not (args.lockstep and args.control_hz > 0):
            raise ConfigError(f"--control-hz needs --lockstep and must be > 0, "
                              f"got {args.control_hz:g}")
        server = StubServer(speedup=args.speedup, lockstep=args.lockstep,
                            hold_s=None if args.control_hz is None else 1.0 / args.control_hz,
                            fleet=args.count > 1)
        # The standard layout is a SITL swarm's, extra ports included; a private one
        # (--base-port, e.g. tests) gets only the ports it names.
        sitl = args.base_port is None
        gcs_port = args.gcs_port if args.gcs_port is not None or not sitl else MAVLINK_GCS_PORT
        tcp_base = (args.tcp_base_port if args.tcp_base_port is not None or not sitl
                    else ARDUPILOT_TCP_BASE)
        # a private layout of more vehicles than fit below the first listening port: the
        # listening ports follow the whole block of stream ports instead (no vehicle streams
        # into another's port)
        offset = private_local_offset(profile, args.count, args.base_port)
        for k, x0 in enumerate(fleet_states(profile, args.count, args.x0, args.sysid)):
            add_vehicle(server, profile, args.instance + k, origin=origin, x0=x0,
                        system_id=args.sysid, base_port=args.base_port, host=args.host,
                        bind=args.bind, boot_delay_s=args.boot_delay,
                        telemetry_rate_hz=args.rate_hz, physics_rate_hz=args.physics_hz,
                        mavlink_key=key, gcs_port=None if args.no_gcs_link else gcs_port,
                        gcs_local_base=args.gcs_local_base,
                        tcp_base_port=None if args.no_tcp else tcp_base, px4_shared_port=sitl,
                        local_offset=offset,
                        name=None if args.count == 1 else f"{profile.name}-{args.instance + k}")
        if key is not None:
            print("signing: MAVLink 2 messages are signed; unsigned ones are dropped", flush=True)
        # as gfmav stub and the agents do (one line when not permitted): a stub starved by
        # controllers at a raised priority would stall a lockstep clock, or skip steps
        from gfmav.runtime.priority import raise_priority
        raise_priority(lambda s: print(s, flush=True))
        _run(server, args.duration, lambda s: print(s, flush=True))
    except (GfmavError, ValueError) as e:
        print(f"sim_stub: error: {e}", file=sys.stderr)
        return 1
    return 0

