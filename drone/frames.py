"""Geodetic ↔ local NED conversion around a reference point (the vehicle's EKF origin).

A flat-earth (equirectangular) approximation: north is arc length along the meridian, east is
arc length along the reference latitude's parallel, down is the altitude difference. It uses
ArduPilot's earth radius (``LOCATION_SCALING_FACTOR`` ≈ 0.0111319 m per 1e-7 degree), so at
the few-kilometre ranges a helper drone flies the error against ArduPilot's own
``Location::get_distance_NE`` is centimetres. The pair is an exact inverse of each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Earth radius implied by ArduPilot's LOCATION_SCALING_FACTOR, metres.
EARTH_RADIUS_M = 6378100.0


@dataclass(frozen=True)
class Geodetic:
    """A WGS-84 position: latitude and longitude in degrees, altitude in metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.alt_m)):
            raise ValueError(f"non-finite geodetic position {self}")
        if not -90.0 <= self.lat_deg <= 90.0 or not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"latitude/longitude out of range: {self.lat_deg}, {self.lon_deg}")


def geodetic_to_ned(point: Geodetic, origin: Geodetic) -> FloatArray:
    """``point`` as (north, east, down) metres from ``origin``, shape (3,)."""
    d_lat = math.radians(point.lat_deg - origin.lat_deg)
    # Wrap across the antimeridian so a short hop over ±180° stays short.
    d_lon = math.radians((point.lon_deg - origin.lon_deg + 180.0) % 360.0 - 180.0)
    north = d_lat * EARTH_RADIUS_M
    east = d_lon * EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))
    return np.array([north, east, origin.alt_m - point.alt_m])


def ned_to_geodetic(ned: ArrayLike, origin: Geodetic) -> Geodetic:
    """The inverse of :func:`geodetic_to_ned`: (north, east, down) metres → geodetic."""
    north, east, down = (float(v) for v in np.asarray(ned, dtype=np.float64).reshape(3))
    lat = origin.lat_deg + math.degrees(north / EARTH_RADIUS_M)
    # At the poles the parallel has no length; keep the origin's longitude there.
    scale = EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))
    lon = origin.lon_deg + (math.degrees(east / scale) if scale > 1e-6 else 0.0)
    lon = (lon + 180.0) % 360.0 - 180.0
    return Geodetic(lat, lon, origin.alt_m - down)
