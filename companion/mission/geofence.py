"""The geofence (MISSION_TYPE_FENCE items) as local shapes, and whether a path keeps to it.

Items (MAVLink mission protocol, mission_type 1; QGroundControl's .plan `geoFence`):
- MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION (5001) / _EXCLUSION (5002): param1 = the
  polygon's vertex count; that many consecutive items of the same command are one polygon;
- MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION (5003) / _EXCLUSION (5004): param1 = radius, x/y centre;
- MAV_CMD_NAV_FENCE_RETURN_POINT (5000): not a boundary (ignored here).
Shapes are horizontal (the fence protocol has no altitude; altitude limits are parameters).

A path keeps to the fence when every point is inside the inclusion zones by at least
`margin` (PX4: inside at least one of them; ArduPilot: inside all of them, as each autopilot
enforces it) and no closer than `margin` to any exclusion zone.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.mission.geodesy import LocalProjection
from companion.mission.model import MissionItem

RETURN_POINT, POLY_IN, POLY_OUT, CIRCLE_IN, CIRCLE_OUT = 5000, 5001, 5002, 5003, 5004
FENCE_COMMANDS = {RETURN_POINT, POLY_IN, POLY_OUT, CIRCLE_IN, CIRCLE_OUT}


class FenceError(ValueError):
    """Fence items that do not make shapes; the message says which item and what to do."""


@dataclass
class Zone:
    inclusion: bool
    seqs: tuple[int, int]                  # first and last fence item of the zone
    polygon: np.ndarray | None = None      # (k, 2) north/east vertices
    centre: np.ndarray | None = None       # (2,) for a circle
    radius: float = 0.0

    @property
    def name(self) -> str:
        shape = "polygon" if self.polygon is not None else "circle"
        items = f"item {self.seqs[0]}" if self.seqs[0] == self.seqs[1] else f"items {self.seqs[0]}-{self.seqs[1]}"
        return f"{'inclusion' if self.inclusion else 'exclusion'} {shape} (fence {items})"

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """(n,) distance to the boundary, > 0 inside, < 0 outside."""
        if self.polygon is None:
            return self.radius - np.linalg.norm(p - self.centre, axis=1)
        a = self.polygon
        b = np.roll(a, -1, axis=0)
        ab = b - a                                             # (k, 2)
        ap = p[:, None, :] - a[None, :, :]                     # (n, k, 2)
        s = np.clip(np.einsum("nkj,kj->nk", ap, ab) / np.maximum(np.einsum("kj,kj->k", ab, ab), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(ap - s[..., None] * ab[None], axis=2).min(axis=1)
        # even-odd rule: crossings of a ray towards +east
        y0, y1 = a[:, 0][None], b[:, 0][None]
        px, py = p[:, 1][:, None], p[:, 0][:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[:, 1][None] + (py - y0) * (b[:, 1] - a[:, 1])[None] / (y1 - y0)
        crosses = ((y0 > py) != (y1 > py)) & (px < x_cross)
        inside = crosses.sum(axis=1) % 2 == 1
        return np.where(inside, d, -d)


@dataclass
class Fence:
    zones: list[Zone] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.zones)

    def describe(self) -> str:
        return ", ".join(z.name for z in self.zones) or "no geofence"


def fence_from_items(items: list[MissionItem], origin: tuple[float, float, float]) -> Fence:
    """Shapes from fence items (any order of zones; a polygon's vertices consecutive)."""
    proj = LocalProjection(*origin)
    zones: list[Zone] = []
    items = [it for it in items if it.command in FENCE_COMMANDS]
    i = 0
    while i < len(items):
        it = items[i]
        if it.command == RETURN_POINT:
            i += 1
            continue
        if not (np.isfinite(it.x) and np.isfinite(it.y) and -90 <= it.x <= 90 and -180 <= it.y <= 180):
            raise FenceError(f"fence item {it.seq} has no valid latitude/longitude; fix the geofence in the ground "
                             "station.")
        if it.command in (CIRCLE_IN, CIRCLE_OUT):
            if not (np.isfinite(it.param1) and it.param1 > 0):
                raise FenceError(f"fence item {it.seq} is a circle of radius {it.param1!r}; give it a radius > 0.")
            zones.append(Zone(it.command == CIRCLE_IN, (it.seq, it.seq), centre=np.array(proj.to_ne(it.x, it.y)),
                              radius=float(it.param1)))
            i += 1
            continue
        n = int(it.param1) if np.isfinite(it.param1) else 0
        run = items[i:i + n]
        if n < 3 or len(run) < n or any(v.command != it.command for v in run):
            raise FenceError(f"fence item {it.seq} starts a polygon of {n} vertices but the fence does not hold "
                             f"{max(n, 3)} such vertices in a row; upload the geofence again.")
        pts = []
        for v in run:
            if not (np.isfinite(v.x) and np.isfinite(v.y)):
                raise FenceError(f"fence item {v.seq} has no valid latitude/longitude; fix the geofence.")
            pts.append(proj.to_ne(v.x, v.y))
        zones.append(Zone(it.command == POLY_IN, (run[0].seq, run[-1].seq), polygon=np.array(pts, float)))
        i += n
    return Fence(zones)


@dataclass
class Violation:
    index: int          # first offending point
    zone: Zone
    depth_m: float      # how far it is past the allowed boundary (margin included)


def first_violation(fence: Fence, points: np.ndarray, margin: float = 2.0, *,
                    autopilot: str = "px4", deepest: bool = False) -> Violation | None:
    """The first point of `points` (n, 2 or 3; north/east used) that breaks the fence, or None.

    deepest: the point furthest past the boundary instead (what a pilot needs to hear: a leg
    through the middle of an exclusion circle is that deep in, not the first sample's 0.1 m)."""
    if not fence or len(points) == 0:
        return None
    p = np.asarray(points, float)[:, :2]
    bad = np.zeros(len(p), bool)
    depth = np.zeros(len(p))
    culprit = np.full(len(p), -1)
    inc = [k for k, z in enumerate(fence.zones) if z.inclusion]
    if inc:
        sd = np.array([fence.zones[k].signed_distance(p) for k in inc])     # (m, n)
        if autopilot == "ardupilot":   # inside all of them
            worst = sd.argmin(axis=0)
            ok = sd.min(axis=0) >= margin
            d = sd.min(axis=0)
        else:                          # PX4: inside at least one of them
            worst = sd.argmax(axis=0)
            ok = sd.max(axis=0) >= margin
            d = sd.max(axis=0)
        bad |= ~ok
        depth = np.where(~ok, margin - d, depth)
        culprit = np.where(~ok, np.array(inc)[worst], culprit)
    for k, z in enumerate(fence.zones):
        if z.inclusion:
            continue
        sd = z.signed_distance(p)          # > 0 inside the exclusion zone
        hit = (sd > -margin) & ~bad
        depth = np.where(hit, sd + margin, depth)
        culprit = np.where(hit, k, culprit)
        bad |= hit
    idx = np.flatnonzero(bad)
    if not len(idx):
        return None
    j = int(idx[np.argmax(depth[idx])]) if deepest else int(idx[0])
    return Violation(j, fence.zones[int(culprit[j])], float(depth[j]))
