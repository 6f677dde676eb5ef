"""What a flight log gives, whichever reader read it: FlightLog (mission, transfers, tracks,
modes, setpoints) and its parts, and LogError. Kept apart from the readers so the .tlog and
ULog readers both build it without importing each other."""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from companion.mission.model import Mission, MissionItem

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_TYPE_MISSION = 0


class LogError(ValueError):
    """A log that cannot give what was asked; the message says what was wrong and what to do."""


# ------------------------------------------------------------------ result types

@dataclass
class Track:
    """A time series of positions: t (K,) epoch seconds, and named (K, ...) arrays."""

    t: np.ndarray
    data: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


@dataclass
class ModeChange:
    t: float
    mode: str
    armed: bool


@dataclass
class MissionTransfer:
    """One mission transfer seen in the log: who sent the items, how many, how it ended."""

    t_start: float
    sender: tuple[int, int]
    receiver: tuple[int, int]
    count: int
    mission_type: int = MAV_MISSION_TYPE_MISSION
    opaque_id: int = 0
    items: dict[int, MissionItem] = field(default_factory=dict)
    resent: int = 0           # items that arrived more than once (retries)
    count_retries: int = 0    # MISSION_COUNT repeated before the first item
    ack: int | None = None    # MAV_MISSION_RESULT of the closing MISSION_ACK, None if none logged
    t_end: float | None = None
    direction: str = "?"      # "download" (vehicle sent the items) or "upload" (a GCS/companion did)

    @property
    def complete(self) -> bool:
        return len(self.items) == self.count and all(s in self.items for s in range(self.count))

    @property
    def succeeded(self) -> bool:
        # a transfer whose ACK was lost but whose items all arrived still describes the mission
        return self.complete and self.ack in (None, MAV_MISSION_ACCEPTED)

    def describe(self) -> str:
        state = ("accepted" if self.ack == MAV_MISSION_ACCEPTED else "no ACK logged" if self.ack is None
                 else f"refused (MAV_MISSION_RESULT {self.ack})")
        return (f"{self.direction} of {len(self.items)}/{self.count} items from {self.sender[0]}:{self.sender[1]} "
                f"to {self.receiver[0]}:{self.receiver[1]}, {state}")


@dataclass
class LoggedCommand:
    """A COMMAND_LONG / COMMAND_INT in the log (both directions) and the COMMAND_ACK that answered it."""

    t: float                          # epoch seconds
    sender: tuple[int, int]
    target: tuple[int, int]
    command: int
    params: tuple[float, ...]         # param1..param7 (COMMAND_INT: x, y as sent, ints)
    kind: str = "COMMAND_LONG"
    result: int | None = None         # MAV_RESULT of the ack, None if none was logged


@dataclass
class Photo:
    """A photo the vehicle's camera reported: CAMERA_IMAGE_CAPTURED / CAMERA_FEEDBACK carry where it
    was taken (lat, lon deg, alt AMSL m); CAMERA_TRIGGER only when (position None)."""

    t: float                          # epoch seconds (the log's clock)
    source: str                       # the message (or ULog topic) it came from
    index: int
    position: tuple[float, float, float] | None = None


@dataclass
class FlightLog:
    path: str
    kind: str = "tlog"                       # "tlog" or "ulog"
    start_time: float = math.nan             # epoch seconds of the first and last record
    end_time: float = math.nan
    vehicle: tuple[int, int] | None = None   # (sysid, compid) of the autopilot
    autopilot: str | None = None             # "ardupilot" or "px4" from its HEARTBEAT
    mavlink_versions: Counter = field(default_factory=Counter)  # frames per wire version (1, 2)
    message_counts: Counter = field(default_factory=Counter)
    modes: list[ModeChange] = field(default_factory=list)
    local: Track | None = None               # LOCAL_POSITION_NED: x, y, z, vx, vy, vz (EKF origin frame)
    global_: Track | None = None             # GLOBAL_POSITION_INT: lat, lon (deg), alt (AMSL m), relative_alt, vx, vy, vz
    home: tuple[float, float, float] | None = None    # HOME_POSITION, else ArduPilot's item 0
    origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN (EKF origin of LOCAL_NED)
    transfers: list[MissionTransfer] = field(default_factory=list)
    mission: Mission | None = None           # the last mission transfer that succeeded
    setpoints: Track | None = None           # SET_POSITION_TARGET_LOCAL_NED sent to the vehicle
    targets: Track | None = None             # POSITION_TARGET_LOCAL_NED the vehicle reported
    statustext: list[tuple[float, int, str]] = field(default_factory=list)
    attitude: Track | None = None            # yaw (rad), yaw_rate (rad/s): ATTITUDE / vehicle_attitude
    truth: Track | None = None               # simulator ground truth x, y, z in the LOCAL_NED frame (PX4 SIH ULog)
    photos: list[Photo] = field(default_factory=list)   # in log order
    commands: list[LoggedCommand] = field(default_factory=list)   # COMMAND_LONG/INT, in log order
    params: dict[str, float] = field(default_factory=dict)  # the vehicle's PARAM_VALUEs (last value wins)
    warnings: list[str] = field(default_factory=list)
    segments: list[tuple[float, float, int]] = field(default_factory=list)  # (start, end, messages) per recording
    segment: int = 0
    unknown_messages: int = 0                # frames with ids outside our dialect (not decoded)

    @property
    def duration(self) -> float:
        return float(self.end_time - self.start_time) if math.isfinite(self.start_time) else 0.0

    def require_mission(self) -> Mission:
        """The logged mission, or a LogError that says why there is none."""
        if self.mission is not None:
            return self.mission
        missions = [t for t in self.transfers if t.mission_type == MAV_MISSION_TYPE_MISSION]
        if not missions:
            raise LogError(f"{self.path} contains no mission transfer (no MISSION_COUNT/MISSION_ITEM traffic); "
                           "record a log while the ground station uploads or downloads the mission.")
        last = missions[-1]
        raise LogError(f"{self.path} holds no complete mission: the last transfer was a {last.describe()}; "
                       "use a log in which the whole mission was transferred, or a mission file.")

    def flown_path(self, projection=None):
        """(t, NED positions (K, 3), source) of the flown path.

        With a projection (companion.mission.geodesy.LocalProjection or anything with to_ned(lat, lon,
        alt)), positions are in its local frame: GLOBAL_POSITION_INT is projected; LOCAL_POSITION_NED
        (preferred: it is what the controller flew) is moved from the EKF origin to it, via
        GPS_GLOBAL_ORIGIN when logged, else via the median offset to the projected global fixes.
        Without a projection, LOCAL_POSITION_NED is returned as logged (EKF-origin frame).
        """
        if self.local is not None and len(self.local):
            ned = np.column_stack([self.local["x"], self.local["y"], self.local["z"]])
            if projection is None:
                return self.local.t, ned, "LOCAL_POSITION_NED"
            offset = self._local_offset(projection, ned)
            if offset is not None:
                return self.local.t, ned + offset, "LOCAL_POSITION_NED"
        if self.global_ is not None and len(self.global_):
            if projection is None:
                raise LogError(f"{self.path} has only GLOBAL_POSITION_INT; give a projection (an origin) to get "
                               "local positions.")
            g = self.global_
            return g.t, projection.to_ned(g["lat"], g["lon"], g["alt"]), "GLOBAL_POSITION_INT"
        raise LogError(f"{self.path} has no LOCAL_POSITION_NED or GLOBAL_POSITION_INT from the vehicle; "
                       "record the log with position telemetry streaming.")

    def _local_offset(self, projection, ned):
        if self.origin is not None:
            return projection.to_ned(*self.origin)
        if self.global_ is None or len(self.global_) < 1:
            return None
        g = self.global_
        gned = projection.to_ned(g["lat"], g["lon"], g["alt"])
        # local positions interpolated at the times of the global fixes they overlap
        lt = self.local.t
        inside = (g.t >= lt[0]) & (g.t <= lt[-1])
        if not inside.any():
            return None
        at_fix = np.column_stack([np.interp(g.t[inside], lt, ned[:, k]) for k in range(3)])
        return np.median(gned[inside] - at_fix, axis=0)

    def mode_at(self, t: float) -> str | None:
        mode = None
        for m in self.modes:
            if m.t > t:
                break
            mode = m.mode
        return mode
