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
import signal
import sys
from collections.abc import Callable
from dataclasses import replace

from gfmav.errors import ConfigError, GfmavError
from gfmav.mavlink.geo import GeoPoint
from gfmav.vehicle import VehicleProfile, load_vehicle
from sim_stub.flavours import flavour_for
from sim_stub.server import EndpointInfo, StubServer
from sim_stub.vehicle import DEFAULT_ORIGIN, StubVehicle

__all__ = ["stub_main", "run_mission_stubs", "mission_server", "add_vehicle", "build_parser"]


def add_vehicle(server: StubServer, profile: VehicleProfile, instance: int, *,
                origin: GeoPoint = DEFAULT_ORIGIN, x0=None, name: str | None = None,
                system_id: int | None = None, base_port: int | None = None,
                host: str = "127.0.0.1", bind: str = "127.0.0.1",
                boot_delay_s: float | None = None, telemetry_rate_hz: float = 10.0,
                physics_rate_hz: float = 100.0, link=None) -> StubVehicle:
    """Create a vehicle at the flavour's port layout for ``instance`` and register it.

    ``link`` optionally wraps its endpoint (e.g. ``sim_stub.faults.LossyLink(...).wrap``).
    """
    if instance < 0:
        raise ConfigError(f"instance must be >= 0, got {instance}")
    flavour = flavour_for(profile.autopilot, profile.frame)
    layout = flavour.ports if base_port is None else replace(flavour.ports, base_port=base_port)
    remote, local = layout.remote_port(instance), layout.local_port(instance)
    if not (0 < remote < 65536 and 0 < local < 65536):
        raise ConfigError(f"instance {instance} with base port {layout.base_port} gives "
                          f"ports {remote}/{local} outside 1..65535")
    vehicle = StubVehicle(profile, system_id=instance + 1 if system_id is None else system_id,
                          origin=origin, x0=x0, flavour=flavour, boot_delay_s=boot_delay_s,
                          telemetry_rate_hz=telemetry_rate_hz, physics_rate_hz=physics_rate_hz,
                          name=name)
    server.add(vehicle, remote=(host, remote), local=(bind, local), link=link)
    return vehicle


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
                   physics_rate_hz: float = 100.0, clock=None) -> StubServer:
    """A server with one stub per agent of ``mission`` (not started).

    Each agent is placed at the mission origin plus the output ``C x0`` of its initial
    state; its system id is its instance + 1. With ``lockstep`` the clock waits for the
    controllers' stamped setpoints, one per tick of the mission's rate.
    """
    hold = 1.0 / float(mission.rate_hz) if lockstep and hasattr(mission, "rate_hz") else None
    server = StubServer(clock, speedup=speedup, lockstep=lockstep, hold_s=hold)
    origin = _origin(mission.origin)
    for index, agent in enumerate(mission.agents):
        instance = getattr(agent, "instance", index)
        add_vehicle(server, agent.vehicle, instance, origin=origin, x0=agent.x0,
                    name=str(agent.id), base_port=base_port, host=host, bind=bind,
                    boot_delay_s=boot_delay_s, telemetry_rate_hz=telemetry_rate_hz,
                    physics_rate_hz=physics_rate_hz)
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


async def _serve(server: StubServer, duration_s: float | None, out: Callable[[str], None]) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):  # end cleanly, with the summary
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, server.stop)
    server.log = out
    infos: list[EndpointInfo] = await server.start()
    for info in infos:
        out(info.describe())
    try:
        await server.run(duration_s)
    finally:
        await server.close()


def _run(server: StubServer, duration_s: float | None, out: Callable[[str], None]) -> None:
    try:
        asyncio.run(_serve(server, duration_s, out))
    except KeyboardInterrupt:
        pass
    for v in server.vehicles:
        c = v.counters
        out(f"stub {v.name!r}: {c.rx_messages} messages in, {c.tx_messages} out, "
            f"{c.rx_bad_frames} bad frames, {c.setpoints} setpoints "
            f"({c.setpoints_clamped} clamped, {c.setpoints_rejected} refused), "
            f"{c.failsafes} failsafes"
            + (f", {c.lockstep_releases} lockstep releases" if server.hold_s else ""))


def run_mission_stubs(mission, *, base_port: int | None = None, host: str = "127.0.0.1",
                      bind: str = "127.0.0.1", speedup: float = 1.0, lockstep: bool = False,
                      boot_delay_s: float | None = None, telemetry_rate_hz: float = 10.0,
                      duration_s: float | None = None,
                      out: Callable[[str], None] = lambda s: print(s, flush=True)) -> None:
    """Run one stub per agent of ``mission`` until interrupted (``gfmav stub [MISSION]``).

    Raises
    ------
    GfmavError
        A profile the stub cannot fly, two vehicles on one port, or a port in use.
    """
    server = mission_server(mission, base_port=base_port, host=host, bind=bind,
                            speedup=speedup, lockstep=lockstep, boot_delay_s=boot_delay_s,
                            telemetry_rate_hz=telemetry_rate_hz)
    if lockstep:
        out(f"lockstep: the clock waits for stamped setpoints every {server.hold_s:g} s "
            f"(at most {server.gate_timeout_s:g} s per controller)")
    _run(server, duration_s, out)


def _floats(text: str, n: int | None = None) -> list[float]:
    try:
        vals = [float(s) for s in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") \
            from None
    if n is not None and len(vals) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return vals


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_stub",
        description="One MAVLink stub vehicle (see the sim_stub module docstring).")
    p.add_argument("--profile", required=True, help="vehicle profile: a .toml path or a name")
    p.add_argument("--instance", type=int, default=0,
                   help="0-based instance: ports and system id (default 0)")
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
    return p


def stub_main(argv: list[str] | None = None) -> int:
    """``python -m sim_stub``: exit code 0, or 1 with a one-line error."""
    args = build_parser().parse_args(argv)
    try:
        if not args.speedup > 0:
            raise ConfigError(f"--speedup must be > 0, got {args.speedup:g}")
        profile = load_vehicle(args.profile)
        origin = DEFAULT_ORIGIN if args.home is None else GeoPoint(*args.home)
        if args.control_hz is not None and not (args.lockstep and args.control_hz > 0):
            raise ConfigError(f"--control-hz needs --lockstep and must be > 0, "
                              f"got {args.control_hz:g}")
        server = StubServer(speedup=args.speedup, lockstep=args.lockstep,
                            hold_s=None if args.control_hz is None else 1.0 / args.control_hz)
        add_vehicle(server, profile, args.instance, origin=origin, x0=args.x0,
                    system_id=args.sysid, base_port=args.base_port, host=args.host,
                    bind=args.bind, boot_delay_s=args.boot_delay,
                    telemetry_rate_hz=args.rate_hz, physics_rate_hz=args.physics_hz)
        _run(server, args.duration, lambda s: print(s, flush=True))
    except (GfmavError, ValueError) as e:
        print(f"sim_stub: error: {e}", file=sys.stderr)
        return 1
    return 0

