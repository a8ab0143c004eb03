"""Autopilot flavours of the stub: one strategy class per autopilot, no ``if px4:`` elsewhere.

A flavour decides everything in which PX4 and ArduPilot differ as seen from a MAVLink
client: identity in HEARTBEAT and AUTOPILOT_VERSION, mode numbers and which modes may be
entered or armed in, how a takeoff is commanded, which parameters exist and how they are
encoded, which streams run before a client asks, what happens when setpoints stop, when
the vehicle disarms itself, and the default UDP port layout. :class:`sim_stub.vehicle.StubVehicle`
asks its flavour and carries out the answer.

The rules live in three modules: the machinery all flavours share (:class:`Flavour`,
:class:`ParamSpec`, :class:`PortLayout`, ...) in :mod:`sim_stub.flavour_base`, PX4's in
:mod:`sim_stub.flavour_px4`, ArduPilot's in :mod:`sim_stub.flavour_ardupilot`. This module
chooses one (:func:`flavour_for`) and is where every public name of the three is imported
from. It may import those three and :mod:`sim_stub.modes`; they do not import it.
"""

from __future__ import annotations

from sim_stub.flavour_ardupilot import PILOT_SPEED_UP_M_S, ArduCopterFlavour, ArduRoverFlavour
from sim_stub.flavour_base import (
    ARDUPILOT_PORTS,
    PX4_ONLY_STREAMABLE,
    PX4_PORTS,
    STREAMABLE,
    Flavour,
    GpsReport,
    ParamSpec,
    PortLayout,
)
from sim_stub.flavour_px4 import Px4Flavour, StubFlavour
from sim_stub.modes import FORCE_MAGIC, Behaviour

__all__ = [
    "Behaviour", "ParamSpec", "PortLayout", "GpsReport", "Flavour", "Px4Flavour", "StubFlavour",
    "ArduCopterFlavour", "ArduRoverFlavour", "flavour_for", "PX4_PORTS", "ARDUPILOT_PORTS",
    "FORCE_MAGIC", "STREAMABLE", "PX4_ONLY_STREAMABLE", "PILOT_SPEED_UP_M_S",
]


def flavour_for(autopilot: str, frame: str) -> Flavour:
    """The flavour of a profile's ``autopilot`` and ``frame``."""
    if autopilot == "px4":
        return Px4Flavour(frame)
    if autopilot == "stub":
        return StubFlavour(frame)
    if autopilot == "ardupilot":
        return ArduRoverFlavour(frame) if frame == "rover" else ArduCopterFlavour(frame)
    raise ValueError(f"unknown autopilot {autopilot!r}")
