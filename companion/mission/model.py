"""The mission as the autopilot stores it: a list of MAVLink mission items.

This is the one type that the mission transfer (download/upload), the mission files
(.plan, WPL 110, .tlog) and the route builder share. Coordinates are kept the way
MISSION_ITEM_INT carries them for global frames (degrees here, scaled by 1e7 on the wire)
so that a mission read from any source compares equal to the same mission downloaded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Iterable

# MAV_FRAME values we meet in missions
FRAME_GLOBAL = 0
FRAME_LOCAL_NED = 1
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_LOCAL_ENU = 4
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
FRAME_LOCAL_OFFSET_NED = 7
FRAME_GLOBAL_TERRAIN_ALT = 10
FRAME_GLOBAL_TERRAIN_ALT_INT = 11

GLOBAL_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT,
                 FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT}


@dataclass(frozen=True)
class MissionItem:
    """One mission item. For global frames x = latitude, y = longitude in degrees, z = altitude in m."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = 0

    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    def wire_xy(self) -> tuple[int, int]:
        """x, y as MISSION_ITEM_INT sends them: degrees * 1e7 for global frames, metres * 1e4 for local."""
        scale = 1e7 if self.is_global else 1e4
        return _to_int(self.x, scale), _to_int(self.y, scale)

    @classmethod
    def from_wire(cls, msg, *, is_int: bool = True) -> "MissionItem":
        """Build from a pymavlink MISSION_ITEM_INT (is_int) or MISSION_ITEM message."""
        frame = int(msg.frame)
        if is_int:
            scale = 1e7 if frame in GLOBAL_FRAMES else 1e4
            x, y = msg.x / scale, msg.y / scale
        else:
            x, y = float(msg.x), float(msg.y)
        return cls(seq=int(msg.seq), frame=frame, command=int(msg.command),
                   param1=float(msg.param1), param2=float(msg.param2), param3=float(msg.param3),
                   param4=float(msg.param4), x=x, y=y, z=float(msg.z), current=int(msg.current),
                   autocontinue=int(msg.autocontinue), mission_type=int(getattr(msg, "mission_type", 0) or 0))

    def with_seq(self, seq: int) -> "MissionItem":
        return replace(self, seq=seq)

    def same_as(self, other: "MissionItem") -> bool:
        """Equal up to what the wire keeps: 1e-7 deg for lat/lon, float32 for params and altitude."""
        xy_tol = 2e-7 if self.is_global else 1e-3
        return (self.frame == other.frame and self.command == other.command
                and all(_close(getattr(self, p), getattr(other, p), 1e-6, 1e-6)
                        for p in ("param1", "param2", "param3", "param4"))
                and _close(self.x, other.x, xy_tol, 0.0) and _close(self.y, other.y, xy_tol, 0.0)
                and _close(self.z, other.z, 1e-3, 1e-6))


def _close(a: float, b: float, abs_tol: float, rel_tol: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= abs_tol + rel_tol * max(abs(a), abs(b))


def _to_int(v: float, scale: float) -> int:
    if math.isnan(v):
        return 0
    return int(round(v * scale))


@dataclass
class Mission:
    """Items in order, plus where they came from. `home` is (lat, lon, alt AMSL) when known."""

    items: list[MissionItem] = field(default_factory=list)
    home: tuple[float, float, float] | None = None
    source: str = ""
    mission_id: int | None = None  # PX4's CRC32 (opaque id) when the autopilot gave one
    fence: list[MissionItem] = field(default_factory=list)   # MISSION_TYPE_FENCE items (a .plan's geoFence)
    rally: list[MissionItem] = field(default_factory=list)   # MISSION_TYPE_RALLY items, kept for the record
    # item 0 is the autopilot's home position (ArduPilot), not an item the pilot drew: the
    # autopilot rewrites it whenever it sets home (at arming, from its estimate), so it is no edit
    home_item: bool = False

    def __len__(self) -> int:
        return len(self.items)

    def drawn_from(self, other: "Mission | None" = None) -> int:
        """The first item that is part of the mission as drawn (1 where item 0 is home)."""
        return 1 if self.home_item and (other is None or other.home_item) else 0

    def same_items(self, other: "Mission | Iterable[MissionItem]") -> bool:
        """The same items, item 0 aside where both say it is the autopilot's home."""
        theirs = other.items if isinstance(other, Mission) else list(other)
        k = self.drawn_from(other) if isinstance(other, Mission) else 0
        return len(theirs) == len(self.items) and all(a.same_as(b) for a, b in zip(self.items[k:], theirs[k:]))
