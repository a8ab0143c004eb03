"""The launch plan of ``gfmav sitl``: one :class:`SitlInstance` per ArduPilot or PX4
multirotor agent of a mission (:func:`plan_fleet`), with its instance, system id, home,
SERIAL0 port and folder, the ports it must find free, and the command line and environment
its kind of SITL starts with. Nothing is started here.

Imports :mod:`gfmav.mavlink.geo`, :mod:`gfmav.errors`, :mod:`gfmav.sitl_host`, and (deferred)
:mod:`gfmav.runtime.agent` and :mod:`gfmav.runtime.link` for an agent's default port.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from gfmav.errors import ConfigError
from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane
from gfmav.sitl_host import PX4_MAX_INSTANCE, instance_ports, px4_ports

SITL_AUTOPILOTS = ("ardupilot", "px4")
"""Profiles' autopilots ``gfmav sitl`` has a SITL for."""


@dataclass(frozen=True)
class SitlInstance:
    """The launch plan of one SITL instance: ArduCopter (``autopilot="ardupilot"``) or PX4
    with its SIH physics (``"px4"``)."""

    agent_id: str
    instance: int
    """ArduCopter's ``-I`` (moves its fixed ports by 10 per instance) or PX4's ``-i``
    (moves its ports by 1, 0..9, and names its host-wide ``/tmp/px4_lock-I``)."""
    system_id: int
    """``--sysid`` (MAV_SYSID); PX4 sets ``MAV_SYS_ID = I + 1`` itself (``rcS``)."""
    home: GeoPoint
    """Where it boots: ``--home LAT,LON,ALT,HEADING``, PX4's ``PX4_HOME_*``."""
    serial0_port: int
    """UDP port on ``host`` the vehicle sends its telemetry to, which the agent binds:
    ArduCopter's SERIAL0 (``--serial0 udpclient:HOST:PORT``), PX4's API link 14540+I."""
    workdir: Path
    """Its own folder (ArduCopter: ``eeprom.bin``, logs; PX4: ``parameters.bson``, ``eeprom/``;
    ``sitl.log``)."""
    host: str = "127.0.0.1"
    heading_deg: float = 0.0
    autopilot: str = "ardupilot"

    @property
    def kind(self) -> str:
        return "PX4" if self.autopilot == "px4" else "ArduCopter"

    @property
    def url(self) -> str:
        """The pymavlink connection string a controller binds to talk to this vehicle."""
        return f"udpin:{self.host}:{self.serial0_port}"

    @property
    def log_path(self) -> Path:
        return self.workdir / "sitl.log"

    def ports(self) -> list[tuple[str, int]]:
        """Every ``(protocol, port)`` that must be free before it starts, SERIAL0's first."""
        own = px4_ports(self.instance) if self.autopilot == "px4" else instance_ports(self.instance)
        return [("udp", self.serial0_port)] + own

    def env(self, speedup: float) -> dict[str, str]:
        """PX4's start-up environment (``etc/init.d-posix/rcS``, ``px4-rc.sihsim``): home,
        speed factor, and no ULog files (8 MB a flight); nothing for ArduCopter."""
        if self.autopilot != "px4":
            return {}
        h = self.home
        out = {"PX4_HOME_LAT": f"{h.lat_deg:.8f}", "PX4_HOME_LON": f"{h.lon_deg:.8f}",
               "PX4_HOME_ALT": f"{h.alt_m:.2f}", "PX4_PARAM_SDLOG_MODE": "-1"}
        if speedup != 1.0:
            out["PX4_SIM_SPEED_FACTOR"] = f"{speedup:g}"
        out.update(PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        return out

    def argv(self, binary: Path, defaults: Path | None, speedup: float) -> list[str]:
        if self.autopilot == "px4":
            # what run_instance.sh runs (binary: px4 in a bin/ of its commands, px4_bin),
            # started in the instance's folder: -d no shell, -i the instance, the ROMFS
            return [str(binary / "px4"), "-d", "-i", str(self.instance),
                    str(Path(defaults) / "etc")]
        h = self.home
        out = [str(binary), "-w", "--model", "+", "--speedup", f"{speedup:g}", "-I", str(self.instance),
               "--sysid", str(self.system_id),
               "--home", f"{h.lat_deg:.8f},{h.lon_deg:.8f},{h.alt_m:.2f},{self.heading_deg:g}",
               "--serial0", f"udpclient:{self.host}:{self.serial0_port}"]
        if defaults is not None:
            out += ["--defaults", str(defaults)]
        return out


def plan_fleet(mission, workdir: str | os.PathLike, *, base_port: int | None = None,
               agents: Iterable[str] | None = None, note: Callable[[str], None] | None = None
               ) -> list[SitlInstance]:
    """One :class:`SitlInstance` per ArduPilot or PX4 multirotor agent of ``mission`` (or of
    ``agents``, a subset of its ids): ArduCopter SITL for an ArduPilot profile, PX4 SITL
    (SIH) for a PX4 one, so a mission of both kinds (heterogeneous followers) gets both.

    Raises
    ------
    ConfigError
        An unknown id or one without a SITL in ``agents``, a PX4 agent of instance above 9,
        or no agent with a SITL at all.
    """
    from gfmav.runtime.agent import default_mavlink_url
    from gfmav.runtime.link import parse_url

    chosen = list(mission.agents)
    if agents is not None:
        wanted = [a.strip() for a in agents if a.strip()]
        chosen = [mission.agent(a) for a in wanted]  # one-line error for an unknown id
        for a in chosen:
            if a.vehicle.autopilot not in SITL_AUTOPILOTS:
                raise ConfigError(f"{mission.path}: agent {a.id!r} flies {a.vehicle.name!r} "
                                  f"(autopilot {a.vehicle.autopilot}), not an ArduPilot or PX4 "
                                  f"profile")
    copters = []
    for a in chosen:
        if a.vehicle.autopilot not in SITL_AUTOPILOTS:
            continue
        if a.vehicle.frame != "multirotor":
            if note is not None:
                note(f"agent {a.id}: {a.vehicle.frame} profile skipped (SITL here flies multirotors)")
            continue
        if a.vehicle.autopilot == "px4" and a.instance > PX4_MAX_INSTANCE:
            raise ConfigError(f"{mission.path}: agent {a.id!r} is instance {a.instance}; PX4 SITL "
                              f"takes instances 0..{PX4_MAX_INSTANCE} (from 10 on every API link "
                              f"goes to one port, px4-rc.mavlink)")
        copters.append(a)
    if not copters:
        autopilots = sorted({a.vehicle.autopilot for a in chosen})
        raise ConfigError(f"{mission.path}: no agent flies an ArduPilot or PX4 multirotor profile "
                          f"(autopilots here: {', '.join(autopilots) or 'none'}); nothing to launch")
    o = mission.origin
    plane = LocalTangentPlane(GeoPoint(float(o.lat_deg), float(o.lon_deg), float(o.alt_m)))
    root = Path(workdir)
    plan = []
    for a in copters:
        north, east = (a.vehicle.model.C @ a.x0)[:2]
        lat, lon, alt = plane.to_geodetic(float(north), float(east), 0.0)
        px4 = a.vehicle.autopilot == "px4"
        # PX4's API link is 14540+I whatever --base-port says (px4-rc.mavlink)
        port = (parse_url(default_mavlink_url(a)).port if base_port is None or px4
                else base_port + 10 * a.instance)
        if not 0 < port < 65536:
            raise ConfigError(f"--base-port {base_port} gives agent {a.id} port {port}, outside 1..65535")
        plan.append(SitlInstance(agent_id=a.id, instance=a.instance, system_id=a.instance + 1,
                                 home=GeoPoint(lat, lon, alt), serial0_port=port,
                                 workdir=root / f"inst-{a.id}", autopilot=a.vehicle.autopilot))
    return plan
