"""Flat-earth conversion of GLOBAL_POSITION_INT fixes to local NED metres around a reference fix.

Good to well under a metre over the few kilometres a multirotor flight covers; it is the same
approximation the autopilot's own local frame makes near its origin.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius


def on_globe(lat_deg: float, lon_deg: float) -> bool:
    """Anything outside the globe is damage."""
    return abs(lat_deg) <= 90.0 and abs(lon_deg) <= 180.0


def no_fix(lat_deg: float, lon_deg: float) -> bool:
    """ArduPilot sends lat = lon = 0 while it has no GPS fix (altitude then still comes from the baro)."""
    return lat_deg == 0.0 and lon_deg == 0.0


def global_to_ned(lat_deg: float, lon_deg: float, alt_m: float,
                  lat0_deg: float, lon0_deg: float, alt0_m: float) -> tuple[float, float, float]:
    """(north, east, down) metres of a fix relative to the reference fix; down = -(alt - alt0)."""
    dlat = math.radians(lat_deg - lat0_deg)
    dlon = math.radians(lon_deg - lon0_deg)
    # Longitude difference taken the short way round so a flight across the antimeridian stays small.
    dlon = (dlon + math.pi) % (2 * math.pi) - math.pi
    north = dlat * EARTH_RADIUS_M
    east = dlon * EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    return north, east, -(alt_m - alt0_m)
