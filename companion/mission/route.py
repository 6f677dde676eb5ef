"""Mission items -> a route of rest-to-rest legs in local NED metres about the EKF origin.

`build_route(mission, origin=..., home=..., autopilot=...)` is the one entry point (also
used by `companion plan`). Its rules, applied in item order:

- Frames: GLOBAL (0), GLOBAL_RELATIVE_ALT (3), GLOBAL_INT (5), GLOBAL_RELATIVE_ALT_INT (6).
  x/y are lat/lon degrees (MissionItem already undid the 1e7 scaling, also for frame 3 sent
  inside MISSION_ITEM_INT as real tools do). Relative altitudes are above home. Terrain
  frames (10, 11) and local frames are refused: we have no terrain model, and a local item
  has no agreed origin.
- Positions are projected about `origin` (GPS_GLOBAL_ORIGIN, the EKF origin that LOCAL_NED is
  relative to - not home) with PX4's azimuthal equidistant projection (companion.mission.geodesy).
- ArduPilot: item 0 is home; it is skipped (noted) and used as home when none is given.
- NAV_WAYPOINT (16): param1 hold s, param2 acceptance radius m (0 -> default), param4 yaw deg
  (NaN -> None: the autopilot's heading rule; NAV_LOITER_TIME and NAV_TAKEOFF keep their param4
  the same way). Whether a heading is honoured is the autopilot's: PX4 flies it as an absolute
  heading, ArduCopter ignores it (flight/limits.HeadingRule, flight/planning.heading_goals). NAV_SPLINE_WAYPOINT (82) is flown like a waypoint (min-snap is
  already smooth). NAV_LOITER_TIME (19): hold param1 s at the point. NAV_LOITER_UNLIM (17):
  the route ends holding there. CONDITION_DELAY (112): adds its seconds to the hold at the
  previous point.
- NAV_TAKEOFF (22): a vertical leg from the ground below the takeoff point (lat/lon 0 or NaN:
  home) up to its altitude; the leg ends at rest.
- NAV_LAND (21): fly to above the land point (if it has a lat/lon), then end action "land".
  NAV_RETURN_TO_LAUNCH (20): end action "rtl". Items after either are never flown (noted).
  Otherwise the route ends with "hold".
- DO_CHANGE_SPEED (178): param1 speed type (0 air / 1 ground -> horizontal, 2 climb,
  3 descent), param2 m/s (-1: no change, -2 or 0: back to default) - applies to the legs that
  follow; a speed change starts a new leg (the speed is a per-leg limit).
- DO_JUMP (177) param1 target seq, param2 repeat count: a finite count (>= 0) is unrolled
  into the route (the loop body, its actions too, flown count more times, as PX4 and
  ArduPilot do: each jump is taken `count` times, then the mission goes on past it), within
  the waypoint cap; -1 (forever) is refused: a loop without end is not one trajectory.
- NAV_LOITER_TURNS (18): param1 turns, param3 radius (> 0 clockwise, < 0 counter-clockwise
  seen from above, as both autopilots read it) about x/y at z: route points on the circle
  (LOITER_POINTS_PER_TURN a turn) from the point nearest the previous one, around param1
  turns, back to that point; then on to the next item. Radius 0: flown as a waypoint (noted).
- NAV_LOITER_TO_ALT (31): fly to the point at the present altitude, stop, climb/descend
  there to z (two rest-to-rest legs, as a multicopter does it).
- Actions (companion.mission.actions: camera, gimbal, servo, relay, ROI, CONDITION_YAW) do
  not move the vehicle: each goes into Route.actions with its place (the navigation item
  before it). Other DO_* / CONDITION_* commands that do not move the vehicle are skipped,
  each with a note. Any other navigation command or unknown command is refused.
- Hold > 0, takeoff, loiter and land points end a leg: legs are rest to rest.
- Consecutive points closer than `merge_tol` (0.1 m) are merged into one (noted; holds add).
- More than `max_waypoints` (1000) points are refused: a companion re-plans the whole mission
  in the hand-over budget of a few tens of milliseconds, and no real mission needs more
  (split a longer one).

Refusals raise RouteError with one sentence saying which item and what to do.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from companion.mission.actions import Action, kind_of, roi_supported
from companion.mission.geodesy import LocalProjection
from companion.mission.model import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_GLOBAL_TERRAIN_ALT,
    FRAME_GLOBAL_TERRAIN_ALT_INT,
    Mission,
    MissionItem,
)

log = logging.getLogger(__name__)

NAV_WAYPOINT = 16
NAV_LOITER_UNLIM = 17
NAV_LOITER_TURNS = 18
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
NAV_LOITER_TO_ALT = 31
NAV_SPLINE_WAYPOINT = 82
CONDITION_DELAY = 112
DO_JUMP = 177
DO_CHANGE_SPEED = 178

AMSL_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_INT}
RELATIVE_FRAMES = {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT}
TERRAIN_FRAMES = {FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT}

COMMAND_NAMES = {16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 18: "NAV_LOITER_TURNS", 19: "NAV_LOITER_TIME",
                 20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND", 22: "NAV_TAKEOFF", 31: "NAV_LOITER_TO_ALT",
                 82: "NAV_SPLINE_WAYPOINT", 84: "NAV_VTOL_TAKEOFF", 85: "NAV_VTOL_LAND", 93: "NAV_DELAY",
                 112: "CONDITION_DELAY", 177: "DO_JUMP", 178: "DO_CHANGE_SPEED"}


class RouteError(ValueError):
    """The mission cannot be turned into a route; the message says which item and what to do."""


def command_name(cmd: int) -> str:
    if cmd in COMMAND_NAMES:
        return COMMAND_NAMES[cmd]
    try:
        from companion.mavlink.dialect import mavlink
        return mavlink.enums["MAV_CMD"][cmd].name.removeprefix("MAV_CMD_")
    except Exception:  # unknown to the dialect too
        return f"command {cmd}"


# Commands outside NAV_* that still move the vehicle or change the order of items: refused.
MOVING_NON_NAV = {32: "DO_FOLLOW", 33: "DO_FOLLOW_REPOSITION", 34: "DO_ORBIT", 186: "DO_CHANGE_ALTITUDE",
                  191: "DO_GO_AROUND", 192: "DO_REPOSITION", 193: "DO_PAUSE_CONTINUE",
                  224: "DO_SET_MISSION_CURRENT", 601: "DO_JUMP_TAG"}


def _moves_nothing(cmd: int) -> bool:
    """Known MAVLink commands that are not NAV_* and do not move the vehicle (camera, gimbal, servo...)."""
    if cmd in MOVING_NON_NAV:
        return False
    try:
        from companion.mavlink.dialect import mavlink
        entry = mavlink.enums["MAV_CMD"].get(cmd)
    except Exception:
        return False
    return entry is not None and not entry.name.startswith("MAV_CMD_NAV_") and cmd < 40000 \
        and not entry.name.endswith("ENUM_END")


@dataclass(frozen=True)
class Target:
    """One point the vehicle must pass (or stop at), in local NED metres."""

    position: np.ndarray          # (3,)
    seq: int                      # the mission item it came from (-1: synthetic, e.g. takeoff ground point)
    acceptance_radius: float
    hold_s: float = 0.0
    yaw_deg: float | None = None  # heading to hold at this point; None = along the track
    kind: str = "waypoint"        # waypoint | takeoff | loiter | land_approach | ground


@dataclass
class Leg:
    """Rest-to-rest piece: targets[0] is where it starts, the last target where it stops."""

    targets: list[Target]
    kind: str = "cruise"          # takeoff | cruise
    v_horizontal: float | None = None  # DO_CHANGE_SPEED limits in force on this leg
    v_up: float | None = None
    v_down: float | None = None

    @property
    def waypoints(self) -> np.ndarray:
        return np.array([t.position for t in self.targets], dtype=float)

    @property
    def hold_s(self) -> float:
        return self.targets[-1].hold_s


@dataclass
class Route:
    legs: list[Leg]
    end_action: str                       # hold | land | rtl
    origin: tuple[float, float, float]    # EKF origin lat, lon, alt AMSL
    home: tuple[float, float, float] | None
    autopilot: str
    notes: list[str] = field(default_factory=list)
    mission_id: int | None = None
    actions: list[Action] = field(default_factory=list)   # in the order AUTO would run them
    # every target (NED position, acceptance radius) in flying order, loops unrolled: an action's
    # anchor_id indexes it; its pass times place the actions on a plan's timeline
    visits: list[tuple[np.ndarray, float]] = field(default_factory=list)

    @property
    def targets(self) -> list[Target]:
        """Every target once (a leg's first target is the previous leg's last)."""
        out: list[Target] = []
        for i, leg in enumerate(self.legs):
            out.extend(leg.targets if i == 0 else leg.targets[1:])
        return out

    def without_takeoff(self) -> "Route":
        """The route after its takeoff leg (ArduPilot flies the takeoff itself, MAV_CMD_NAV_TAKEOFF)."""
        legs = self.legs[1:] if self.legs and self.legs[0].kind == "takeoff" else list(self.legs)
        return Route(legs, self.end_action, self.origin, self.home, self.autopilot, list(self.notes), self.mission_id,
                     list(self.actions), list(self.visits))

    def from_item(self, seq: int) -> "Route":
        """The route flown from mission item `seq` on, as AUTO flies it after a set-current: the
        targets of earlier items are dropped (the vehicle goes straight to the first one left),
        so are the actions of earlier items; an action left whose anchor was dropped is due at
        the start. A takeoff leg before `seq` goes too."""
        legs: list[Leg] = []
        for leg in self.legs:
            kept = list(leg.targets) if legs else [t for t in leg.targets if t.seq >= seq]
            if kept:
                legs.append(Leg(kept, leg.kind, leg.v_horizontal, leg.v_up, leg.v_down))
        if not legs:
            raise RouteError(f"the mission has no navigation item at or after item {seq}; choose an earlier item.")
        acts = [a if a.anchor_seq >= seq else replace(a, anchor_id=-1, anchor_seq=-1)
                for a in self.actions if a.item.seq >= seq]
        return Route(legs, self.end_action, self.origin, self.home, self.autopilot, list(self.notes), self.mission_id,
                     acts, list(self.visits))

    @property
    def takeoff_altitude(self) -> float | None:
        """Metres above the takeoff leg's start, if the route starts with a takeoff."""
        if self.legs and self.legs[0].kind == "takeoff":
            w = self.legs[0].waypoints
            return float(w[0, 2] - w[-1, 2])
        return None


def polyline_distance(points, waypoints, radii=None) -> np.ndarray:
    """Distance of each point (n, 3) from the drawn polyline through `waypoints` (nearest
    segment); 0 inside any waypoint's acceptance sphere (`radii`, one per waypoint) - how far a
    path (planned or flown) strays from the lines the ground station shows."""
    p = np.asarray(points, float).reshape(-1, 3)
    w = np.asarray(waypoints, float).reshape(-1, 3)
    if len(w) == 1:
        dist = np.linalg.norm(p - w[0], axis=1)
    else:
        a, d = w[:-1], np.diff(w, axis=0)
        L2 = np.maximum((d * d).sum(axis=1), 1e-12)
        dist = np.empty(len(p))
        for k in range(0, len(p), 4096):       # chunks bound the (points x segments) temporaries
            q = p[k:k + 4096]
            u = np.clip(((q[:, None, :] - a[None]) * d[None]).sum(axis=2) / L2, 0.0, 1.0)
            dist[k:k + 4096] = np.linalg.norm(q[:, None, :] - (a[None] + u[..., None] * d[None]), axis=2).min(axis=1)
    if radii is not None:
        r = np.asarray(radii, float).reshape(-1)
        for k in range(0, len(p), 4096):
            q = p[k:k + 4096]
            inside = (np.linalg.norm(q[:, None, :] - w[None], axis=2) <= r[None]).any(axis=1)
            dist[k:k + 4096][inside] = 0.0
    return dist


def flown_deviation(points, waypoints, radii) -> float | None:
    """Farthest a flown track (positions in time order) was from the drawn lines, outside the
    acceptance spheres, from entering the first waypoint's sphere to entering the last's, each
    entered in turn (to the track's end where it stopped short; None: it never reached the first)."""
    p = np.asarray(points, float).reshape(-1, 3)
    w = np.asarray(waypoints, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    if not len(p) or not len(w):
        return None
    # the spheres are entered in flying order (a loop passes a corner more than once)
    k, entries = 0, []
    for q, rq in zip(w, r):
        near = np.flatnonzero(np.linalg.norm(p[k:] - q, axis=1) <= rq)
        if not len(near):
            break
        k += int(near[0])
        entries.append(k)
    if not entries:
        return None
    k0, k1 = entries[0], (entries[-1] if len(entries) == len(w) and len(w) > 1 else len(p) - 1)
    return float(polyline_distance(p[k0:k1 + 1], w, r).max())


def _finite(*vals) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals)


LOITER_POINTS_PER_TURN = 12
NAV_COMMANDS = (NAV_WAYPOINT, NAV_SPLINE_WAYPOINT, NAV_LOITER_TIME, NAV_LOITER_TURNS, NAV_LOITER_TO_ALT)


def unroll_jumps(items: list[MissionItem], max_waypoints: int) -> list[tuple[MissionItem, int]]:
    """The items in the order AUTO runs them, DO_JUMPs taken: [(item, occurrence)].

    Each DO_JUMP is taken param2 times (its own counter, never reset, as PX4 and ArduPilot
    count), then the mission goes on past it; occurrence counts the earlier runs of an item.
    """
    index = {it.seq: i for i, it in enumerate(items)}
    jumps_done: dict[int, int] = {}
    seen: dict[int, int] = {}
    out: list[tuple[MissionItem, int]] = []
    n_nav, i = 0, 0
    # a loop of jumps without waypoints still ends: each jump's counter only grows
    limit = len(items) * (max_waypoints + 2)
    while i < len(items):
        it = items[i]
        if it.command == DO_JUMP:
            name = f"item {it.seq} (DO_JUMP)"
            count = int(it.param2) if _finite(it.param2) else -1
            target = int(it.param1) if _finite(it.param1) else -1
            if count < 0:
                raise RouteError(f"{name} makes the mission loop forever (repeat count {count}), which cannot be "
                                 "flown as one trajectory; give the jump a finite repeat count or remove it.")
            if target not in index:
                raise RouteError(f"{name} jumps to item {target}, which is not in the mission; fix the jump target.")
            done = jumps_done.get(it.seq, 0)
            if done < count:
                jumps_done[it.seq] = done + 1
                i = index[target]
            else:
                i += 1
            if len(out) > limit:
                raise RouteError(f"{name}'s loops do not end within {limit} items; simplify the jumps.")
            continue
        occ = seen.get(it.seq, 0)
        seen[it.seq] = occ + 1
        out.append((it, occ))
        if it.command in NAV_COMMANDS:
            n_nav += 1
            if n_nav > max_waypoints:
                raise RouteError(f"with its DO_JUMP loops unrolled the mission has more than {max_waypoints} "
                                 "waypoints, more than this app plans at once; lower the repeat counts or split "
                                 "the mission.")
        i += 1
    return out


def build_route(mission: Mission | list[MissionItem], *, origin: tuple[float, float, float],
                home: tuple[float, float, float] | None = None, autopilot: str = "px4",
                default_acceptance_radius: float = 2.0, merge_tol: float = 0.1,
                max_distance_m: float = 50_000.0, max_waypoints: int = 1000) -> Route:
    """Turn mission items into a Route (see the module docstring for every rule).

    origin: GPS_GLOBAL_ORIGIN (lat, lon deg, alt AMSL m) - LOCAL_NED's zero.
    home: HOME_POSITION (lat, lon, alt AMSL) - what relative altitudes are relative to.
    autopilot: "px4" or "ardupilot" (ArduPilot's item 0 is home).
    """
    if autopilot not in ("px4", "ardupilot"):
        raise RouteError(f"unknown autopilot {autopilot!r}; use 'px4' or 'ardupilot'.")
    items = list(mission.items if isinstance(mission, Mission) else mission)
    if home is None and isinstance(mission, Mission):
        home = mission.home
    mission_id = mission.mission_id if isinstance(mission, Mission) else None
    if origin is None or not _finite(*origin):
        raise RouteError("the EKF origin (GPS_GLOBAL_ORIGIN) is unknown; wait for the autopilot's GPS fix and retry.")
    proj = LocalProjection(*origin)
    notes: list[str] = []

    def note(msg: str) -> None:
        notes.append(msg)
        log.info(msg)

    if autopilot == "ardupilot" and items and items[0].seq == 0:
        home_item = items[0]
        if home is None and home_item.is_global and _finite(home_item.x, home_item.y, home_item.z) \
                and (home_item.x, home_item.y) != (0.0, 0.0):
            home = (home_item.x, home_item.y, home_item.z)
        note("item 0 is ArduPilot's home position, not a waypoint: skipped")
        items = items[1:]
    if not items:
        raise RouteError("the mission has no items to fly; upload a mission with at least one waypoint.")
    n_nav = sum(1 for it in items if it.command in NAV_COMMANDS)
    if n_nav > max_waypoints:
        raise RouteError(f"the mission has {n_nav} waypoints, more than the {max_waypoints} this app plans at once; "
                         "split it into shorter missions.")
    flown = unroll_jumps(items, max_waypoints)
    if any(occ for _, occ in flown):
        laps = max(occ for _, occ in flown) + 1
        note(f"DO_JUMP loops unrolled: {len(flown)} items flown ({laps} passes of the longest loop)")

    def position(it: MissionItem, *, allow_here: bool = False) -> np.ndarray | None:
        """NED of an item; None where lat/lon 0/NaN means 'where the vehicle is' (allow_here)."""
        name = f"item {it.seq} ({command_name(it.command)})"
        if it.frame in TERRAIN_FRAMES:
            raise RouteError(f"{name} uses a terrain-following altitude frame ({it.frame}), which this app cannot "
                             "fly; use relative (3) or AMSL (0) altitudes.")
        if it.frame not in AMSL_FRAMES | RELATIVE_FRAMES:
            raise RouteError(f"{name} is in frame {it.frame}; only global frames 0, 3, 5, 6 can be flown - "
                             "re-plan it with absolute or relative altitudes.")
        no_xy = not _finite(it.x, it.y) or (it.x == 0.0 and it.y == 0.0)
        if no_xy and not allow_here:
            raise RouteError(f"{name} has no latitude/longitude; give every waypoint a position.")
        if not no_xy and not (-90.0 <= it.x <= 90.0 and -180.0 <= it.y <= 180.0):
            raise RouteError(f"{name} has latitude {it.x!r}, longitude {it.y!r} outside +-90/+-180 degrees; "
                             "fix the mission.")
        if not _finite(it.z):
            raise RouteError(f"{name} has no altitude (NaN); give it an altitude.")
        if it.frame in RELATIVE_FRAMES:
            if home is None or not _finite(*home):
                raise RouteError(f"{name} has an altitude relative to home, but home is unknown; wait for "
                                 "HOME_POSITION or use AMSL altitudes.")
            alt = home[2] + it.z
        else:
            alt = it.z
        if no_xy:
            return None
        p = proj.to_ned(it.x, it.y, alt)
        dist = float(np.linalg.norm(p))
        if dist > max_distance_m:
            raise RouteError(f"{name} is {dist / 1000:.1f} km from the EKF origin; a mission must stay within "
                             f"{max_distance_m / 1000:.0f} km - check its coordinates.")
        return p

    def altitude_ned(it: MissionItem) -> float:
        alt = (home[2] + it.z) if it.frame in RELATIVE_FRAMES else it.z
        return -(alt - origin[2])

    def radius(it: MissionItem) -> float:
        r = it.param2
        return float(r) if _finite(r) and r > 0 else default_acceptance_radius

    home_ned = proj.to_ned(*home) if home is not None and _finite(*home) else None
    legs: list[Leg] = []
    current: list[Target] = []
    speed = {"v_horizontal": None, "v_up": None, "v_down": None}
    leg_speed = dict(speed)
    end_action = "hold"

    def close_leg(kind: str = "cruise") -> None:
        nonlocal current, leg_speed
        if len(current) >= 2 or (len(current) == 1 and not legs and current[0].kind != "ground"):
            legs.append(Leg(current, kind, **leg_speed))  # a lone first point: flown from where the vehicle is
        last = current[-1] if current else None
        current = [Target(last.position, last.seq, last.acceptance_radius, 0.0, last.yaw_deg, last.kind)] if last else []
        leg_speed = dict(speed)

    def add(t: Target) -> None:
        if current and np.linalg.norm(t.position - current[-1].position) <= merge_tol:
            prev = current[-1]
            note(f"item {t.seq} is at the same place as item {prev.seq}: merged into one point")
            current[-1] = Target(prev.position, prev.seq, min(prev.acceptance_radius, t.acceptance_radius),
                                 prev.hold_s + t.hold_s, t.yaw_deg if t.yaw_deg is not None else prev.yaw_deg,
                                 prev.kind if prev.kind != "ground" else t.kind)
            return
        current.append(t)

    actions: list[Action] = []
    last_target: list[Target | None] = [None]  # where the vehicle last was (an action's place)
    visited: list[tuple[np.ndarray, float]] = []   # every target (position, radius), in flying order

    def visit() -> None:
        """The last target added is where the vehicle now is (merged points are one visit)."""
        t = last_target[0] = current[-1]
        if not visited or np.linalg.norm(visited[-1][0] - t.position) > merge_tol:
            visited.append((t.position.copy(), t.acceptance_radius))

    def add_action(it: MissionItem, occ: int) -> None:
        anchor = last_target[0]
        roi = None
        if kind_of(it.command) == "roi" and it.command != 197 and not (it.command == 201 and int(it.param1) == 0):
            roi = position(it)
        actions.append(Action(it, occ, len(actions), anchor.seq if anchor else -1,
                              None if anchor is None else anchor.position.copy(),
                              anchor.acceptance_radius if anchor else default_acceptance_radius, roi,
                              len(visited) - 1))

    def loiter_turns(it: MissionItem, centre: np.ndarray) -> None:
        turns = float(it.param1) if _finite(it.param1) and it.param1 > 0 else 1.0
        r = float(it.param3) if _finite(it.param3) else 0.0
        if abs(r) < 0.5:
            note(f"item {it.seq} (NAV_LOITER_TURNS) has no radius: flown as a waypoint at its centre")
            add(Target(centre, it.seq, default_acceptance_radius, 0.0, None, "waypoint"))
            return
        prev = current[-1].position if current else centre + np.array([abs(r), 0.0, 0.0])
        d = prev[:2] - centre[:2]
        a0 = math.atan2(d[1], d[0]) if np.linalg.norm(d) > 1e-6 else 0.0
        sign = 1.0 if r > 0 else -1.0     # NED: increasing atan2(east, north) is clockwise from above
        n = max(3, int(math.ceil(turns * LOITER_POINTS_PER_TURN)))
        for k in range(n + 1):
            a = a0 + sign * 2.0 * math.pi * turns * k / n
            p = np.array([centre[0] + abs(r) * math.cos(a), centre[1] + abs(r) * math.sin(a), centre[2]])
            add(Target(p, it.seq, default_acceptance_radius, 0.0, None, "loiter"))
            visit()   # every point on the circle: an action after the turns waits for the last one

    finished_at = None
    for it, occ in flown:
        cmd = it.command
        name = f"item {it.seq} ({command_name(cmd)})"
        if cmd == NAV_LOITER_TURNS:
            loiter_turns(it, position(it))
            visit()
            continue
        if cmd == NAV_LOITER_TO_ALT:
            p = position(it)
            if current:
                add(Target(np.array([p[0], p[1], current[-1].position[2]]), it.seq, default_acceptance_radius,
                           0.0, None, "loiter"))
                close_leg()
            add(Target(p, it.seq, default_acceptance_radius, 0.0, None, "loiter"))
            close_leg()
            visit()
            continue
        if kind_of(cmd) is not None:
            if kind_of(cmd) == "roi" and not roi_supported(it):
                note(f"{name} uses ROI mode {int(it.param1)}; only a location ROI or none is flown: skipped")
            else:
                add_action(it, occ)
            continue
        if cmd in (NAV_WAYPOINT, NAV_SPLINE_WAYPOINT, NAV_LOITER_TIME, NAV_LOITER_UNLIM):
            p = position(it)
            hold = 0.0
            if cmd == NAV_WAYPOINT and _finite(it.param1) and it.param1 > 0:
                hold = float(it.param1)
            if cmd == NAV_LOITER_TIME:
                hold = float(it.param1) if _finite(it.param1) and it.param1 > 0 else 0.0
            yaw = float(it.param4) if cmd in (NAV_WAYPOINT, NAV_LOITER_TIME) and _finite(it.param4) else None
            kind = "loiter" if cmd in (NAV_LOITER_TIME, NAV_LOITER_UNLIM) else "waypoint"
            add(Target(p, it.seq, radius(it) if cmd != NAV_LOITER_TIME else default_acceptance_radius, hold, yaw, kind))
            visit()
            if cmd == NAV_LOITER_UNLIM:
                end_action = "hold"
                finished_at = it
                break
            if current[-1].hold_s > 0:
                close_leg()
        elif cmd == NAV_TAKEOFF:
            if current or legs:
                raise RouteError(f"{name} comes after other waypoints; a takeoff must be the first "
                                 "navigation item - move it to the start.")
            p = position(it, allow_here=True)
            if p is None:
                if home_ned is None:
                    raise RouteError(f"{name} has no latitude/longitude and home is unknown; give the takeoff "
                                     "a position or wait for HOME_POSITION.")
                p = np.array([home_ned[0], home_ned[1], altitude_ned(it)])
            ground_d = home_ned[2] if home_ned is not None else 0.0
            if ground_d - p[2] <= merge_tol:
                raise RouteError(f"{name} climbs to {it.z:g} m, not above the ground; give it a takeoff altitude.")
            current = [Target(np.array([p[0], p[1], ground_d]), -1, default_acceptance_radius, 0.0, None, "ground")]
            current.append(Target(p, it.seq, default_acceptance_radius, 0.0,
                                  float(it.param4) if _finite(it.param4) else None, "takeoff"))
            visit()
            close_leg("takeoff")
        elif cmd == NAV_LAND:
            p = position(it, allow_here=True)
            if p is not None and current:
                approach = np.array([p[0], p[1], current[-1].position[2]])
                add(Target(approach, it.seq, default_acceptance_radius, 0.0, None, "land_approach"))
            end_action = "land"
            finished_at = it
            break
        elif cmd == NAV_RETURN_TO_LAUNCH:
            end_action = "rtl"
            finished_at = it
            break
        elif cmd == CONDITION_DELAY:
            if current:
                prev = current[-1]
                current[-1] = Target(prev.position, prev.seq, prev.acceptance_radius,
                                     prev.hold_s + max(0.0, float(it.param1) if _finite(it.param1) else 0.0),
                                     prev.yaw_deg, prev.kind)
                close_leg()
            else:
                note(f"{name} before any waypoint: skipped")
        elif cmd == DO_CHANGE_SPEED:
            kind = int(it.param1) if _finite(it.param1) else 1
            key = {0: "v_horizontal", 1: "v_horizontal", 2: "v_up", 3: "v_down"}.get(kind)
            if key is None:
                note(f"{name} has speed type {kind}, which is not a multicopter speed: skipped")
                continue
            v = float(it.param2) if _finite(it.param2) else -1.0
            if v == -1.0:
                continue
            speed[key] = v if v > 0 else None  # -2 / 0: back to the default
            if current and len(current) >= 2:
                close_leg()  # the new speed applies from here: this point becomes a stop
            else:
                leg_speed = dict(speed)
        elif cmd in MOVING_NON_NAV:
            raise RouteError(f"{name} changes the path or the item order while flying, which this app cannot "
                             "plan ahead; remove it from the mission.")
        elif _moves_nothing(cmd):
            note(f"{name} does not move the vehicle: skipped (this app flies only the path)")
        else:
            raise RouteError(f"{name} is not supported by this app; use waypoints, takeoff, loiter-time, "
                             "land or return-to-launch items.")
    if finished_at is not None:
        rest = [i for i in items if i.seq > finished_at.seq]
        if rest:
            note(f"items {rest[0].seq}..{rest[-1].seq} come after {command_name(finished_at.command)} "
                 "and are never flown")
    close_leg()
    if not legs and end_action == "hold":
        raise RouteError("the mission has no waypoints to fly; add at least one waypoint.")
    if not legs:
        note(f"the mission has no waypoints before {end_action.upper()}: nothing to plan")
    actions = [replace(a, next_anchor=visited[a.anchor_id + 1][0] if a.anchor_id + 1 < len(visited) else None)
               for a in actions]
    return Route(legs, end_action, tuple(origin), home, autopilot, notes, mission_id, actions, visited)
