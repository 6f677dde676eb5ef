"""Local NED <-> WGS84 for the simulator: PX4's azimuthal equidistant projection about the
EKF origin on a sphere of radius 6,371,000 m (the same formula the companion uses, written
here separately so that the simulator is an independent check of it)."""
from __future__ import annotations

import math

R_EARTH = 6371000.0


def ned_to_latlon(north: float, east: float, lat0: float, lon0: float) -> tuple[float, float]:
    la0, lo0 = math.radians(lat0), math.radians(lon0)
    x, y = north / R_EARTH, east / R_EARTH
    c = math.hypot(x, y)
    if c < 1e-15:
        return lat0, lon0
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(la0) + x * sin_c * math.cos(la0) / c)
    lon = lo0 + math.atan2(y * sin_c, c * math.cos(la0) * cos_c - x * math.sin(la0) * sin_c)
    return math.degrees(lat), math.degrees(lon)


def latlon_to_ned(lat: float, lon: float, lat0: float, lon0: float) -> tuple[float, float]:
    la, lo, la0, lo0 = map(math.radians, (lat, lon, lat0, lon0))
    cos_c = math.sin(la0) * math.sin(la) + math.cos(la0) * math.cos(la) * math.cos(lo - lo0)
    cos_c = max(-1.0, min(1.0, cos_c))
    c = math.acos(cos_c)
    k = 1.0 if c < 1e-12 else c / math.sin(c)
    north = k * (math.cos(la0) * math.sin(la) - math.sin(la0) * math.cos(la) * math.cos(lo - lo0)) * R_EARTH
    east = k * math.cos(la) * math.sin(lo - lo0) * R_EARTH
    return north, east
