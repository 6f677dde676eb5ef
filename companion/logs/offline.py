"""Planning a mission offline (no vehicle): the shared core of `companion plan` and `companion replay`.

Without a vehicle there is no EKF origin, so the route is projected about home (the
autopilot sets its origin at or near home; the choice only shifts the local frame). The
route and the trajectories come from the same code the companion flies with
(companion.mission.route.build_route, companion.flight.planning.plan_route), once per allocator.

Cost column: J (integral of |snap|^2), summed over legs, for each allocator at TVP's total
time per leg, i.e. before feasibility scaling, which is the comparison the allocators are
made for (J(a t) = a^-7 J(t), so costs at different total times do not compare).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from companion.flight.actions import Scheduled, schedule
from companion.flight.fence import fence_violation
from companion.flight.limits import DEFAULT_MARGIN, Limits, default_params, flight_limits
from companion.flight.planning import (
    ALLOCATORS,
    corridor_reserve,
    DEFAULT_CORRIDOR,
    DEFAULT_LIMITS,
    FlightPlan,
    PlanningError,
    plan_route,
)
from companion.mission.files import is_home_item
from companion.mission.geofence import Fence, FenceError, fence_from_items
from companion.mission.model import Mission
from companion.mission.route import Route, RouteError, build_route


class OfflinePlanError(ValueError):
    """The mission cannot be planned offline; the message says why and what to do."""


@dataclass
class AllocatorResult:
    allocator: str
    plan: FlightPlan | None = None
    error: str | None = None
    wall_time_s: float = math.nan  # route + plan, as measured here
    actions: list[Scheduled] = field(default_factory=list)   # the mission's actions on this plan's timeline

    @property
    def ok(self) -> bool:
        return self.plan is not None

    @property
    def segments(self) -> int:
        return sum(len(pl.trajectory.durations) for pl in self.plan.legs) if self.plan else 0

    @property
    def total_time(self) -> float:
        return self.plan.total_time if self.plan else math.nan

    @property
    def cost(self) -> float:
        return float(sum(pl.cost for pl in self.plan.legs)) if self.plan else math.nan

    @property
    def peak_speed(self) -> float:
        return max(pl.trajectory.max_speed for pl in self.plan.legs) if self.plan else math.nan

    @property
    def peak_acceleration(self) -> float:
        return max(pl.trajectory.max_acceleration for pl in self.plan.legs) if self.plan else math.nan

    @property
    def durations(self) -> np.ndarray:
        """Every segment's duration, legs one after another (after feasibility scaling)."""
        if not self.plan:
            return np.zeros(0)
        return np.concatenate([pl.trajectory.durations for pl in self.plan.legs])

    @property
    def stop_and_go_time(self) -> float:
        sg = self.plan.stop_and_go_time if self.plan else None
        return math.nan if sg is None else sg

    @property
    def corridor_deviation(self) -> float:
        dev = self.plan.corridor_deviation if self.plan else None
        return math.nan if dev is None else dev

    def row(self) -> dict:
        return {"allocator": self.allocator, "flown": self.plan.allocator_flown if self.plan else None,
                "segments": self.segments, "total_time_s": _num(self.total_time), "cost": _num(self.cost),
                "peak_speed_mps": _num(self.peak_speed), "peak_accel_mps2": _num(self.peak_acceleration),
                "plan_time_ms": _num(self.plan.planning_time_s * 1e3) if self.plan else None,
                "stop_and_go_s": _num(self.stop_and_go_time), "corridor_deviation_m": _num(self.corridor_deviation),
                "error": self.error,
                "actions": [{"seq": s.action.item.seq, "lap": s.action.occurrence, "command": s.action.item.command,
                             "name": s.action.name, "after_item": s.action.anchor_seq, "t_s": _num(s.t),
                             "ned": [float(v) for v in s.position],
                             "params": [_num(float(v)) for v in (s.action.item.param1, s.action.item.param2,
                                                                 s.action.item.param3, s.action.item.param4)]}
                            for s in self.actions]}


@dataclass
class OfflinePlan:
    mission: Mission
    route: Route
    autopilot: str
    origin: tuple[float, float, float]
    limits: Limits
    results: list[AllocatorResult] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    fence: Fence | None = None

    def actions_lines(self, allocator: str | None = None) -> list[str]:
        """One line per mission action: planned time and position on the first (or the named) good plan."""
        r = next((r for r in self.results if r.ok and (allocator is None or r.allocator == allocator)), None)
        if r is None:
            return []
        out = []
        for s in r.actions:
            it, a = s.action.item, s.action
            params = ", ".join(f"{v:g}" for v in (it.param1, it.param2, it.param3, it.param4))
            lap = f" lap {a.occurrence + 1}" if a.occurrence else ""
            where = "at the start" if a.anchor_seq < 0 else f"after item {a.anchor_seq}"
            n, e, d = s.position
            out.append(f"item {it.seq:>3} {a.name}{lap} ({params}) at {s.t:7.2f} s, N {n:7.1f} E {e:7.1f} "
                       f"alt {-d:5.1f} m ({where}; {r.allocator})")
        return out

    def result(self, allocator: str) -> AllocatorResult:
        return next(r for r in self.results if r.allocator == allocator)

    def table(self) -> str:
        """A fixed-width text table, one row per allocator."""
        head = (f"{'allocator':<16} {'segs':>4} {'T [s]':>8} {'stop&go':>8} {'ratio':>6} {'corr m':>6} {'cost J':>11} "
                f"{'v max':>6} {'a max':>6} {'plan ms':>8}  flown")
        lines = [head, "-" * (len(head) + 20)]
        for r in self.results:
            if not r.ok:
                lines.append(f"{r.allocator:<16} failed: {r.error}")
                continue
            lines.append(f"{r.allocator:<16} {r.segments:>4} {r.total_time:>8.2f} {r.stop_and_go_time:>8.2f} "
                         f"{r.total_time / r.stop_and_go_time:>6.2f} {r.corridor_deviation:>6.2f} {r.cost:>11.4g} "
                         f"{r.peak_speed:>6.2f} {r.peak_acceleration:>6.2f} {r.plan.planning_time_s * 1e3:>8.1f}  "
                         f"{r.plan.allocator_flown}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"source": self.mission.source, "items": len(self.mission), "autopilot": self.autopilot,
                "origin": list(self.origin), "limits": self.limits.describe(),
                "fence": self.fence.describe() if self.fence else None,
                "legs": len(self.route.legs), "end_action": self.route.end_action, "notes": self.notes,
                "results": [r.row() | {"durations_s": [float(x) for x in r.durations]} for r in self.results]}


def _num(v: float):
    return None if v is None or not math.isfinite(v) else float(v)


def guess_autopilot(mission: Mission) -> str:
    """'ardupilot' when item 0 is a home entry (ArduPilot keeps home there), else 'px4'."""
    return "ardupilot" if mission.items and is_home_item(mission.items[0]) else "px4"


def offline_origin(mission: Mission) -> tuple[tuple[float, float, float], str | None]:
    """(origin, note): home when known, else the first item with a position at 0 m AMSL."""
    if mission.home is not None:
        return tuple(mission.home), None
    for it in mission.items:
        if it.is_global and math.isfinite(it.x) and math.isfinite(it.y) and (it.x, it.y) != (0.0, 0.0):
            return (it.x, it.y, 0.0), ("the mission has no home position: the first item's position is used as "
                                       "home, at 0 m AMSL (relative altitudes are then above that point)")
    raise OfflinePlanError(f"{mission.source or 'the mission'} has neither a home position nor any item with a "
                           "latitude/longitude; add waypoints with positions.")


def limits_from_params(autopilot: str, params: dict[str, float] | None) -> Limits:
    """What the autopilot's AUTO mode would fly the mission at: its mission settings (PX4
    MPC_XY_CRUISE ..., ArduPilot WPNAV_*) from the log's parameters, the documented defaults
    for those the log does not hold (flight.limits)."""
    values = default_params(autopilot if autopilot in ("px4", "ardupilot") else "px4")
    values.update({k: v for k, v in (params or {}).items() if k in values})
    return flight_limits(autopilot, values, margin=DEFAULT_MARGIN)[0]


def _warm_up(name: str) -> None:
    """Load a learned allocator's model before timing it: the first call imports torch and the weights."""
    if not name.startswith("learned"):
        return
    import planner
    try:
        planner.allocate(np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0]]), None, name)
    except Exception:
        pass  # unavailable: plan_route falls back to TVP and says so


def plan_offline(mission: Mission, allocators=ALLOCATORS, *, autopilot: str | None = None,
                 limits: Limits | None = None, origin: tuple[float, float, float] | None = None,
                 corridor: float = DEFAULT_CORRIDOR) -> OfflinePlan:
    """Build the route once and plan it with every allocator; failures are kept per allocator."""
    autopilot = autopilot or guess_autopilot(mission)
    notes = []
    if origin is None:
        origin, note = offline_origin(mission)
        if note:
            notes.append(note)
    home = mission.home if mission.home is not None else origin
    if mission.home is None and not notes:
        notes.append("the mission has no home position: relative altitudes are taken above the origin")
    try:
        route = build_route(mission, origin=origin, home=home, autopilot=autopilot)
    except RouteError as e:
        raise OfflinePlanError(f"{mission.source or 'the mission'}: {e}") from None
    notes.extend(route.notes)
    if not route.legs:
        raise OfflinePlanError(f"{mission.source or 'the mission'} gives nothing to plan ({'; '.join(route.notes)}); "
                               "add waypoints before the land/RTL item.")
    limits = limits or DEFAULT_LIMITS
    fence = None
    if mission.fence:
        try:
            fence = fence_from_items(mission.fence, origin)
        except FenceError as e:
            raise OfflinePlanError(f"{mission.source or 'the mission'}: {e}") from None
    out = OfflinePlan(mission=mission, route=route, autopilot=autopilot, origin=tuple(origin), limits=limits,
                      notes=notes, fence=fence)
    for name in allocators:
        _warm_up(name)
        t0 = time.perf_counter()
        try:
            plan = plan_route(route, name, limits, corridor=corridor,   # the reserve the app keeps (no drag known)
                              corridor_reserve_m=corridor_reserve(False, autopilot))
            why = fence_violation(plan, fence, autopilot=autopilot)
            if why:
                raise PlanningError(why)   # refused as the companion would refuse it
            res = AllocatorResult(name, plan=plan, actions=schedule(plan, route))
            for n in plan.notes:
                if n not in out.notes:
                    out.notes.append(n)
        except (PlanningError, ValueError) as e:
            res = AllocatorResult(name, error=str(e))
        res.wall_time_s = time.perf_counter() - t0
        out.results.append(res)
    return out
