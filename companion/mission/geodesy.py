"""Latitude/longitude <-> local north/east metres, exactly as PX4 projects them.

PX4 (lib/geo map_projection) uses the azimuthal equidistant projection about the local
origin on a sphere of radius 6,371,000 m: distances and bearings from the origin are
exact on that sphere. Using the same projection as the autopilot keeps our setpoints in
its LOCAL_NED frame to millimetres over a mission's extent; ArduPilot's own flat-earth
offsets differ from it by well under a centimetre at a few kilometres.

Altitudes: local z is down, metres below the origin's AMSL altitude.
"""
from __future__ import annotations

import numpy as np

EARTH_RADIUS_M = 6_371_000.0


class LocalProjection:
    """Projection about one origin (lat0, lon0 in degrees; alt0 AMSL metres)."""

    def __init__(self, lat0: float, lon0: float, alt0: float = 0.0):
        if not (np.isfinite(lat0) and np.isfinite(lon0) and -90.0 <= lat0 <= 90.0 and -180.0 <= lon0 <= 180.0):
            raise ValueError(f"origin ({lat0!r}, {lon0!r}) is not a valid latitude/longitude in degrees.")
        self.lat0, self.lon0, self.alt0 = float(lat0), float(lon0), float(alt0)
        self._lat0 = np.radians(self.lat0)
        self._lon0 = np.radians(self.lon0)
        self._sin0, self._cos0 = np.sin(self._lat0), np.cos(self._lat0)

    def to_ne(self, lat, lon) -> tuple[np.ndarray, np.ndarray]:
        """(north, east) metres of points given in degrees (scalars or arrays)."""
        la, lo = np.radians(np.asarray(lat, float)), np.radians(np.asarray(lon, float))
        sin_la, cos_la = np.sin(la), np.cos(la)
        cos_dlon = np.cos(lo - self._lon0)
        cos_c = np.clip(self._sin0 * sin_la + self._cos0 * cos_la * cos_dlon, -1.0, 1.0)
        c = np.arccos(cos_c)  # angular distance from the origin
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(np.abs(c) < 1e-12, 1.0, c / np.sin(c))
        north = k * (self._cos0 * sin_la - self._sin0 * cos_la * cos_dlon) * EARTH_RADIUS_M
        east = k * cos_la * np.sin(lo - self._lon0) * EARTH_RADIUS_M
        return north, east

    def to_latlon(self, north, east) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of to_ne: degrees of points given in metres north/east of the origin."""
        x, y = np.asarray(north, float) / EARTH_RADIUS_M, np.asarray(east, float) / EARTH_RADIUS_M
        c = np.hypot(x, y)
        sin_c, cos_c = np.sin(c), np.cos(c)
        with np.errstate(invalid="ignore", divide="ignore"):
            lat = np.where(c > 0, np.arcsin(np.clip(cos_c * self._sin0 + x * sin_c * self._cos0 / np.where(c > 0, c, 1.0), -1, 1)),
                           self._lat0)
            lon = np.where(c > 0, self._lon0 + np.arctan2(y * sin_c, c * self._cos0 * cos_c - x * self._sin0 * sin_c),
                           self._lon0)
        lon = (lon + np.pi) % (2 * np.pi) - np.pi
        return np.degrees(lat), np.degrees(lon)

    def to_ned(self, lat, lon, alt_amsl) -> np.ndarray:
        """(..., 3) NED metres of points at AMSL altitudes."""
        n, e = self.to_ne(lat, lon)
        d = -(np.asarray(alt_amsl, float) - self.alt0)
        return np.stack(np.broadcast_arrays(n, e, d), axis=-1)

    def to_global(self, ned) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lat, lon, alt AMSL) of NED points (..., 3)."""
        p = np.asarray(ned, float)
        lat, lon = self.to_latlon(p[..., 0], p[..., 1])
        return lat, lon, self.alt0 - p[..., 2]
