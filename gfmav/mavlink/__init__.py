"""MAVLink helpers shared by the vehicle stub and the live runtime.

- :mod:`gfmav.mavlink.codec`: pymavlink's MAVLink 2 dialect as a sans-I/O codec
  (:class:`~gfmav.mavlink.codec.Codec`), ``type_mask`` bits, quaternion/tilt conversion,
  parameter encodings.
- :mod:`gfmav.mavlink.modes`: flight-mode numbers of PX4 (``main << 16 | sub << 24``) and
  ArduPilot Copter/Rover, by name and by role (:class:`~gfmav.mavlink.modes.ModeTable`).
- :mod:`gfmav.mavlink.geo`: geodetic <-> local NED on a flat-earth tangent plane.
- :mod:`gfmav.mavlink.signing`: MAVLink 2 signing (key files, time stamps, the incoming
  check), which :class:`~gfmav.mavlink.codec.Codec` applies when given a ``signing``.

The package does no I/O; transports live beside it (``sim_stub.server`` for the stub).
"""

from gfmav.mavlink.geo import GeoPoint, LocalTangentPlane, geodetic_to_ned, ned_to_geodetic
from gfmav.mavlink.modes import ModeTable, mode_table, px4_custom_mode, px4_split

__all__ = [
    "GeoPoint", "LocalTangentPlane", "geodetic_to_ned", "ned_to_geodetic",
    "ModeTable", "mode_table", "px4_custom_mode", "px4_split",
]
