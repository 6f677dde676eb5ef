"""Mission actions: the items that do not move the vehicle but that the mission still asks for.

In offboard/guided the autopilot no longer executes the mission, so camera, gimbal, servo,
relay and ROI items are the companion's to send. Each one gets a place on the route: the
navigation item before it (AUTO executes a DO item when the waypoint before it is reached).
`build_route` collects them (Route.actions); the flight code turns the place into a time on
the plan's timeline and sends the command then (companion/flight/actions.py).

How each kind is carried out:
- camera / gimbal / servo / relay: sent as COMMAND_LONG with the item's seven parameters
  (camera items to a MAVLink camera component when one is heard, else to the autopilot);
- ROI (DO_SET_ROI_LOCATION, DO_SET_ROI with mode 3 = location, DO_SET_ROI_NONE): sent to
  the autopilot (COMMAND_INT for a location: the gimbal points there), and the companion's
  yaw setpoint points the vehicle at the ROI from then on (until DO_SET_ROI_NONE);
- CONDITION_YAW: not sent (in offboard the yaw is ours): the yaw setpoint turns to the
  heading (absolute, or relative to the heading at that time) and keeps it until the next
  waypoint is passed, as ArduPilot's AUTO does.

An action's `key` is (item seq, occurrence): a DO_JUMP unrolled into the route repeats its
items, and a re-plan must not send again what was already sent (matched by key).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.mission.model import MissionItem

CAMERA = {206: "DO_SET_CAM_TRIGG_DIST", 214: "DO_SET_CAM_TRIGG_INTERVAL", 203: "DO_DIGICAM_CONTROL",
          202: "DO_DIGICAM_CONFIGURE", 2000: "IMAGE_START_CAPTURE", 2001: "IMAGE_STOP_CAPTURE",
          530: "SET_CAMERA_MODE", 531: "SET_CAMERA_ZOOM", 532: "SET_CAMERA_FOCUS",
          2500: "VIDEO_START_CAPTURE", 2501: "VIDEO_STOP_CAPTURE"}
GIMBAL = {205: "DO_MOUNT_CONTROL", 204: "DO_MOUNT_CONFIGURE", 1000: "DO_GIMBAL_MANAGER_PITCHYAW"}
SERVO = {183: "DO_SET_SERVO", 181: "DO_SET_RELAY", 184: "DO_REPEAT_SERVO", 182: "DO_REPEAT_RELAY",
         211: "DO_GRIPPER"}
ROI = {195: "DO_SET_ROI_LOCATION", 201: "DO_SET_ROI", 197: "DO_SET_ROI_NONE"}
YAW = {115: "CONDITION_YAW"}
ACTION_NAMES = {**CAMERA, **GIMBAL, **SERVO, **ROI, **YAW}

ROI_MODE_NONE, ROI_MODE_LOCATION = 0, 3   # DO_SET_ROI param1 (MAV_ROI)


def kind_of(command: int) -> str | None:
    """camera | gimbal | servo | roi | yaw, or None for an item that is not an action."""
    for kind, table in (("camera", CAMERA), ("gimbal", GIMBAL), ("servo", SERVO), ("roi", ROI), ("yaw", YAW)):
        if command in table:
            return kind
    return None


@dataclass(frozen=True)
class Action:
    """One action item and its place: after the navigation target `anchor_seq` (-1: before any),
    whose NED position is `anchor` (None: at the start of the flight)."""

    item: MissionItem
    occurrence: int                  # 0 for the first pass, 1.. for unrolled DO_JUMP laps
    order: int                       # position among all the route's actions (the order AUTO runs them)
    anchor_seq: int
    anchor: np.ndarray | None
    anchor_radius: float = 2.0
    roi: np.ndarray | None = None    # NED of the ROI location (roi kind with a location)
    anchor_id: int = -1              # which route target (in flying order) the anchor is
    next_anchor: np.ndarray | None = None   # the target after it (CONDITION_YAW holds until it is passed)

    @property
    def key(self) -> tuple[int, int]:
        return (self.item.seq, self.occurrence)

    @property
    def kind(self) -> str:
        return kind_of(self.item.command) or "other"

    @property
    def name(self) -> str:
        return ACTION_NAMES.get(self.item.command, f"command {self.item.command}")

    @property
    def sent_to_vehicle(self) -> bool:
        """CONDITION_YAW is flown by our yaw setpoint, never sent."""
        return self.kind != "yaw"

    @property
    def roi_clears(self) -> bool:
        c = self.item.command
        return c == 197 or (c == 201 and int(self.item.param1) == ROI_MODE_NONE)

    def describe(self) -> str:
        lap = f", lap {self.occurrence + 1}" if self.occurrence else ""
        where = "at the start" if self.anchor_seq < 0 else f"after item {self.anchor_seq}"
        return f"item {self.item.seq} {self.name}{lap} ({where})"


def roi_supported(item: MissionItem) -> bool:
    """DO_SET_ROI modes other than none/location (next waypoint, waypoint index, target) are not flown."""
    return item.command != 201 or int(item.param1) in (ROI_MODE_NONE, ROI_MODE_LOCATION)
