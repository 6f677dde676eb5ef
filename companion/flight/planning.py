"""Route -> FlightPlan: one min-snap trajectory per rest-to-rest leg, within the limits.

`plan_route(route, allocator="tvp", limits=Limits(...), start=None)` (also used by
`companion plan`):

1. per leg, durations from planner.allocate(method=allocator) at TVP's total time;
2. planner.min_snap through the leg's waypoints (rest to rest);
3. planner.scale_to_limits with the horizontal bounds on the norm over north/east and the
   vertical ones per direction (NED down = +z: descent speed bounds +z velocity, climb
   speed -z), so a long descent is planned at the autopilot's descent speed, not at the
   horizontal speed.

Learned allocators: when "learned" or "learned+refine" is asked for, the leg is also
allocated by TVP and the cost J of both (same total time) compared; the cheaper one is
flown and `PlannedLeg.allocator_flown` says which. If the learned method is not installed
or fails, the leg is planned with TVP instead and a note says so (the flight never waits
for, or depends on, the learned model).

A FlightPlan is a timeline: leg 0, its hold, leg 1, ... `plan.state(t)` gives position,
velocity, acceleration and the phase at time t; `plan.sample(rate)` samples it all.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

import planner
from companion.flight.limits import HeadingRule, Limits, heading_rule
from companion.mission.geodesy import LocalProjection
from companion.mission.route import Leg, Route, Target, polyline_distance
from planner.heading import HeadingProfile, YawLimits, plan_heading, turn_share, turn_share_time, turn_time, wrap_pi
from planner.verify import LIMIT_NAMES, limit_peaks

log = logging.getLogger(__name__)

LEARNED = ("learned", "learned+refine")
FALLBACK = "tvp"
TIMEOPT = "timeopt"
TIMEOPT_START = "learned"  # timeopt starts from the learned model (planner's start provider), else hand-made
# timeopt's weight of time against snap (J + rho T): 30, not plan_leg's 1000. With the drag
# feed-forward the vehicle flies the plan's own jerk (the demo: 1.48 m/s^3 RMS planned, 1.50
# flown, AUTO 1.34); at 30 the plan is 1.19 for +0.4 s first to last (bench/heading.py: jerk RMS
# and time for rho 1000 / 60 / 30 / 10 in the README)
TIMEOPT_RHO = 30.0
# timeopt: the time-optimal corridor planner (planner.plan_leg): what a mission is flown with.
# The others: the seed paper's fixed-total-time snap allocation, then one time factor per leg.
ALLOCATORS = (TIMEOPT, "learned", "learned+refine", "optimal", "bgd", "tvp")
DEFAULT_LIMITS = Limits(v_horizontal=5.0, v_up=2.5, v_down=1.5, a_horizontal=2.5, a_up=2.0, a_down=1.5)
DEFAULT_CORRIDOR = 2.0  # m either side of the drawn lines (outside the acceptance spheres)
# The plan passes each waypoint within this share of its acceptance radius: the autopilot lags
# its setpoint (PX4: ~1.5 m RMS at cruise in the calibrated simulator, 1.77 m on the real SITL
# log) and a lagging vehicle cuts a corner inside the planned one, so a plan that used the whole
# sphere was flown 2.4 m past a 2 m waypoint (sim_tests, realistic vehicle).
ACCEPTANCE_SHARE = 0.5
# Likewise the corridor: the plan keeps a reserve of it for what the vehicle adds to the plan's
# distance from the lines (ground truth), sized from the measurements (bench/heading.py):
# - the lag and overshoot round corners, flown minus planned in the calibrated simulator (shared
#   survey, demo mission): 0.99 m with PX4's velocity integrator carrying the drag, 0.16 m with
#   the drag feed-forward (streamer.drag_ff) - LAG_RESERVE_M;
# - the estimate the autopilot tracks against the truth: at most 0.62 / 0.87 m on the shared real
#   SITL logs (companion / AUTO flight; the simulator's estimator wanders 3 cm) - ESTIMATE_RESERVE_M.
# ArduPilot's position controller takes the setpoint's velocity and acceleration as feed-forward:
# on ArduPilot SITL (WPNAV defaults, 10 m/s) it flew 0.30 m off the lines at most where the plan
# itself went 0.47 m, every waypoint passed within 0.04-0.18 m of the plan's point - the lag
# reserve of the drag-compensated case, not PX4's.
LAG_RESERVE_M = {False: 1.0, True: 0.3}
ESTIMATE_RESERVE_M = 0.9
CORRIDOR_RESERVE_M = LAG_RESERVE_M[False] + ESTIMATE_RESERVE_M   # drag not compensated: the safe default
MIN_PLANNING_SHARE = 0.25   # the planner always gets at least this share of the corridor


def corridor_reserve(drag_compensated: bool, autopilot: str | None = None) -> float:
    """The reserve (m) the plan leaves the vehicle (see LAG_RESERVE_M, ESTIMATE_RESERVE_M)."""
    return LAG_RESERVE_M[bool(drag_compensated) or autopilot == "ardupilot"] + ESTIMATE_RESERVE_M


def planning_corridor(corridor: float, reserve: float = CORRIDOR_RESERVE_M) -> float:
    """The corridor the planner is given for the user's `corridor`, `reserve` kept for the vehicle."""
    return max(MIN_PLANNING_SHARE * corridor, corridor - reserve)


class PlanningError(ValueError):
    """A route that cannot be planned; the message says why and what to do."""


class HandOverError(PlanningError):
    """No plan from this moving state (it cannot be braked within the limits): a later state of
    the plan being flown may do."""


@dataclass
class PlannedLeg:
    leg: Leg
    trajectory: planner.Trajectory
    allocator_asked: str
    allocator_flown: str
    cost: float                     # J of the flown allocation at the allocation's total time
    tvp_cost: float | None = None   # J of TVP at the same total time (learned only)
    t_start: float = 0.0            # on the plan's timeline
    hold_s: float = 0.0
    stop_and_go_s: float | None = None     # the drawn lines flown stopping at every point, same limits
    corridor_deviation: float | None = None  # max distance from the drawn lines outside acceptance spheres
    start: str | None = None              # timeopt: the optimiser's start (learned, or hand-made and why)
    iterations: int | None = None         # timeopt: L-BFGS-B iterations (convergence stop, capped)
    solve_ms: float | None = None         # timeopt: plan_leg's time, the learned start's inference included

    def target_breaks(self) -> list[float]:
        """Trajectory time at which each of the leg's targets is passed (its break point)."""
        br = self.trajectory.breaks
        seg = getattr(getattr(self.trajectory, "report", None), "piece_segment", None)
        if seg is None:  # one polynomial per drawn segment
            return [float(br[j]) for j in range(len(self.leg.targets))]
        seg = np.asarray(seg)
        out = [0.0]
        for j in range(1, len(self.leg.targets)):
            last_piece = np.flatnonzero(seg == j - 1)
            out.append(float(br[last_piece[-1] + 1]) if len(last_piece) else float(br[-1]))
        return out

    @property
    def t_end(self) -> float:
        return self.t_start + self.trajectory.total_time


@dataclass
class PlanState:
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    leg: int          # index into plan.legs
    phase: str        # "moving" | "holding" | "done"
    yaw_deg: float | None = None  # the item's yaw while holding at a point that sets one
    yaw: float | None = None      # the planned heading (rad, NED) and its rate (rad/s), when planned
    yaw_rate: float = 0.0


@dataclass
class FlightPlan:
    legs: list[PlannedLeg]
    end_action: str
    allocator: str                    # the one asked for
    planning_time_s: float
    limits: Limits
    notes: list[str] = field(default_factory=list)
    mission_id: int | None = None
    heading: HeadingProfile | None = None     # the heading planned with the path (attach_heading)
    heading_rule: HeadingRule | None = None

    @property
    def total_time(self) -> float:
        return self.legs[-1].t_end + self.legs[-1].hold_s if self.legs else 0.0

    @property
    def allocator_flown(self) -> str:
        """e.g. "learned" or "learned on 2 legs, tvp on 1" or "tvp (learned unavailable)"."""
        counts: dict[str, int] = {}
        unavailable = next((pl.allocator_flown for pl in self.legs if "unavailable" in pl.allocator_flown), None)
        # a one-segment leg (a takeoff, a hand-over brake) has nothing to allocate: it does not count
        choosing = [pl for pl in self.legs if pl.leg.kind != "brake" and len(pl.trajectory.durations) > 1]
        for pl in choosing or [pl for pl in self.legs if pl.leg.kind != "brake"]:
            name = unavailable if unavailable and pl.allocator_flown == "tvp" else pl.allocator_flown
            counts[name] = counts.get(name, 0) + 1
        if len(counts) == 1:
            return next(iter(counts))
        return ", ".join(f"{k} on {v} leg{'s' if v > 1 else ''}" for k, v in counts.items())

    @property
    def targets(self) -> list[Target]:
        out: list[Target] = []
        for i, pl in enumerate(self.legs):
            out.extend(pl.leg.targets if i == 0 else pl.leg.targets[1:])
        return out

    def target_times(self) -> list[tuple[Target, float]]:
        """(target, time it is planned to be reached) for every target once."""
        out = []
        for i, pl in enumerate(self.legs):
            for j, (tg, tb) in enumerate(zip(pl.leg.targets, pl.target_breaks())):
                if i > 0 and j == 0:
                    continue
                out.append((tg, pl.t_start + tb))
        return out

    @property
    def stop_and_go_time(self) -> float | None:
        """The same route flown on the drawn lines stopping at every point (holds included)."""
        vals = [pl.stop_and_go_s for pl in self.legs if pl.leg.kind != "brake"]
        if not vals or any(v is None for v in vals):
            return None
        return float(sum(vals) + sum(pl.hold_s for pl in self.legs))

    @property
    def corridor_deviation(self) -> float | None:
        vals = [pl.corridor_deviation for pl in self.legs if pl.corridor_deviation is not None]
        return max(vals) if vals else None

    def state(self, t: float) -> PlanState:
        """Setpoint at plan time t (clipped to [0, total_time]), with the planned heading."""
        s = self._path_state(t)
        if self.heading is not None:
            tt = min(max(t, 0.0), max(self.total_time, self.heading.end_time))
            s.yaw, s.yaw_rate = float(wrap_pi(self.heading(tt))), float(self.heading(tt, 1))
        return s

    def heading_state(self, t: float) -> tuple[float, float, float] | None:
        """(heading, rate, acceleration) planned at time t (None: no heading planned)."""
        return None if self.heading is None else self.heading.state(max(t, 0.0))

    def _path_state(self, t: float) -> PlanState:
        if not self.legs:
            raise PlanningError("the plan has no legs")
        if t >= self.total_time:
            pl = self.legs[-1]
            z = np.zeros(3)
            return PlanState(pl.trajectory.waypoints[-1].astype(float), z, z.copy(), len(self.legs) - 1, "done",
                             pl.leg.targets[-1].yaw_deg)
        t = max(t, 0.0)
        for i, pl in enumerate(self.legs):
            if t <= pl.t_end + pl.hold_s or i == len(self.legs) - 1:
                tau = t - pl.t_start
                traj = pl.trajectory
                if tau >= traj.total_time:
                    p = traj.waypoints[-1].astype(float)
                    z = np.zeros(3)
                    return PlanState(p, z, z.copy(), i, "holding", pl.leg.targets[-1].yaw_deg)
                return PlanState(np.asarray(traj(tau)), np.asarray(traj(tau, 1)), np.asarray(traj(tau, 2)), i, "moving")
        raise AssertionError("unreachable")

    def sample(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, position, velocity, acceleration) over the whole timeline at rate_hz."""
        if not self.legs:
            raise PlanningError("the plan has no legs")
        n = int(math.floor(self.total_time * rate_hz)) + 1
        t = np.arange(n) / rate_hz
        out = [np.zeros((n, 3)) for _ in range(3)]
        # what _path_state gives instant by instant, a leg at a time: each instant belongs to the
        # first leg whose end (hold included) it does not pass; after a leg's polynomial, its hold
        rest = np.ones(n, bool)
        for i, pl in enumerate(self.legs):
            mine = rest & (t <= pl.t_end + pl.hold_s) if i < len(self.legs) - 1 else rest.copy()
            rest &= ~mine
            idx = np.flatnonzero(mine)
            tau = t[idx] - pl.t_start
            traj = pl.trajectory
            moving = tau < traj.total_time
            for k in range(3):
                out[k][idx[moving]] = np.asarray(traj(tau[moving], k))
            out[0][idx[~moving]] = traj.waypoints[-1]
        done = t >= self.total_time
        out[0][done] = self.legs[-1].trajectory.waypoints[-1]
        out[1][done] = out[2][done] = 0.0
        return (t, *out)

    def summary(self) -> str:
        return (f"{len(self.targets)} points in {len(self.legs)} leg(s), {self.total_time:.1f} s, planned in "
                f"{self.planning_time_s * 1e3:.1f} ms with {self.allocator_flown}")

    def heading_line(self) -> str:
        """The heading rule in force and the planned turn rate, for the status line."""
        if self.heading is None or self.heading_rule is None:
            return "heading: not planned"
        rate, acc = self.heading.peaks()
        return (f"heading {self.heading_rule.describe()}; planned turns up to {math.degrees(rate):.0f} deg/s, "
                f"{math.degrees(acc):.0f} deg/s^2")

    def figures(self) -> str:
        """The pilot's figures: against stop-and-go on the drawn lines, and the corridor."""
        sg, dev = self.stop_and_go_time, self.corridor_deviation
        parts = []
        if sg:
            parts.append(f"{self.total_time / sg:.2f}x stop-and-go {sg:.1f} s")
        if dev is not None:
            parts.append(f"{dev:.1f} m off the drawn lines at most")
        return ", ".join(parts)


def _leg_limits(leg: Leg, limits: Limits, ceiling: Limits | None = None) -> Limits:
    """The plan's limits with this leg's DO_CHANGE_SPEED in place of the mission speed: up to the
    ceiling (margin x the hard maxima) when one is given, else never above the plan's limits."""
    change = Limits(v_horizontal=leg.v_horizontal, v_up=leg.v_up, v_down=leg.v_down,
                    sources={k: "DO_CHANGE_SPEED" for k in ("v_horizontal", "v_up", "v_down")
                             if getattr(leg, k) is not None})
    if ceiling is None:
        return limits.combine(change)
    return limits.override(change.capped(ceiling))


def _limit_args(lim: Limits) -> dict:
    vertical = planner.AxisLimit(axis=2, v_pos=lim.v_down, v_neg=lim.v_up, a_pos=lim.a_down, a_neg=lim.a_up)
    has_vertical = any(v is not None for v in (lim.v_down, lim.v_up, lim.a_down, lim.a_up))
    return dict(vmax=lim.v_horizontal, amax=lim.a_horizontal, jmax=lim.jerk, axes=(0, 1),
                axis_limits=(vertical,) if has_vertical else ())


def _scale(traj: planner.Trajectory, lim: Limits) -> planner.Trajectory:
    return planner.scale_to_limits(traj, **_limit_args(lim))


def _peak_ratio(traj: planner.Trajectory, lim: Limits) -> float:
    """The largest peak / limit of the limits set (1 is at a limit), from the planner's exact
    peaks (bounds first, roots only where needed; with BRAKE_BISECTIONS a brake took 13 ms where
    limit_ratios and 10 bisections took 42). The jerk is the 3-D norm, as the planner's, where
    limit_ratios took the horizontal one here."""
    pk = limit_peaks(traj)
    r = max((pk[k] / getattr(lim, k) for k in LIMIT_NAMES if getattr(lim, k) is not None), default=0.0)
    return r if math.isfinite(r) else math.inf


BRAKE_SLACK = 1.3  # a hand-over state on a time-optimal plan sits at its limits
BRAKE_BISECTIONS = 6   # the brake's T to 0.8 % after the 1.5x ladder (10 cost 4 more plans, for 0.05 %)


def _brake_limits(lim: Limits, ceiling: Limits | None) -> Limits:
    """Limits for the braking leg of a hand-over: the plan's, with BRAKE_SLACK of room, never
    above the ceiling (margin x the hard maxima) where that is above the plan's own limits.

    The state handed over is on the old plan, which runs at its limits (cruise speed while still
    accelerating, say): a min-snap brake from there, starting with zero jerk, must pass them
    briefly. The autopilot's hard maxima are what must never be exceeded, and they are not."""
    out = {}
    for k in ("v_horizontal", "v_up", "v_down", "a_horizontal", "a_up", "a_down", "jerk"):
        v = getattr(lim, k)
        c = getattr(ceiling, k) if ceiling is not None else None
        out[k] = None if v is None else (v if c is None or c <= v else min(BRAKE_SLACK * v, c))
    return Limits(**out)


def _brake(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, lim: Limits) -> planner.Trajectory:
    """One min-snap segment from a moving state to rest, straight ahead, within the limits
    (planner.brake: a 1.5x ladder of T from 0.5 s, then BRAKE_BISECTIONS bisections).

    A re-plan mid-flight starts with this: stopping along the current direction keeps the
    hand-over smooth (position, velocity and acceleration continuous) without asking one
    trajectory to bend a moving start through waypoints that may lie behind the vehicle."""
    return planner.brake_to_rest(p0, v0, a0, lambda traj: _peak_ratio(traj, lim),
                                 lim.a_horizontal or planner.allocation.DEFAULT_AMAX, growth=1.5,
                                 bisections=BRAKE_BISECTIONS, rungs=30)


def _durations(w: np.ndarray, method: str, lim: Limits, notes: list[str]) -> tuple[np.ndarray, str, float, float | None]:
    """(durations, allocator flown, its cost, TVP's cost or None)."""
    vmax = lim.v_horizontal or planner.allocation.DEFAULT_VMAX
    amax = lim.a_horizontal or planner.allocation.DEFAULT_AMAX
    tvp = planner.allocate(w, None, "tvp", vmax=vmax, amax=amax)
    if method == "tvp" or len(w) == 2:  # one segment: every allocator gives the same, TVP is what we ran
        return tvp, "tvp", float(planner.cost_and_gradient(w, tvp)[0]), None
    total = float(tvp.sum())
    try:
        t = planner.allocate(w, total, method, vmax=vmax, amax=amax)
    except Exception as exc:
        if method not in LEARNED:
            raise
        msg = (f"the {method} allocator is not available ({exc}); this leg is planned with {FALLBACK} instead")
        if msg not in notes:
            notes.append(msg)
            log.info(msg)
        return tvp, f"{FALLBACK} ({method} unavailable)", float(planner.cost_and_gradient(w, tvp)[0]), None
    cost = float(planner.cost_and_gradient(w, t)[0])
    if method in LEARNED:
        tvp_cost = float(planner.cost_and_gradient(w, tvp)[0])
        if not (math.isfinite(cost) and cost <= tvp_cost):
            return tvp, f"tvp (cheaper than {method})", tvp_cost, tvp_cost
        return t, method, cost, tvp_cost
    return t, method, cost, None


def polyline_deviation(traj: planner.Trajectory, waypoints: np.ndarray, radii, dt: float = 0.02) -> float:
    """Largest distance of the path from the drawn polyline, outside every acceptance sphere.

    Measured on samples every `dt` seconds against the whole polyline (nearest segment), with
    no knowledge of how the planner split it: an independent check of the planner's own
    certified figure (between samples the error is at most v_max dt / 2).
    """
    t = np.append(np.arange(0.0, traj.total_time, dt), traj.total_time)
    dist = polyline_distance(np.asarray(traj(t)), waypoints, radii)
    return float(dist.max()) if dist.size else 0.0


def _brake_off_the_lines(plan: FlightPlan, route: Route, start) -> float:
    """How far a brake-first plan's straight-ahead brake goes from the drawn lines (the vehicle's
    position and the route's points): near a corner a low jerk limit brakes far past it (ArduPilot
    SITL, 1 m/s^3 from 5.9 m/s: 40 m ahead, 33 m off a 2 m corridor)."""
    bl = plan.legs[0]
    if bl.leg.kind != "brake":
        return 0.0
    pts = [np.asarray(start, float).reshape(3)] + [t.position for leg in route.legs for t in leg.targets]
    radii = [0.0] + [t.acceptance_radius or 0.0 for leg in route.legs for t in leg.targets]
    samples = np.asarray(bl.trajectory(np.linspace(0.0, bl.trajectory.total_time, 50)))
    d = polyline_distance(samples, np.array(pts), radii)
    return float(d.max()) if d.size else 0.0


def planner_limits(lim: Limits) -> "planner.LegLimits":
    """planner.LegLimits from Limits; a bound Limits leaves open takes PX4's mission default."""
    d = planner.LegLimits()
    return planner.LegLimits(**{k: (getattr(lim, k) if getattr(lim, k) is not None else getattr(d, k))
                                for k in ("v_horizontal", "v_up", "v_down", "a_horizontal", "a_up", "a_down", "jerk")})


def _within(v0: np.ndarray, a0: np.ndarray, lim: Limits) -> bool:
    """Whether a moving start state is inside the limits (else it is braked first)."""
    pl = planner_limits(lim)
    return (math.hypot(v0[0], v0[1]) <= pl.v_horizontal and -v0[2] <= pl.v_up and v0[2] <= pl.v_down
            and math.hypot(a0[0], a0[1]) <= pl.a_horizontal and -a0[2] <= pl.a_up and a0[2] <= pl.a_down)


def _plan_timeopt(i: int, leg: Leg, w: np.ndarray, lim: Limits, corridor: float, moving, t_cursor: float,
                  reserve: float = CORRIDOR_RESERVE_M, start=TIMEOPT_START, max_iter: int = 100) -> PlannedLeg:
    """One leg with the time-optimal planner: limits and corridor verified on the polynomials."""
    v0, a0 = moving
    try:
        traj = planner.plan_leg(w, limits=planner_limits(lim), corridor=planning_corridor(corridor, reserve),
                                acceptance=[ACCEPTANCE_SHARE * t.acceptance_radius for t in leg.targets],
                                start_velocity=v0, start_acceleration=a0, start=start, max_iter=max_iter,
                                rho=TIMEOPT_RHO)
    except ValueError as exc:
        raise PlanningError(f"leg {i} cannot be planned ({exc}).") from exc
    rep = traj.report
    flown = TIMEOPT if rep.start == TIMEOPT_START else f"{TIMEOPT} ({rep.start.replace(' (', ' start; ', 1).rstrip(')')})"
    return PlannedLeg(leg, traj, TIMEOPT, flown, float(traj.cost), None, t_cursor, leg.hold_s,
                      stop_and_go_s=rep.stop_and_go_time, corridor_deviation=rep.corridor_deviation,
                      start=rep.start, iterations=rep.iterations, solve_ms=rep.solve_ms)


GROUND_CLEARANCE_M = 1.0  # a plan may come no closer to the ground than this, unless a waypoint does


def _check_ground_clearance(i: int, traj: planner.Trajectory, w: np.ndarray, route: Route) -> None:
    """Refuse a leg whose trajectory sinks towards the ground below all of its waypoints.

    Min-snap undershoots between waypoints of different altitude; high up that is harmless,
    near the ground it is a crash. The ground is home's altitude (the EKF origin's when home
    is unknown); the floor is GROUND_CLEARANCE_M above it, or the lowest waypoint if lower.
    """
    ground_z = 0.0 if route.home is None else route.origin[2] - route.home[2]
    floor_z = max(float(w[:, 2].max()), ground_z - GROUND_CLEARANCE_M)  # NED: larger z is lower
    lowest_z = traj.axis_extremes(0, 2)[1]
    if lowest_z > floor_z + 1e-3:
        raise PlanningError(f"leg {i} would dip to {ground_z - lowest_z:.1f} m above home between its waypoints "
                            f"(the smooth path undershoots; the floor is {ground_z - floor_z:.1f} m): raise the low "
                            "waypoints or add one between them.")


def plan_route(route: Route, allocator: str = "tvp", limits: Limits | None = None, *,
               start: np.ndarray | None = None, start_velocity: np.ndarray | None = None,
               start_acceleration: np.ndarray | None = None, ceiling: Limits | None = None,
               corridor: float = DEFAULT_CORRIDOR, brake_first: bool = False, heading: HeadingRule | None = None,
               start_yaw: float | None = None, start_yaw_rate: float = 0.0,
               start_yaw_acc: float = 0.0, corridor_reserve_m: float = CORRIDOR_RESERVE_M) -> FlightPlan:
    """Plan every leg of `route` (see _plan_path), then the heading with it (see attach_heading):
    `heading` is the autopilot's rule (None: its defaults for route.autopilot); start_yaw /
    start_yaw_rate / start_yaw_acc the heading state handed over (None: the first goal's);
    corridor_reserve_m: what of the corridor the vehicle gets (corridor_reserve)."""
    plan = _plan_path(route, allocator, limits, start=start, start_velocity=start_velocity,
                      start_acceleration=start_acceleration, ceiling=ceiling, corridor=corridor,
                      brake_first=brake_first, reserve=corridor_reserve_m)
    rule = heading if heading is not None else heading_rule(route.autopilot, {})
    if allocator == TIMEOPT:
        _room_for_turns(plan, route, rule, start_yaw, limits or DEFAULT_LIMITS, ceiling, corridor, corridor_reserve_m)
    attach_heading(plan, route, rule, start_yaw=start_yaw, start_rate=start_yaw_rate, start_acc=start_yaw_acc)
    return plan


TURN_ROOM_ROUNDS = 4       # re-timings of a leg until its turns fit (each adds what is still missing)


def _room_for_turns(plan: FlightPlan, route: Route, rule: HeadingRule, start_yaw: float | None, limits: Limits,
                    ceiling: Limits | None, corridor: float, reserve: float) -> None:
    """The yaw as a constraint on a corner's timing: where a corner A is followed so closely by
    the next waypoint B that the heading cannot turn between them at the yaw limits (a reversal
    on a survey's short cross leg), the pieces of the plan from A to B are given the time the
    turn lacks (heading_goals' `short`) and the leg is solved again with those times (plan_leg
    from that start, verified and repaired, no iterations); the rest of the leg keeps its times."""
    extra: dict[int, float] = {}
    failed: set = set()
    for _ in range(TURN_ROOM_ROUNDS):
        short: list = []
        heading_goals(plan, route, rule, start_yaw, short)
        changed = False
        for i, pl in enumerate(plan.legs):
            mine = [(a - pl.t_start, b - pl.t_start, m) for a, b, m in short
                    if pl.t_start - 1e-6 <= a and b <= pl.t_end + 1e-6 and (i, round(a - pl.t_start, 1)) not in failed]
            rep = getattr(pl.trajectory, "report", None)
            if not mine or pl.allocator_asked != TIMEOPT or rep is None or rep.piece_segment is None:
                continue
            # one span at a time (the next round finds the others where they moved): a span the
            # planner cannot slow within the corridor is left as it is, the others still get theirs
            for span in mine:
                new = _retimed(i, pl, [span], _leg_limits(pl.leg, limits, ceiling), corridor, reserve)
                if new is None:
                    failed.add((i, round(span[0], 1)))
                    continue
                extra[i] = extra.get(i, 0.0) + new.trajectory.total_time - pl.trajectory.total_time
                plan.legs[i], changed = new, True
                break
        if not changed:
            break
        t = plan.legs[0].t_start
        for pl in plan.legs:
            pl.t_start = t
            t = pl.t_end + pl.hold_s
    for i, x in extra.items():
        plan.notes.append(f"leg {i}: {x:.1f} s more between close corners, for the heading to turn within the "
                          "yaw limits")


TURN_ROOM_RAMPS_S = (0.0, 3.0)   # how far outside the slowed stretch the clock eases, tried in turn
# the slowed path is the same shape re-solved through the same points: where the plan already
# touched its corridor the re-solve may bulge a centimetre past it; it may take this much of the
# corridor reserve (rather than being refused and the corner left too quick for the heading)
TURN_ROOM_SLACK_M = 0.05


def _warped_durations(breaks: np.ndarray, spans, ramp: float) -> np.ndarray:
    """Piece durations after slowing the plan's clock in each (A, B, missing) span by `missing`
    seconds: the clock's extra rate a raised cosine over the span widened by `ramp` either side
    (ramp 0: all of the time between A and B, none before A), scaled to add `missing` between
    A and B. A smooth warp keeps the re-solved path on the same shape (a few pieces stretched
    alone make it bulge out of the corridor)."""
    fine = np.linspace(0.0, float(breaks[-1]), 20001)
    extra = np.zeros_like(fine)
    for a, b, missing in spans:
        lo, hi = a - ramp, b + ramp
        inside = (fine > lo) & (fine < hi)
        w = np.zeros_like(fine)
        w[inside] = 0.5 - 0.5 * np.cos(2.0 * np.pi * (fine[inside] - lo) / (hi - lo))
        mid = (fine >= a) & (fine <= b)
        area = float(np.sum(0.5 * (w[1:] + w[:-1]) * np.diff(fine) * mid[1:]))
        if area > 0:
            extra += w * missing / area
    warped = fine + np.concatenate([[0.0], np.cumsum(0.5 * (extra[1:] + extra[:-1]) * np.diff(fine))])
    return np.diff(np.interp(breaks, fine, warped))


def _retimed(i: int, pl: PlannedLeg, spans, lim: Limits, corridor: float, reserve: float) -> PlannedLeg | None:
    """`pl` solved again (plan_leg from its own pieces, no iterations) on a clock slowed by what
    is missing in each (A, B, missing) span (_warped_durations). None: a leg that starts moving
    (plan_leg takes piece times only for a leg from rest), or one the planner could not fly at
    those times within the corridor."""
    traj = pl.trajectory
    if np.linalg.norm(traj(0.0, 1)) > 1e-6 or np.linalg.norm(traj(0.0, 2)) > 1e-6:
        return None
    n = len(pl.leg.targets)
    w = pl.leg.waypoints
    radii = [ACCEPTANCE_SHARE * t.acceptance_radius for t in pl.leg.targets]
    allowed = planning_corridor(corridor, reserve - TURN_ROOM_SLACK_M)
    for ramp in TURN_ROOM_RAMPS_S:
        dur = _warped_durations(traj.breaks, spans, ramp)
        # a quick look first (the same min-snap solve through the same points, sampled): plan_leg
        # would only refuse a start that leaves the corridor and plan the leg again from scratch
        try:
            probe = planner.min_snap(traj.waypoints, dur)
        except ValueError:
            continue
        if polyline_deviation(probe, w, radii, dt=0.05) > allowed - 0.02:
            continue
        seg_times = np.bincount(np.asarray(traj.report.piece_segment), weights=dur, minlength=n - 1)
        new = _plan_timeopt(i, pl.leg, pl.leg.waypoints, lim, corridor, (None, None), pl.t_start,
                            reserve - TURN_ROOM_SLACK_M,
                            start=planner.LegStart(seg_times, None, dur, traj.waypoints, source="heading room"),
                            max_iter=0)
        if not new.trajectory.report.repairs:        # accepted as given: the same path, slowed
            new.allocator_flown, new.start, new.iterations = pl.allocator_flown, pl.start, pl.iterations
            new.solve_ms = (pl.solve_ms or 0.0) + (new.solve_ms or 0.0)
            return new
    return None


def _plan_path(route: Route, allocator: str = "tvp", limits: Limits | None = None, *,
               start: np.ndarray | None = None, start_velocity: np.ndarray | None = None,
               start_acceleration: np.ndarray | None = None, ceiling: Limits | None = None,
               corridor: float = DEFAULT_CORRIDOR, brake_first: bool = False,
               _direct: bool = False, reserve: float = CORRIDOR_RESERVE_M) -> FlightPlan:
    """Plan every leg of `route` (see the module docstring).

    allocator: "timeopt" (the time-optimal corridor planner, planner.plan_leg) or one of the
    fixed-total-time snap allocators (then one time factor per leg, as the seed paper).
    corridor: metres either side of the drawn lines the path must stay within (timeopt).
    limits: what the mission is flown at (the autopilot's mission settings, the user's flags);
    ceiling: what a DO_CHANGE_SPEED may raise them to (margin x the hard maxima; None: the
    limits themselves).

    start: the vehicle's present NED position; it becomes the first point of leg 0 (the
    route's own first point is kept after it unless they coincide). Without it the plan
    starts at the route's first point, as `companion plan` does offline. A route that starts
    with a takeoff climbs from `start` (its ground point is replaced); if `start` is already
    at or above the takeoff altitude the takeoff leg is dropped (noted).
    start_velocity / start_acceleration: a moving start (a re-plan handed over mid-flight):
    the time-optimal planner starts its first leg from that state; the snap allocators (and
    timeopt when that start cannot be planned, or with brake_first) begin with a braking leg
    from that state to rest (see _brake), and the route is flown from where it stops.
    """
    if allocator not in ALLOCATORS and allocator not in planner.available_allocators():
        raise PlanningError(f"unknown allocator {allocator!r}; choose one of {', '.join(ALLOCATORS)}.")
    limits = limits or DEFAULT_LIMITS
    t0 = time.perf_counter()
    notes = list(route.notes)
    legs = [Leg(list(l.targets), l.kind, l.v_horizontal, l.v_up, l.v_down) for l in route.legs]
    brake = None
    v0 = np.zeros(3) if start_velocity is None else np.asarray(start_velocity, float).reshape(3)
    a0 = np.zeros(3) if start_acceleration is None else np.asarray(start_acceleration, float).reshape(3)
    moving_start = start is not None and (np.linalg.norm(v0) > 0.05 or np.linalg.norm(a0) > 0.05)
    if moving_start and allocator == TIMEOPT and legs and not (brake_first or _direct) \
            and _within(v0, a0, _leg_limits(legs[0], limits, ceiling)):
        # the time-optimal planner starts the first leg from the moving state itself; a state at
        # the limits it cannot bring to rest in time is braked first instead
        try:
            direct = _plan_path(route, allocator, limits, start=start, start_velocity=start_velocity,
                                start_acceleration=start_acceleration, ceiling=ceiling, corridor=corridor,
                                _direct=True, reserve=reserve)
        except PlanningError as exc:
            log.info("hand-over from the moving state failed (%s); braking first", exc)
        else:
            rep = getattr(direct.legs[0].trajectory, "report", None)
            if rep is None or not any("stopping at every waypoint" in r for r in rep.repairs):
                return direct
            # the planner could only fly the moving start by stopping everywhere: braking first may
            # be faster; fly whichever is
            try:
                braked = _plan_path(route, allocator, limits, start=start, start_velocity=start_velocity,
                                    start_acceleration=start_acceleration, ceiling=ceiling, corridor=corridor,
                                    brake_first=True, reserve=reserve)
            except PlanningError:
                return direct
            if _brake_off_the_lines(braked, route, start) > corridor:
                direct.notes.append("hand-over: braking straight ahead would leave the corridor; the direct plan flies")
                return direct
            return braked if braked.total_time < direct.total_time else direct
    if moving_start and not _direct:
        if not (np.all(np.isfinite(v0)) and np.all(np.isfinite(a0))):
            raise PlanningError("the vehicle's velocity or acceleration is not finite; cannot hand over.")
        p0 = np.asarray(start, float).reshape(3)
        lim0 = limits.combine(_leg_limits(legs[0], limits, ceiling)) if legs else limits
        try:
            brake = _brake(p0, v0, a0, _brake_limits(lim0, ceiling))
        except ValueError as exc:
            raise HandOverError(f"cannot hand over to the new plan: {str(exc).rstrip('.')}.") from exc
        start = brake.waypoints[-1]
        notes.append(f"hand-over: braking to rest in {brake.total_time:.1f} s, then the new plan from there")
    if start is not None and legs:
        s = np.asarray(start, dtype=float).reshape(3)
        if not np.all(np.isfinite(s)):
            raise PlanningError(f"the vehicle position {s.tolist()} is not finite; wait for a valid LOCAL_POSITION_NED.")
        if legs[0].kind == "takeoff" and s[2] <= legs[0].targets[-1].position[2] + 0.5 and len(legs) > 1:
            notes.append("the vehicle is already at the takeoff altitude: the takeoff leg is skipped")
            legs = legs[1:]
        if legs[0].targets[0].kind == "ground":
            legs[0].targets[0] = Target(s, -1, legs[0].targets[0].acceptance_radius, 0.0, None, "start")
        first = legs[0].targets[0]
        start_target = Target(s, -1, first.acceptance_radius, 0.0, None, "start")
        # a start right next to the first point would make a tiny first segment, which min-snap
        # can only fly by slowing the whole leg down: treat the vehicle as being at that point
        if np.linalg.norm(first.position - s) <= min(1.0, 0.5 * first.acceptance_radius):
            legs[0].targets[0] = Target(s, first.seq, first.acceptance_radius, first.hold_s, first.yaw_deg, first.kind)
        else:
            legs[0].targets.insert(0, start_target)
    planned: list[PlannedLeg] = []
    t_cursor = 0.0
    if brake is not None:
        bt = [Target(brake.waypoints[0].astype(float), -1, 1.0, 0.0, None, "start"),
              Target(brake.waypoints[-1].astype(float), -1, 1.0, 0.0, None, "brake")]
        planned.append(PlannedLeg(Leg(bt, "brake"), brake, "none", "brake", float(brake.cost)))
        t_cursor = brake.total_time
    for i, leg in enumerate(legs):
        if len(leg.targets) < 2:
            raise PlanningError("the route's first leg has a single point; plan it with the vehicle's position as "
                                "start, or add a second waypoint.")
        w = leg.waypoints
        if not np.all(np.isfinite(w)):
            raise PlanningError(f"leg {i} has a non-finite waypoint; check the mission.")
        kept, idx = planner.merge_repeated(w, tol=1e-3)
        if len(kept) < len(w):
            leg.targets = [leg.targets[j] for j in idx]
            w = kept
        if len(w) < 2:
            notes.append(f"leg {i} does not move (all its points coincide): only its hold is kept")
            if planned:
                planned[-1].hold_s += leg.hold_s
            continue
        lim = _leg_limits(leg, limits, ceiling)
        if allocator == TIMEOPT:
            moving = (v0, a0) if (i == 0 and brake is None and start is not None) else (None, None)
            pl = _plan_timeopt(i, leg, w, lim, corridor, moving, t_cursor, reserve)
        else:
            durations, flown, cost, tvp_cost = _durations(w, allocator, lim, notes)
            try:
                traj = _scale(planner.min_snap(w, durations), lim)
            except ValueError as exc:
                raise PlanningError(f"leg {i} cannot be planned within the limits ({exc}).") from exc
            pl = PlannedLeg(leg, traj, allocator, flown, cost, tvp_cost, t_cursor, leg.hold_s,
                            stop_and_go_s=planner.stop_and_go_time(w, planner_limits(lim)),
                            corridor_deviation=polyline_deviation(traj, w, [t.acceptance_radius for t in leg.targets]))
        _check_ground_clearance(i, pl.trajectory, w, route)
        planned.append(pl)
        t_cursor = pl.t_end + pl.hold_s
    if not planned:
        raise PlanningError("nothing to fly: every leg of the route is a single point; add waypoints.")
    return FlightPlan(planned, route.end_action, allocator, time.perf_counter() - t0, limits, notes, route.mission_id)


HEADING_MIN_LEG_M = 1.0     # a leg shorter than this horizontally (a climb) keeps the heading it has
HEADING_SAMPLE_S = 0.5      # goal spacing for the rules whose goal moves continuously (home, along track)
ALONG_TRACK_MIN_SPEED = 0.5


def _entry_time(plan: FlightPlan, leg_i: int, tb: float, target: Target) -> float:
    """When the plan enters `target`'s acceptance radius before passing it at leg time tb: where
    AUTO switches to the next waypoint (and starts turning), so the heading turns through the
    corner, not after it."""
    pl = plan.legs[leg_i]
    t = np.linspace(max(0.0, tb - 10.0), tb, 101)
    p = np.asarray(pl.trajectory(t))
    out = np.linalg.norm(p - target.position, axis=1) > target.acceptance_radius
    if not out.any():
        return pl.t_start + float(t[0])
    k = int(np.flatnonzero(out)[-1])
    return pl.t_start + float(t[min(k + 1, len(t) - 1)])


def _pass_time(plan: FlightPlan, leg_i: int, tb: float, target: Target) -> float:
    """When the plan comes closest to `target` (horizontally) near its break tb: the moment a
    waypoint is passed (the pass rule of the action timeline); a reversal's break lies before
    the tip of the turn-around, which is where the vehicle is at the waypoint."""
    pl = plan.legs[leg_i]
    t = np.linspace(max(0.0, tb - 3.0), min(pl.trajectory.total_time, tb + 3.0), 301)
    p = np.asarray(pl.trajectory(t))
    return pl.t_start + float(t[int(np.argmin(np.hypot(p[:, 0] - target.position[0], p[:, 1] - target.position[1])))])


def heading_goals(plan: FlightPlan, route: Route, rule: HeadingRule, start_yaw: float | None,
                  short: list | None = None):
    """(times, headings): the heading goals the autopilot's AUTO would set along this plan.

    next_waypoint: on the way to each target, param4 when the rule honours it and the item sets
    it, else the bearing from the previous target (a vertical leg keeps the heading), from the
    moment the previous target's acceptance radius is entered; home / away_from_home /
    along_track: the bearing to / from home or of the planned velocity every HEADING_SAMPLE_S;
    hold: none (the heading stays). Each turn's start: turn_window; `short` (a list) gets
    (A's pass, B's pass, seconds missing) of every turn for which the plan is too quick."""
    if rule.mode == "hold" or not plan.legs:
        return np.zeros(0), np.zeros(0)
    if rule.mode in ("home", "away_from_home", "along_track"):
        home = None
        if route.home is not None:
            home = LocalProjection(*route.origin).to_ned(*route.home)
        times, goals, last = [], [], start_yaw
        for pl in plan.legs:
            tt = np.arange(0.0, pl.trajectory.total_time, HEADING_SAMPLE_S)
            p, v = np.asarray(pl.trajectory(tt)), np.asarray(pl.trajectory(tt, 1))
            for k, t in enumerate(tt):
                if rule.mode == "along_track":
                    g = math.atan2(v[k, 1], v[k, 0]) if math.hypot(v[k, 0], v[k, 1]) > ALONG_TRACK_MIN_SPEED else last
                elif home is None:
                    g = last
                else:
                    d = (home[:2] - p[k, :2]) * (1.0 if rule.mode == "home" else -1.0)
                    g = math.atan2(d[1], d[0]) if math.hypot(*d) > HEADING_MIN_LEG_M else last
                if g is not None:
                    times.append(pl.t_start + float(t))
                    goals.append(g)
                    last = g
        return np.array(times), np.array(goals)
    entries, a_passes, passes, goals, heads = [], [], [], [], []
    last = start_yaw
    prev_t, prev_pass, prev_tg = 0.0, 0.0, None
    for i, pl in enumerate(plan.legs):
        for j, (tg, tb) in enumerate(zip(pl.leg.targets, pl.target_breaks())):
            if prev_tg is None:
                prev_tg = tg
                continue
            if i > 0 and j == 0:
                continue
            if rule.param4 and tg.yaw_deg is not None:
                g = math.radians(tg.yaw_deg)
            else:
                d = tg.position[:2] - prev_tg.position[:2]
                g = math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > HEADING_MIN_LEG_M else last
            if g is not None:
                entries.append(prev_t)
                a_passes.append(prev_pass)
                passes.append(_pass_time(plan, i, tb, tg))
                goals.append(g)
                heads.append(None if (rule.param4 and tg.yaw_deg is not None) else tg)
                last = g
            # the next goal starts where this target's radius is entered (AUTO's switch)
            prev_t = max(prev_t, _entry_time(plan, i, tb, tg))
            prev_pass = passes[-1] if g is not None else _pass_time(plan, i, tb, tg)
            prev_tg = tg
    lim = YawLimits(rule.rate, rule.acc)
    times, prev_start = [], 0.0
    prev_goal = start_yaw if start_yaw is not None else (goals[0] if goals else 0.0)
    at_a = _rule_heading_at(plan, heads, a_passes, lim, prev_goal)
    for k, (e, a, b, g) in enumerate(zip(entries, a_passes, passes, goals)):
        delta = float(wrap_pi(g - prev_goal))
        share = 0.0
        if k > 0 and at_a[k] is not None and abs(delta) > HEADING_PASS_TOL:
            share = min(max(float(wrap_pi(at_a[k] - prev_goal)) / delta, 0.0), MAX_SHARE_AT_CORNER)
        t_k, missing = (e, 0.0) if k == 0 else turn_window(e, a, b, abs(delta), lim, share)
        if missing > 0 and short is not None:
            short.append((a, b, missing))
        times.append(max(0.0, prev_start, t_k))
        prev_start, prev_goal = times[-1], g
    return np.array(times), np.array(goals)


# A turn is placed so that the heading is within this of AUTO's at both waypoints it spans (the
# one it turns at, the one it heads for): a design margin inside the 10 deg the bench allows
HEADING_PASS_TOL = math.radians(5.0)


MAX_SHARE_AT_CORNER = 0.5   # AUTO's rule is at most half through a corner's turn when it passes the corner


def turn_window(entry: float, a_pass: float, b_pass: float, delta: float, lim: YawLimits,
                share_at_a: float = 0.0) -> tuple[float, float]:
    """(start, seconds missing) of the turn by `delta` (rad) at corner A towards the next waypoint B.
    share_at_a: how far through the turn AUTO's rule is when the plan passes A (_rule_heading_at;
    0: AUTO's own start, when A's radius is entered, `entry`). The turn starts so that it has done
    that share at A's pass, but late enough only if it is then within HEADING_PASS_TOL of the goal
    by B's pass; otherwise earlier, as long as it stays within the tolerance of that share at A.
    Where both cannot hold (A to B too short for the turn at the yaw limits) the turn is placed
    with equal errors at A and B, and the seconds A to B lacks for both to keep the tolerance are
    returned."""
    if delta <= HEADING_PASS_TOL:
        return entry, 0.0
    T = turn_time(delta, lim)
    tol = HEADING_PASS_TOL / delta
    u_hi = 1.0 - turn_share_time(tol)                    # s(1 - u) = 1 - s(u)
    want = a_pass - T * turn_share_time(share_at_a) if share_at_a > 0 else entry
    latest = b_pass - u_hi * T
    if want <= latest:
        return want, 0.0
    u_a = turn_share_time(min(share_at_a + tol, 1.0))
    earliest = a_pass - u_a * T
    if latest >= earliest:
        return latest, 0.0
    # centred: the same error at A (from share_at_a) and at B (from the goal)
    lo, hi = latest, earliest
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        err_a = turn_share((a_pass - mid) / T) - share_at_a
        err_b = 1.0 - turn_share((b_pass - mid) / T)
        lo, hi = (lo, mid) if err_a < err_b else (mid, hi)
    return 0.5 * (lo + hi), (u_hi - u_a) * T - (b_pass - a_pass)


def _rule_heading_at(plan: FlightPlan, heads, when, lim: YawLimits, yaw0: float, dt: float = 0.05) -> list:
    """AUTO's own rule along this plan (PX4 FlightTaskAuto, MPC_YAW_MODE 0): the goal is the bearing
    from where the vehicle is to the current waypoint, held once inside its acceptance radius,
    the next waypoint's from entering it; the heading setpoint turns to the goal within the yaw
    rate and acceleration limits, braking in time. Its heading at each time when[k] (None for a
    goal that is not the rule's: a param4 heading)."""
    out: list = [None] * len(heads)
    if not heads or not any(h is not None for h in heads):
        return out
    order = sorted(range(len(when)), key=lambda k: when[k])
    grid = np.arange(0.0, plan.total_time + dt, dt)
    pos = _positions(plan, grid)
    yaw, rate, goal, k, nxt = yaw0, 0.0, yaw0, 0, 0
    for t, p in zip(grid, pos):
        if nxt >= len(order):
            break
        while k < len(heads) and (heads[k] is None or math.hypot(*(p[:2] - heads[k].position[:2]))
                                  < heads[k].acceptance_radius):
            k += 1                                       # entered (or not the rule's): the next one
        if k < len(heads):
            d = heads[k].position[:2] - p[:2]
            goal = math.atan2(d[1], d[0])
        err = float(wrap_pi(goal - yaw))
        want = math.copysign(min(lim.rate, math.sqrt(2.0 * lim.acc * abs(err))), err)
        rate += max(-lim.acc * dt, min(lim.acc * dt, want - rate))
        yaw += rate * dt
        while nxt < len(order) and when[order[nxt]] <= t:
            out[order[nxt]] = yaw if heads[order[nxt]] is not None else None
            nxt += 1
    return out


def _positions(plan: FlightPlan, t: np.ndarray) -> np.ndarray:
    """The plan's positions at the times t (sorted), one vectorised evaluation per leg."""
    out = np.empty((len(t), 3))
    out[:] = plan.legs[-1].trajectory.waypoints[-1]
    for pl in plan.legs:
        m = (t >= pl.t_start) & (t <= pl.t_end + pl.hold_s)
        if m.any():
            tau = np.minimum(t[m] - pl.t_start, pl.trajectory.total_time)
            out[m] = np.asarray(pl.trajectory(tau)).reshape(-1, 3)
    return out


def attach_heading(plan: FlightPlan, route: Route, rule: HeadingRule, *, start_yaw: float | None = None,
                   start_rate: float = 0.0, start_acc: float = 0.0) -> FlightPlan:
    """Plan the heading along `plan` (planner.heading) by `rule`, from the handed-over heading
    state (start_yaw None: from the first goal, at rest), within the rule's yaw limits."""
    times, goals = heading_goals(plan, route, rule, start_yaw)
    if start_yaw is None or not math.isfinite(start_yaw):
        start_yaw, start_rate, start_acc = (float(goals[0]) if len(goals) else 0.0), 0.0, 0.0
    try:
        plan.heading = plan_heading(times, goals, YawLimits(rule.rate, rule.acc), start_yaw=start_yaw,
                                    start_rate=start_rate, start_acc=start_acc)
    except ValueError as exc:
        raise PlanningError(f"the heading cannot be planned ({exc}).") from exc
    plan.heading_rule = rule
    return plan
