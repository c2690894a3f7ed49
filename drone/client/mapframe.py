"""The map frame ↔ the vehicle's frames: the one place the dispatcher converts coordinates.

The map frame is the cost map's (``robots/model/costmap.py``): metres, x east, y north, plus an
altitude in metres above the map's ground at point (0, 0). The vehicle speaks two frames:

- LOCAL_NED: (north, east, down) metres from its EKF origin. North is map y, east is map x,
  down is −altitude, all shifted by where map point (0, 0, 0) lies in that frame.
- GLOBAL_INT: latitude/longitude in degrees·1e7 and altitude in metres AMSL, through the
  flat-earth conversion of :mod:`drone.frames` around the map's geodetic origin.

The two agree to the flat-earth approximation's accuracy (centimetres over the few kilometres
a helper flies). The dispatcher commands in GLOBAL_INT — position targets in the global frame
do not depend on the EKF origin, which a real vehicle picks itself — and reads either.
"""

from __future__ import annotations

from dataclasses import dataclass

from drone.frames import Geodetic, geodetic_to_ned, ned_to_geodetic

MapPoint = tuple[float, float, float]  # (x east, y north, altitude) metres


@dataclass(frozen=True)
class GlobalPoint:
    """A GLOBAL_INT position as MAVLink carries it: degrees·1e7 and metres AMSL."""

    lat_e7: int
    lon_e7: int
    alt_amsl_m: float


@dataclass(frozen=True)
class MapFrame:
    """Where the map sits on the earth and in the vehicle's LOCAL_NED frame.

    ``origin`` is the geodetic position of map point (0, 0) on the map's ground (altitude 0);
    ``origin_ned`` is the same point in LOCAL_NED (north, east, down metres from the EKF
    origin) — all zeros when the vehicle boots at the map origin.
    """

    origin: Geodetic
    origin_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def around(cls, origin: Geodetic, ekf_origin: Geodetic) -> MapFrame:
        """The map frame for a vehicle whose EKF origin (GPS_GLOBAL_ORIGIN) is ``ekf_origin``."""
        n, e, d = (float(v) for v in geodetic_to_ned(origin, ekf_origin))
        return cls(origin, (n, e, d))

    # LOCAL_NED

    def to_local_ned(self, x: float, y: float, alt: float) -> tuple[float, float, float]:
        n0, e0, d0 = self.origin_ned
        return n0 + y, e0 + x, d0 - alt

    def from_local_ned(self, north: float, east: float, down: float) -> MapPoint:
        n0, e0, d0 = self.origin_ned
        return east - e0, north - n0, d0 - down

    # GLOBAL_INT

    def to_global(self, x: float, y: float, alt: float) -> GlobalPoint:
        g = ned_to_geodetic((y, x, -alt), self.origin)
        return GlobalPoint(round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), g.alt_m)

    def from_global(self, lat_e7: int, lon_e7: int, alt_amsl_m: float) -> MapPoint:
        """A MAVLink global position (degrees·1e7, metres AMSL) in map metres."""
        north, east, down = (
            float(v)
            for v in geodetic_to_ned(Geodetic(lat_e7 / 1e7, lon_e7 / 1e7, alt_amsl_m), self.origin)
        )
        return east, north, -down

    def alt_above(self, ground_amsl_m: float, alt: float) -> float:
        """Map altitude ``alt`` as metres above another ground level (home, for NAV_TAKEOFF)."""
        return self.origin.alt_m + alt - ground_amsl_m
