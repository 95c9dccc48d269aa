"""Local NED <-> geodetic coordinates about the SITL's origin (flat earth, WGS-84 equatorial radius)."""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0  # m, WGS-84 semi-major axis


def geodetic(origin_lat_deg: float, origin_lon_deg: float, origin_alt_amsl_m: float, pos_ned_m) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a local NED point."""
    lat = origin_lat_deg + math.degrees(pos_ned_m[0] / EARTH_RADIUS_M)
    lon = origin_lon_deg + math.degrees(pos_ned_m[1] / (EARTH_RADIUS_M * math.cos(math.radians(origin_lat_deg))))
    return lat, lon, origin_alt_amsl_m - pos_ned_m[2]


def local(origin_lat_deg: float, origin_lon_deg: float, origin_alt_amsl_m: float,
          lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:  # fmt: skip
    """Local NED of a geodetic point (the inverse of :func:`geodetic`)."""
    n = math.radians(lat_deg - origin_lat_deg) * EARTH_RADIUS_M
    e = math.radians(lon_deg - origin_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(origin_lat_deg))
    return n, e, origin_alt_amsl_m - alt_amsl_m
