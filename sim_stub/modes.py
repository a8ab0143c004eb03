"""The words the stub's parts share about a vehicle's state, below all of them: what a mode
makes the vehicle do (:class:`Behaviour`) and the arming override. The flavours
(:mod:`sim_stub.flavours`) map each autopilot's modes onto these; the vehicle's physics,
protocol and telemetry act on them."""

from __future__ import annotations

from enum import Enum

__all__ = ["Behaviour", "FORCE_MAGIC"]

FORCE_MAGIC = 21196
"""``param2`` of MAV_CMD_COMPONENT_ARM_DISARM that skips the checks (PX4 and ArduPilot)."""


class Behaviour(Enum):
    """What the simulated vehicle does in a mode."""

    HOLD = "hold"
    """Stop and hold the position where the mode was entered (and the altitude target)."""
    EXTERNAL = "external"
    """Fly the streamed setpoints (PX4 OFFBOARD, ArduPilot GUIDED)."""
    TAKEOFF = "takeoff"
    """Climb to the takeoff altitude over the takeoff point, then switch to the hold mode."""
    LAND = "land"
    """Descend at the landing speed over the current point, then stay landed."""
    AUTO = "auto"
    """Fly the autopilot's own plan (:class:`sim_stub.navigator.Plan`): a mission or a
    return to launch."""
