"""Flight-mode numbers of each autopilot flavour, as they travel in HEARTBEAT.custom_mode.

PX4 packs two bytes into ``custom_mode``: ``main_mode << 16 | sub_mode << 24`` (the
``px4_custom_mode`` union of PX4's ``commander/px4_custom_mode.h``); a mode change is
``MAV_CMD_DO_SET_MODE`` with ``param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``,
``param2 = main_mode``, ``param3 = sub_mode``. ArduPilot uses a plain mode number per
vehicle type (Copter ``GUIDED = 4``, Rover ``GUIDED = 15``), sent as ``param2`` with
``param3 = 0``. The numbers below agree with pymavlink's ``COPTER_MODE``/``ROVER_MODE``
enums and its ``px4_map``.

A :class:`ModeTable` names the modes a formation run needs by role (``external``: the mode
that follows streamed setpoints, ``hold``, ``land``, ``takeoff``, ``brake``), so that the
runtime and the stub never spell a mode number in their control flow.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum

__all__ = [
    "Px4MainMode", "Px4AutoSubMode", "CopterMode", "RoverMode",
    "px4_custom_mode", "px4_split", "ModeTable",
    "PX4_MULTIROTOR", "PX4_ROVER", "ARDUCOPTER", "ARDUROVER", "mode_table",
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED", "MAV_MODE_FLAG_SAFETY_ARMED",
    "set_mode_command_params",
]

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_TEST_ENABLED = 2
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_HIL_ENABLED = 32
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128


class Px4MainMode(IntEnum):
    """PX4 ``PX4_CUSTOM_MAIN_MODE``."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class Px4AutoSubMode(IntEnum):
    """PX4 ``PX4_CUSTOM_SUB_MODE_AUTO`` (sub mode of ``AUTO``)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    RTGS = 7
    FOLLOW_TARGET = 8
    PRECLAND = 9


class CopterMode(IntEnum):
    """ArduCopter flight modes (``COPTER_MODE``)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


class RoverMode(IntEnum):
    """ArduRover modes (``ROVER_MODE``)."""

    MANUAL = 0
    ACRO = 1
    STEERING = 3
    HOLD = 4
    LOITER = 5
    FOLLOW = 6
    SIMPLE = 7
    DOCK = 8
    CIRCLE = 9
    AUTO = 10
    RTL = 11
    SMART_RTL = 12
    GUIDED = 15
    INITIALIZING = 16


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 main/sub mode: ``main << 16 | sub << 24``."""
    if not (0 <= main_mode <= 255 and 0 <= sub_mode <= 255):
        raise ValueError(f"PX4 main/sub mode must be bytes, got {main_mode}/{sub_mode}")
    return (int(main_mode) << 16) | (int(sub_mode) << 24)


def px4_split(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


@dataclass(frozen=True)
class ModeTable:
    """The modes of one autopilot flavour and vehicle type, by name and by role.

    ``modes`` maps a canonical name to the HEARTBEAT ``custom_mode``; ``aliases`` maps
    other spellings (pymavlink's, QGroundControl's) to canonical names.
    """

    autopilot: str
    """``px4`` or ``ardupilot``."""
    vehicle: str
    """``multirotor`` or ``rover``."""
    modes: Mapping[str, int]
    external: str
    """The mode in which streamed setpoints are flown (PX4 ``OFFBOARD``, ArduPilot ``GUIDED``)."""
    hold: str
    """Stop and hold position."""
    land: str | None
    takeoff: str | None
    """A mode the vehicle enters to take off (PX4 ``AUTO.TAKEOFF``); ``None`` when takeoff
    is a command inside :attr:`external` (ArduPilot) or impossible (rovers)."""
    brake: str | None = None
    aliases: Mapping[str, str] = field(default_factory=dict)

    def canonical(self, name: str) -> str:
        """The canonical spelling of a mode name (case-insensitive); ``KeyError`` if unknown."""
        key = name.upper()
        key = self.aliases.get(key, key)
        if key not in self.modes:
            raise KeyError(f"{self.autopilot} {self.vehicle} has no mode {name!r} "
                           f"(known: {', '.join(self.modes)})")
        return key

    def custom_mode(self, name: str) -> int:
        """HEARTBEAT ``custom_mode`` of a mode name."""
        return self.modes[self.canonical(name)]

    def name_of(self, custom_mode: int) -> str | None:
        """Canonical name of a ``custom_mode``, ``None`` when it is not in the table."""
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return None

    def command_params(self, name: str) -> tuple[float, float, float]:
        """``MAV_CMD_DO_SET_MODE`` ``(param1, param2, param3)`` for a mode name."""
        return set_mode_command_params(self.autopilot, self.custom_mode(name))


def set_mode_command_params(autopilot: str, custom_mode: int) -> tuple[float, float, float]:
    """``MAV_CMD_DO_SET_MODE`` parameters for a ``custom_mode`` of a flavour."""
    if autopilot == "ardupilot":
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode), 0.0
    main, sub = px4_split(custom_mode)
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)


_PX4_MODES = {
    "MANUAL": px4_custom_mode(Px4MainMode.MANUAL),
    "STABILIZED": px4_custom_mode(Px4MainMode.STABILIZED),
    "ACRO": px4_custom_mode(Px4MainMode.ACRO),
    "ALTCTL": px4_custom_mode(Px4MainMode.ALTCTL),
    "POSCTL": px4_custom_mode(Px4MainMode.POSCTL),
    "OFFBOARD": px4_custom_mode(Px4MainMode.OFFBOARD),
    "AUTO.READY": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.READY),
    "AUTO.TAKEOFF": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF),
    "AUTO.LOITER": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER),
    "AUTO.MISSION": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.MISSION),
    "AUTO.RTL": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.RTL),
    "AUTO.LAND": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LAND),
    "AUTO.FOLLOW_TARGET": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.FOLLOW_TARGET),
    "AUTO.PRECLAND": px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.PRECLAND),
}
_PX4_ALIASES = {
    "HOLD": "AUTO.LOITER", "LOITER": "AUTO.LOITER", "LAND": "AUTO.LAND",
    "TAKEOFF": "AUTO.TAKEOFF", "MISSION": "AUTO.MISSION", "RTL": "AUTO.RTL",
    "POSITION": "POSCTL", "ALTITUDE": "ALTCTL", "FOLLOWME": "AUTO.FOLLOW_TARGET",
}

PX4_MULTIROTOR = ModeTable(
    autopilot="px4", vehicle="multirotor", modes=_PX4_MODES, external="OFFBOARD",
    hold="AUTO.LOITER", land="AUTO.LAND", takeoff="AUTO.TAKEOFF", aliases=_PX4_ALIASES,
)
PX4_ROVER = ModeTable(
    autopilot="px4", vehicle="rover", modes=_PX4_MODES, external="OFFBOARD",
    hold="AUTO.LOITER", land=None, takeoff=None, aliases=_PX4_ALIASES,
)
ARDUCOPTER = ModeTable(
    autopilot="ardupilot", vehicle="multirotor", modes={m.name: int(m) for m in CopterMode},
    external="GUIDED", hold="BRAKE", land="LAND", takeoff=None, brake="BRAKE",
    aliases={"HOLD": "BRAKE", "POSCTL": "LOITER"},
)
ARDUROVER = ModeTable(
    autopilot="ardupilot", vehicle="rover", modes={m.name: int(m) for m in RoverMode},
    external="GUIDED", hold="HOLD", land=None, takeoff=None, brake="HOLD",
    aliases={"BRAKE": "HOLD", "INITIALISING": "INITIALIZING"},
)


def mode_table(autopilot: str, frame: str) -> ModeTable:
    """The mode table of a profile's ``autopilot`` (``stub`` speaks PX4) and ``frame``."""
    tables = {
        ("px4", "multirotor"): PX4_MULTIROTOR, ("px4", "rover"): PX4_ROVER,
        ("stub", "multirotor"): PX4_MULTIROTOR, ("stub", "rover"): PX4_ROVER,
        ("ardupilot", "multirotor"): ARDUCOPTER, ("ardupilot", "rover"): ARDUROVER,
    }
    try:
        return tables[(autopilot, frame)]
    except KeyError:
        raise ValueError(f"no mode table for autopilot {autopilot!r}, frame {frame!r}") from None
