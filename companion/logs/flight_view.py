"""What the flight page (report.html) shows, as one small data model, and the two ways to fill it.

`FlightView` holds everything the page draws, in metres about home (north, east, down) and
seconds from the start of the mission phase (the first armed entry into AUTO/MISSION, OFFBOARD
or GUIDED; else the start of the log). It is filled

- after a flight of our own (`view_from_flight`): the app's FlightReport and plan, plus its .tlog
  for the flown path, attitude, photos and the vehicle's messages (and the simulator's ground
  truth, where there is one);
- from any log (`view_from_log`): a .tlog of ours or of another GCS/autopilot, or a PX4 ULog, with
  the logged mission re-planned offline (companion.logs.offline).

What a source lacks goes into `missing` as one sentence each; the page prints them, nothing fails.
The HTML writer (companion.logs.report_html) reads only this model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.flight.planning import DEFAULT_CORRIDOR
from companion.flight.streamer import YAW_RATE_MAX
from companion.logs.flightlog import FlightLog, LogError
from companion.mission.geodesy import LocalProjection
from companion.mission.route import polyline_distance

MISSION_MODES = {"AUTO", "MISSION", "OFFBOARD", "GUIDED"}
SAMPLE_HZ = 10.0          # paths are resampled to this for the page (keeps it small and fast)
WARNING_SEVERITY = 4      # STATUSTEXT MAV_SEVERITY_WARNING and worse
PAIR_S = 0.5              # s: a CAMERA_TRIGGER this close to a CAMERA_IMAGE_CAPTURED is the same photo


@dataclass
class Path:
    """A path in the page's frame: t (K,) s, ned (K, 3) m; speed_h (K,) m/s horizontal."""

    label: str
    t: np.ndarray
    ned: np.ndarray
    speed_h: np.ndarray

    @classmethod
    def from_positions(cls, label: str, t, ned, velocity=None, hz: float = SAMPLE_HZ) -> "Path | None":
        t, ned = np.asarray(t, float), np.asarray(ned, float).reshape(-1, 3)
        ok = np.isfinite(t) & np.isfinite(ned).all(axis=1)
        t, ned = t[ok], ned[ok]
        if len(t) < 2:
            return None
        order = np.argsort(t, kind="stable")
        t, ned = t[order], ned[order]
        grid = np.arange(t[0], t[-1] + 1e-9, 1.0 / hz) if t[-1] > t[0] else t[:1]
        pos = np.column_stack([np.interp(grid, t, ned[:, k]) for k in range(3)])
        if velocity is not None:
            v = np.asarray(velocity, float).reshape(-1, 3)[ok][order]
            vel = np.column_stack([np.interp(grid, t, v[:, k]) for k in range(2)])
            speed = np.linalg.norm(vel, axis=1)
        else:
            speed = np.linalg.norm(np.gradient(pos[:, :2], grid, axis=0), axis=1) if len(grid) > 1 else np.zeros(1)
        return cls(label, grid, pos, speed)


@dataclass
class WaypointRow:
    seq: int
    ned: tuple[float, float, float]
    radius: float
    closest_m: float | None     # closest approach of the flown path (estimate)
    t_reached: float | None     # first entry into the acceptance radius, in mission order
    planned_t: float | None = None


@dataclass
class ActionRow:
    seq: int
    name: str
    planned_t: float | None
    sent_t: float | None
    answer: str
    ned: tuple[float, float, float] | None


@dataclass
class Event:
    t: float | None
    kind: str                   # stop | warning | mode
    text: str
    ned: tuple[float, float, float] | None = None


@dataclass
class Photo:
    t: float
    index: int
    source: str
    ned: tuple[float, float, float]
    placed: str                 # "reported" (the camera's own position) or "at trigger time" (interpolated)


@dataclass
class FlightView:
    title: str
    source: str                                   # one sentence: what the page was built from
    frame: str = "metres about home: north up, east right; altitude above home"
    drawn: np.ndarray | None = None               # (N, 3) the drawn route (mission order)
    corridor_m: float | None = None
    waypoints: list[WaypointRow] = field(default_factory=list)
    plan: Path | None = None                      # planned trajectory (t from its own start)
    setpoints: Path | None = None                 # what was streamed, on the flight's clock
    estimate: Path | None = None                  # the vehicle's own estimate
    truth: Path | None = None                     # ground truth (simulator)
    yaw_rate: tuple[np.ndarray, np.ndarray] | None = None   # t, deg/s
    photos: list[Photo] = field(default_factory=list)
    actions: list[ActionRow] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    limits: dict[str, float] = field(default_factory=dict)  # v_horizontal, v_up, v_down (m/s), yaw_rate (deg/s)
    limit_sources: dict[str, str] = field(default_factory=dict)
    summary: list[tuple[str, str]] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    def distance_from_lines(self, path: Path | None) -> np.ndarray | None:
        """Distance (m, 3D) of each sample of `path` from the drawn route's straight segments, between
        its first entry into the first point's acceptance radius and its last into the last point's
        (NaN outside: the climb to the route and the way home are not on the drawn lines)."""
        if path is None or self.drawn is None or len(self.drawn) < 2:
            return None
        d = polyline_distance(path.ned, self.drawn)
        r0 = self.waypoints[0].radius if self.waypoints else 0.0
        r1 = self.waypoints[-1].radius if self.waypoints else 0.0
        at_first = np.flatnonzero(np.linalg.norm(path.ned - self.drawn[0], axis=1) <= max(r0, 1e-3))
        at_last = np.flatnonzero(np.linalg.norm(path.ned - self.drawn[-1], axis=1) <= max(r1, 1e-3))
        lo = at_first[0] if len(at_first) else 0
        hi = at_last[-1] if len(at_last) and at_last[-1] >= lo else len(d) - 1
        out = np.full(len(d), np.nan)
        out[lo:hi + 1] = d[lo:hi + 1]
        return out


# ------------------------------------------------------------------ helpers

def _frame_shift(origin, home) -> np.ndarray:
    """LOCAL_NED (about the EKF origin) to the page's frame (about home)."""
    if origin is None or home is None:
        return np.zeros(3)
    return np.asarray(LocalProjection(*home).to_ned(*origin), float).reshape(3)


def mission_start(log: FlightLog) -> tuple[float, str]:
    entry = next((m for m in log.modes if m.mode in MISSION_MODES and m.armed), None)
    if entry is not None:
        return entry.t, f"entry into {entry.mode}"
    return log.start_time, "start of the log"


def _estimate(log: FlightLog, home, t0: float, missing: list[str]) -> Path | None:
    try:
        t, ned, source = log.flown_path(LocalProjection(*home) if home is not None else None)
    except LogError as e:
        try:   # local positions with no way to place the EKF origin: drawn as logged
            t, ned, source = log.flown_path(None)
            home = None
        except LogError:
            missing.append(f"No flown path: {e}")
            return None
    track = log.local if source == "LOCAL_POSITION_NED" else log.global_
    vel = np.column_stack([track["vx"], track["vy"], track["vz"]])
    if home is None:
        missing.append("The EKF origin cannot be placed relative to home (no home position, GPS_GLOBAL_ORIGIN or "
                       "global position): the flown path is drawn about the EKF origin instead.")
    return Path.from_positions(f"flown ({source}, the vehicle's estimate)", t - t0, ned, vel)


def _reach_times(rows: list[WaypointRow], path: Path | None) -> None:
    """Closest approach and first entry into each radius, in mission order (a point reached again
    later on a loop counts the pass after the previous point's)."""
    if path is None:
        return
    k0 = 0
    for w in rows:
        d = np.linalg.norm(path.ned - np.asarray(w.ned), axis=1)
        w.closest_m = float(d.min())
        inside = np.flatnonzero(d[k0:] <= w.radius)
        if len(inside):
            k = k0 + int(inside[0])
            w.t_reached, k0 = float(path.t[k]), k


def _at(path: Path | None, t: float | None):
    if path is None or t is None or not math.isfinite(t):
        return None
    return tuple(float(np.interp(t, path.t, path.ned[:, k])) for k in range(3))


def _photos(log: FlightLog, home, t0: float, est: Path | None, missing: list[str]) -> list[Photo]:
    if not log.photos:
        missing.append("No photos in this log (no CAMERA_TRIGGER, CAMERA_FEEDBACK or CAMERA_IMAGE_CAPTURED; "
                       "ULog: camera_capture).")
        return []
    proj = LocalProjection(*home) if home is not None else None
    out, unplaced = [], 0
    # CAMERA_TRIGGER and CAMERA_IMAGE_CAPTURED (PX4 sends both) describe the same photo: a trigger within
    # PAIR_S of a photo with a position is that photo (their index numbering differs between systems)
    placed_t = np.array([p.t for p in log.photos if p.position is not None])
    for p in log.photos:
        if p.position is not None and proj is not None:
            ned = tuple(float(v) for v in np.asarray(proj.to_ned(*p.position)).reshape(3))
            out.append(Photo(p.t - t0, p.index, p.source, ned, "reported"))
        elif p.position is None and not (len(placed_t) and np.min(np.abs(placed_t - p.t)) <= PAIR_S):
            ned = _at(est, p.t - t0)
            if ned is None:
                unplaced += 1
            else:
                out.append(Photo(p.t - t0, p.index, p.source, ned, "at trigger time"))
        elif p.position is not None:
            unplaced += 1
    if unplaced:
        missing.append(f"{unplaced} photo(s) could not be placed (no home position or no flown path at their time).")
    return out


def _events_from_log(log: FlightLog, t0: float, est: Path | None) -> list[Event]:
    ev = []
    for t, sev, text in log.statustext:
        if sev <= WARNING_SEVERITY:
            ev.append(Event(t - t0, "warning", f"vehicle: {text}", _at(est, t - t0)))
    prev = None
    for m in log.modes:
        if prev is not None and prev.mode in MISSION_MODES and prev.armed and m.mode not in MISSION_MODES:
            ev.append(Event(m.t - t0, "mode", f"left {prev.mode} for {m.mode}", _at(est, m.t - t0)))
        prev = m
    return ev


def _yaw_rate(log: FlightLog, t0: float, missing: list[str]):
    a = log.attitude
    if a is None or len(a) < 2:
        missing.append("No attitude in this log (ATTITUDE / vehicle_attitude): no yaw rate.")
        return None
    return a.t - t0, np.degrees(a["yaw_rate"])


def _limits(view: FlightView, lim) -> None:
    if lim is None:
        return
    for name in ("v_horizontal", "v_up", "v_down"):
        v = getattr(lim, name, None)
        if v is not None:
            view.limits[name] = float(v)
            if lim.sources.get(name):
                view.limit_sources[name] = lim.sources[name]
    view.limits["yaw_rate"] = math.degrees(YAW_RATE_MAX)
    view.limit_sources["yaw_rate"] = "the companion's yaw-rate limit (PX4 MPC_YAWRAUTO_MAX default)"


def _rms_against(path: Path | None, setpoints: Path | None) -> float | None:
    if path is None or setpoints is None:
        return None
    lo, hi = max(path.t[0], setpoints.t[0]), min(path.t[-1], setpoints.t[-1])
    k = (setpoints.t >= lo) & (setpoints.t <= hi)
    if k.sum() < 2:
        return None
    p = np.column_stack([np.interp(setpoints.t[k], path.t, path.ned[:, j]) for j in range(3)])
    return float(np.sqrt(np.mean(np.sum((p - setpoints.ned[k]) ** 2, axis=1))))


def _setpoints(log: FlightLog, shift, t0: float) -> Path | None:
    sp = log.setpoints
    if sp is None or len(sp) < 2 or not all(k in sp.data for k in ("x", "y", "z")):
        return None
    ned = np.column_stack([sp["x"], sp["y"], sp["z"]]) + shift
    vel = np.column_stack([sp["vx"], sp["vy"], sp["vz"]]) if all(k in sp.data for k in ("vx", "vy", "vz")) else None
    if vel is not None and not np.isfinite(vel).all():
        vel = None
    return Path.from_positions("setpoints sent", sp.t - t0, ned, vel)


def _align(plan: Path | None, setpoints: Path | None, step: float = 0.1) -> None:
    """Put the plan on the flight's clock: the shift that best lays it on the setpoints sent (the plan
    starts when the companion engages, after an ArduPilot take-off or PX4's priming; time dilation
    stretches it a little, the best shift still lines up its start)."""
    if plan is None or setpoints is None or len(plan.t) < 2:
        return
    shifts = np.arange(setpoints.t[0] - plan.t[0], max(setpoints.t[-1] - plan.t[-1], setpoints.t[0] - plan.t[0]) + step,
                       step)
    k = slice(None, None, max(1, len(plan.t) // 200))
    pt, pp = plan.t[k], plan.ned[k]

    def err(tau):
        q = np.column_stack([np.interp(pt + tau, setpoints.t, setpoints.ned[:, j]) for j in range(3)])
        return float(np.mean(np.sum((q - pp) ** 2, axis=1)))
    best = min(shifts, key=err)
    plan.t = plan.t + best


def _span(rows: list[WaypointRow]) -> float | None:
    ts = [w.t_reached for w in rows]
    if len(ts) < 2 or ts[0] is None or ts[-1] is None:
        return None
    return ts[-1] - ts[0]


def _fmt_s(v) -> str:
    return "-" if v is None else f"{v:.1f} s"


def _plan_path(plan, shift, label: str) -> Path | None:
    if plan is None or not plan.legs:
        return None
    t, pos, vel, _ = plan.sample(SAMPLE_HZ)
    return Path.from_positions(label, t, pos + shift, vel)


def _drawn_and_waypoints(view: FlightView, targets, shift, times=None) -> None:
    pts = [np.asarray(tg.position, float) + shift for tg in targets]
    if len(pts) >= 2:
        view.drawn = np.array(pts)
    planned = {id(tg): t for tg, t in (times or [])}
    view.waypoints = [WaypointRow(tg.seq, tuple(float(v) for v in np.asarray(tg.position) + shift),
                                  float(tg.acceptance_radius), None, None, planned.get(id(tg)))
                      for tg in targets if tg.seq >= 0]


# ------------------------------------------------------------------ builders

def view_from_log(log: FlightLog, offline=None, *, title: str = "", sim_log: FlightLog | None = None,
                  corridor: float | None = DEFAULT_CORRIDOR) -> FlightView:
    """A replayed log: flown path, photos, commands and messages from the log; the drawn route and a
    plan from the offline re-plan (`companion.logs.offline.OfflinePlan`, None: the log had no mission)."""
    from companion.logs.replay import compare_actions
    view = FlightView(title=title or f"Replay of {log.path}",
                      source=f"{log.kind} {log.path}: {log.duration:.0f} s, autopilot {log.autopilot or 'unknown'}, "
                             f"vehicle {log.vehicle}")
    home = log.home or (offline.origin if offline is not None else None) or _first_fix(log)
    t0, phase = mission_start(log)
    view.frame += f"; time 0 = {phase}"
    est = view.estimate = _estimate(log, home, t0, view.missing)
    origin = log.origin or (offline.origin if offline is not None else None)
    shift = _frame_shift(origin, home)
    view.setpoints = _setpoints(log, shift, t0)
    if sim_log is not None:
        ts0, _ = mission_start(sim_log)
        view.truth = _estimate(sim_log, home, ts0, view.missing)
        if view.truth is not None:
            view.truth.label = "flown again in the simulator (its estimate)"
    elif log.truth is not None and len(log.truth):
        view.truth = Path.from_positions("ground truth (simulator)", log.truth.t - t0,
                                         np.column_stack([log.truth["x"], log.truth["y"], log.truth["z"]]) + shift)
    else:
        view.missing.append("No ground truth: only a simulator's log has it; the flown path is the vehicle's estimate.")
    view.yaw_rate = _yaw_rate(log, t0, view.missing)
    view.photos = _photos(log, home, t0, est, view.missing)
    view.events = _events_from_log(log, t0, est)
    view.events += [Event(None, "warning", f"log: {w}") for w in log.warnings]
    res = next((r for r in offline.results if r.ok), None) if offline is not None else None
    if offline is None:
        view.missing.append("No mission in this log (or it could not be re-planned): no drawn lines, waypoints "
                            "or plan; the page shows the flown path.")
    else:
        # the offline plan is about offline.origin (the log's EKF origin when logged, else home)
        pshift = _frame_shift(offline.origin, home)
        if res is not None:
            _drawn_and_waypoints(view, res.plan.targets, pshift, res.plan.target_times())
            view.plan = _plan_path(res.plan, pshift, f"re-planned ({res.allocator}, from the logged mission)")
            _limits(view, offline.limits)
            view.corridor_m = corridor if res.allocator == "timeopt" else None
        else:
            view.missing.append("The logged mission could not be planned by any allocator: no plan drawn.")
        _reach_times(view.waypoints, est)
        matches, extra = compare_actions(log, offline)
        for m in matches:
            t = None if m.received_t is None else m.received_t + log.start_time - t0
            view.actions.append(ActionRow(m.seq, m.name, m.planned_t, t,
                                          "not in the log" if m.received_t is None else (m.result or "no answer logged"),
                                          _at(est, t)))
        for c in extra:
            from companion.mission.actions import ACTION_NAMES
            view.actions.append(ActionRow(-1, str(ACTION_NAMES.get(c.command, c.command)), None, c.t - t0,
                                          "sent, not in the mission", _at(est, c.t - t0)))
    if not view.actions:
        view.missing.append("No mission actions (camera, gimbal, servo, ROI) in the mission or the log.")
    flown_auto = any(m.mode in ("AUTO", "MISSION") and m.armed for m in log.modes)
    span = _span(view.waypoints)
    view.summary = [("mission phase", phase),
                    ("flown, first to last waypoint", _fmt_s(span) + (" (the autopilot's AUTO)" if flown_auto else ""))]
    if res is not None:
        sg = res.plan.stop_and_go_time
        view.summary += [("re-planned flight time", _fmt_s(res.total_time)),
                         ("stop-and-go on the drawn lines", _fmt_s(sg) + (f" (plan {res.total_time / sg:.2f}x)" if sg else "")),
                         ("planning time", f"{res.plan.planning_time_s * 1e3:.1f} ms ({res.allocator})")]
        if flown_auto and span:
            wp_plan = [w.planned_t for w in view.waypoints]
            if wp_plan and wp_plan[0] is not None and wp_plan[-1] is not None:
                ours = wp_plan[-1] - wp_plan[0]
                view.summary.append(("vs AUTO (first to last waypoint)",
                                     f"plan {ours:.1f} s vs AUTO {span:.1f} s ({ours / span:.2f}x)"))
    rms = _rms_against(est, view.setpoints)
    view.summary.append(("tracking RMS (estimate vs setpoints)", "-" if rms is None else f"{rms:.2f} m"))
    if rms is None:
        view.missing.append("No setpoints in this log: no tracking RMS.")
    view.missing.append("Time dilation is known only for the companion's own flights (its report), not from a log.")
    return view


def view_from_flight(report, plan, tlog: FlightLog | None, *, title: str, corridor: float | None = None,
                     truth: tuple[np.ndarray, np.ndarray] | None = None, auto_s: float | None = None,
                     ours_s: float | None = None) -> FlightView:
    """After `companion run` / `demo`: the app's FlightReport and final FlightPlan, with the flight's tlog
    (read back with companion.logs.tlog_reader) for what the vehicle said. truth: the simulator's
    (t on the tlog's clock, NED (K, 3) in LOCAL_NED) if any; auto_s / ours_s: first-to-last waypoint
    times of AUTO and of this flight, where measured (demo --auto)."""
    view = FlightView(title=title, source=f"the companion's flight on {report.autopilot or 'an unknown autopilot'}"
                                          f" (system {report.sysid}), {report.mission_items} mission items")
    missing = view.missing
    home = origin = None
    t0, phase = 0.0, "start of the flight"
    est = None
    if tlog is None:
        missing.append("No tlog of this flight (run with a log directory or --log): no flown path, photos or "
                       "vehicle messages.")
    else:
        home, origin = tlog.home, tlog.origin
        t0, phase = mission_start(tlog)
        est = view.estimate = _estimate(tlog, home, t0, missing)
        view.yaw_rate = _yaw_rate(tlog, t0, missing)
        view.photos = _photos(tlog, home, t0, est, missing)
        view.events = _events_from_log(tlog, t0, est)
    view.frame += f"; time 0 = {phase}"
    shift = _frame_shift(origin, home)
    if tlog is not None:
        view.setpoints = _setpoints(tlog, shift, t0)
    if truth is not None and len(truth[0]) >= 2:
        view.truth = Path.from_positions("ground truth (simulator)", np.asarray(truth[0]) - t0,
                                         np.asarray(truth[1]) + shift)
    else:
        missing.append("No ground truth: only the simulator has it; the flown path is the vehicle's estimate.")
    view.corridor_m = corridor
    if plan is not None and plan.legs:
        _drawn_and_waypoints(view, plan.targets, shift, plan.target_times())
        view.plan = _plan_path(plan, shift, f"plan ({plan.allocator_flown})")
        _align(view.plan, view.setpoints)
        offset = float(view.plan.t[0]) if view.plan is not None else 0.0   # plan clock -> the page's
        for w in view.waypoints:
            if w.planned_t is not None:
                w.planned_t += offset
        _limits(view, plan.limits)
    else:
        missing.append("No plan: the flight ended before a mission was planned.")
    _reach_times(view.waypoints, view.truth or est)
    by_seq = {w.seq: w for w in report.waypoints}
    for w in view.waypoints:          # the companion's own closest approach (its streamer measured it)
        if w.seq in by_seq and w.closest_m is None:
            w.closest_m = by_seq[w.seq].closest_m
    offset = float(view.plan.t[0]) if view.plan is not None else 0.0
    for a in report.actions:   # due and sent on the plan's clock
        ned = tuple(float(v) for v in np.asarray(a.position) + shift)
        view.actions.append(ActionRow(a.seq, a.name + (f" lap {a.occurrence + 1}" if a.occurrence else ""),
                                      a.due_t + offset, a.sent_t + offset,
                                      a.result if a.component is not None else "flown by the yaw setpoint", ned))
    if not view.actions:
        missing.append("No mission actions (camera, gimbal, servo, ROI) in this mission.")
    # the stop: where the stream ended
    t_end = view.setpoints.t[-1] if view.setpoints is not None else None
    view.events.insert(0, Event(t_end, "stop" if not report.completed else "end", report.stop_reason or "ended",
                                _at(est, t_end)))
    view.events += [Event(None, "warning", e) for e in report.errors]
    view.events += [Event(None, "note", n) for n in report.notes]
    pt = report.planning_time_s
    sg = report.stop_and_go_s
    T = report.planned_duration_s
    span = _span(view.waypoints)
    view.summary = [
        ("result", f"{'completed' if report.completed else 'stopped'}: {report.stop_reason}"),
        ("waypoints reached", f"{sum(w.reached for w in report.waypoints)}/{len(report.waypoints)}"),
        ("planned flight time", _fmt_s(T)),
        ("flown, first to last waypoint", _fmt_s(ours_s if ours_s is not None else span)),
        ("vs stop-and-go on the drawn lines", f"{_fmt_s(sg)}" + (f" (plan {T / sg:.2f}x)" if sg and T else "")),
        ("vs AUTO", "not measured (companion demo --auto measures it in the simulator)" if auto_s is None else
         f"AUTO {auto_s:.1f} s" + (f", companion {ours_s:.1f} s ({ours_s / auto_s:.2f}x)" if ours_s else "")),
        ("tracking RMS (companion's view)", "-" if report.tracking_rms_m is None else f"{report.tracking_rms_m:.2f} m"),
        ("time dilation", f"{report.time_dilation_s:.1f} s (slowest {report.clock_rate_min:.2f}x)"),
        ("planning time", "-" if pt is None else f"{pt * 1e3:.1f} ms ({report.allocator_flown})"),
        ("corridor deviation of the plan", "-" if report.corridor_deviation_m is None
         else f"{report.corridor_deviation_m:.2f} m"),
        ("re-plans", str(report.replans)),
        ("setpoints sent", str(report.setpoints_sent)),
    ]
    if view.truth is not None:
        rms = _rms_against(view.truth, view.setpoints)
        if rms is not None:
            view.summary.insert(7, ("tracking RMS (ground truth vs setpoints)", f"{rms:.2f} m"))
    return view


def _first_fix(log: FlightLog):
    if log.global_ is not None and len(log.global_):
        g = log.global_
        rel = g["relative_alt"][0]
        return float(g["lat"][0]), float(g["lon"][0]), float(g["alt"][0] - (rel if math.isfinite(rel) else 0.0))
    return None


__all__ = ["FlightView", "Path", "WaypointRow", "ActionRow", "Event", "Photo", "view_from_log", "view_from_flight",
           "mission_start"]
