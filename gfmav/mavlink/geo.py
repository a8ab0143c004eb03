"""Geodetic <-> local NED conversion on a flat-earth local tangent plane.

The plane touches the WGS-84 ellipsoid at an origin (the mission origin); north and east
are the arc lengths along the meridian and the parallel through the origin, using the
ellipsoid's meridian radius ``M`` and prime-vertical radius ``N`` at the origin latitude::

    north = (lat - lat0) * M,   east = (lon - lon0) * N cos(lat0),   down = alt0 - alt

This is the equirectangular approximation that PX4's ``map_projection`` and ArduPilot's
``Location::get_distance_NE`` are close to; over a formation's few hundred metres its error
against the ellipsoid is far below a metre (it grows like ``d^2 / R``). Both directions
are exact inverses of each other, so a position sent as GLOBAL_POSITION_INT and read back
with the same origin returns the same north/east to the wire's resolution (1e-7 deg,
about 1 cm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["WGS84_A_M", "WGS84_F", "GeoPoint", "LocalTangentPlane", "geodetic_to_ned",
           "ned_to_geodetic"]

WGS84_A_M = 6378137.0
"""WGS-84 semi-major axis, m."""
WGS84_F = 1.0 / 298.257223563
"""WGS-84 flattening."""
_E2 = WGS84_F * (2.0 - WGS84_F)


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic position."""

    lat_deg: float
    """Latitude, degrees north."""
    lon_deg: float
    """Longitude, degrees east."""
    alt_m: float = 0.0
    """Altitude above mean sea level, m."""

    def __post_init__(self):
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not -90.0 < self.lat_deg < 90.0:
            raise ValueError(f"lat_deg must be in (-90, 90), got {self.lat_deg:g}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"lon_deg must be in [-180, 180], got {self.lon_deg:g}")


@dataclass(frozen=True)
class LocalTangentPlane:
    """North/east/down metres around a geodetic origin (see the module docstring)."""

    origin: GeoPoint

    @property
    def meridian_radius_m(self) -> float:
        """``M``: metres per radian of latitude at the origin."""
        s = math.sin(math.radians(self.origin.lat_deg))
        return WGS84_A_M * (1.0 - _E2) / (1.0 - _E2 * s * s) ** 1.5

    @property
    def parallel_radius_m(self) -> float:
        """``N cos(lat0)``: metres per radian of longitude at the origin."""
        lat0 = math.radians(self.origin.lat_deg)
        s = math.sin(lat0)
        return WGS84_A_M / math.sqrt(1.0 - _E2 * s * s) * math.cos(lat0)

    def to_ned(self, lat_deg, lon_deg, alt_m=None):
        """``(north_m, east_m, down_m)`` of geodetic coordinates (scalars or arrays).

        Longitude differences are wrapped to ``[-180, 180)`` so that a plane near the
        antimeridian works.
        """
        dlat = np.radians(np.asarray(lat_deg, dtype=float) - self.origin.lat_deg)
        dlon = np.asarray(lon_deg, dtype=float) - self.origin.lon_deg
        dlon = np.radians((dlon + 180.0) % 360.0 - 180.0)
        north = dlat * self.meridian_radius_m
        east = dlon * self.parallel_radius_m
        if alt_m is None:
            down = np.zeros_like(north)
        else:
            down = self.origin.alt_m - np.asarray(alt_m, dtype=float)
        return _scalar(north), _scalar(east), _scalar(down)

    def to_geodetic(self, north_m, east_m, down_m=0.0):
        """``(lat_deg, lon_deg, alt_m)`` of local NED coordinates (scalars or arrays)."""
        lat = self.origin.lat_deg + np.degrees(np.asarray(north_m, dtype=float)
                                               / self.meridian_radius_m)
        lon = self.origin.lon_deg + np.degrees(np.asarray(east_m, dtype=float)
                                               / self.parallel_radius_m)
        lon = (lon + 180.0) % 360.0 - 180.0
        alt = self.origin.alt_m - np.asarray(down_m, dtype=float)
        return _scalar(lat), _scalar(lon), _scalar(alt)


def _scalar(a):
    a = np.asarray(a)
    return float(a) if a.ndim == 0 else a


def geodetic_to_ned(lat_deg, lon_deg, alt_m, origin: GeoPoint):
    """``(north_m, east_m, down_m)`` of a geodetic position around ``origin``."""
    return LocalTangentPlane(origin).to_ned(lat_deg, lon_deg, alt_m)


def ned_to_geodetic(north_m, east_m, down_m, origin: GeoPoint):
    """``(lat_deg, lon_deg, alt_m)`` of a NED position around ``origin``."""
    return LocalTangentPlane(origin).to_geodetic(north_m, east_m, down_m)
