"""The port layouts of a swarm of SITL instances, which the stub copies.

PX4, ``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``: instance ``i`` starts

- the API/offboard link on udp ``14580+i``, streaming to ``14540+i``, except that every
  instance above 9 streams to ``14549`` ("to avoid port overlaps": 14550 is the GCS port);
- the GCS link on udp ``18570+i``, streaming to the MAVLink GCS port 14550 (``mavlink
  start -u`` without ``-o``: ``DEFAULT_REMOTE_PORT_UDP`` of ``mavlink_main.cpp``), so that
  QGroundControl sees every instance without being told where;
- the payload (``14280+i`` -> ``14030+i``) and gimbal (``13030+i`` -> ``13280+i``) links,
  which the stub does not serve; from instance 40 the SIH display link is not started.

ArduPilot, ``libraries/AP_HAL_SITL/SITL_cmdline.cpp``: ``-I i`` adds ``10 i`` to the base
port 5760, and SERIAL0 listens on tcp ``5760+10 i`` (``tcp:0``; SERIAL1/2 on ``+2``/``+3``).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Px4SitlPorts", "px4_sitl_ports", "ardupilot_sitl_tcp_port", "MAVLINK_GCS_PORT",
           "PX4_GCS_LOCAL_BASE", "ARDUPILOT_TCP_BASE"]

MAVLINK_GCS_PORT = 14550
PX4_GCS_LOCAL_BASE = 18570
ARDUPILOT_TCP_BASE = 5760
_PX4_SHARED_FROM = 10
"""PX4 instances from this one on share one offboard stream port."""


@dataclass(frozen=True)
class Px4SitlPorts:
    """UDP ports of one PX4 SITL instance."""

    offboard_local: int
    """Where the API/offboard link listens (MAVSDK ``udpout``, or replies)."""
    offboard_remote: int
    """Where the API/offboard link streams (MAVSDK ``udpin://0.0.0.0:14540``)."""
    gcs_local: int
    """Where the GCS link listens."""
    gcs_remote: int
    """Where the GCS link streams (QGroundControl's 14550)."""


def px4_sitl_ports(instance: int, *, offboard_base: int = 14540, offboard_local_base: int = 14580,
                   gcs_local_base: int = PX4_GCS_LOCAL_BASE,
                   gcs_remote: int = MAVLINK_GCS_PORT) -> Px4SitlPorts:
    """The ports ``px4-rc.mavlink`` gives ``instance`` (bases movable, for tests).

    Instances from 10 on stream to ``offboard_base + 9`` (14549), one port shared by all of
    them, whose clients tell the vehicles apart by system id.
    """
    if instance < 0:
        raise ValueError(f"instance must be >= 0, got {instance}")
    shared = instance >= _PX4_SHARED_FROM
    return Px4SitlPorts(
        offboard_local=offboard_local_base + instance,
        offboard_remote=offboard_base + (_PX4_SHARED_FROM - 1 if shared else instance),
        gcs_local=gcs_local_base + instance,
        gcs_remote=gcs_remote)


def ardupilot_sitl_tcp_port(instance: int, base: int = ARDUPILOT_TCP_BASE) -> int:
    """SERIAL0's TCP port of ArduPilot SITL ``-I instance`` (``base`` 5760)."""
    if instance < 0:
        raise ValueError(f"instance must be >= 0, got {instance}")
    return base + 10 * instance
