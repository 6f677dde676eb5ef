"""Fly like a camera platform: the companion and the autopilot's AUTO side by side (issue 18).

    python bench/heading.py [--data ../shared/data/px4-sitl] [--ulog-auto A.ulg --ulog-companion C.ulg
                             --mission M.txt] [--no-sim]

1. the calibrated simulator (companion/sim, in simulated time): each mission planned by the
   companion (time-optimal, PX4 mission settings and heading rule from the simulated PX4's
   parameters, drag feed-forward SIH_KDV / SIH_MASS) and flown through the vehicle model at the
   streamer's 50 Hz (calibration.fly_plan), against the simulator's AUTO flying the same items
   (calibration.fly_mission). Missions: the shared survey (survey-px4.txt, param4 NaN: the
   heading is left to MPC_YAW_MODE), the same survey with param4 = 0 on every waypoint (AUTO
   holds north), and the demo mission.
2. a ULog pair (default: the shared px4-sitl survey-auto.ulg / survey-companion.ulg): the same
   figures from PX4's own logs (SIH ground truth where logged, else the estimate);
3. (shared logs) the real vehicle's lag behind its setpoint by speed and by turn rate: along the
   track (metres and seconds behind) and across it (what the corridor reserve is for).

Figures between entering the first and the last waypoint's acceptance radius: first-to-last
time, farthest distance from the drawn lines outside the acceptance spheres, body yaw-rate p99
and RMS, jerk RMS (Savitzky-Golay, same filter for both), the heading at each waypoint's
closest approach (largest difference where the mission leaves the heading to the rule; at every
waypoint where it sets them all) against AUTO's rule driven along the companion's own track
(rule_heading: the heading choice) and, for reference, against AUTO's own flight (whose heading
at a corner is a transient of its own slower pass and its own cross-track error there); the
same at the middle of each leg. Targets (issue 18): yaw-rate p99 <= max(AUTO's,
MPC_YAWRAUTO_MAX), heading within 10 deg of AUTO's choice, path within the 2 m corridor, jerk RMS
and time <= AUTO's.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
_here = str(Path(__file__).resolve().parent)
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]  # bench/planner.py shadows planner
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from companion.flight.limits import drag_feedforward, flight_limits, heading_rule  # noqa: E402
from companion.flight.planning import DEFAULT_CORRIDOR, corridor_reserve, plan_route  # noqa: E402
from companion.mission.files import read_mission  # noqa: E402
from companion.mission.route import build_route  # noqa: E402
from companion.sim.calibration import (  # noqa: E402
    flight_figures,
    fly_mission,
    fly_plan,
    load_px4_ulog,
    read_qgc_wpl,
    setpoint_lag,
)
from companion.sim.personality import personality  # noqa: E402
from bench.sim_calibration import table  # noqa: E402  (one table printer for the bench scripts)

RADIUS = 2.0


def _heading_diff(a: list, b: list, free: list) -> float:
    d = [abs((x - y + 180.0) % 360.0 - 180.0) for x, y, f in zip(a, b, free) if f or not any(free)]
    return max(d) if d else math.nan


def rule_heading(items, origin, t, pos, yaw0: float, autopilot: str = "px4") -> np.ndarray:
    """The heading AUTO's rule commands along a given track: the simulator's AUTO heading logic
    (companion/sim/auto_mission: PX4 FlightTaskAuto's goal towards the current waypoint, locked
    inside its acceptance radius, switched when the vehicle enters it, turned within
    MPC_YAWRAUTO_MAX / _ACC) driven by the track's positions instead of its own trajectory. The
    reference for the heading choice on a flight that passes its corners at another speed than
    AUTO's own (AUTO's heading at a corner is a transient of its own, slower, pass)."""
    from companion.sim.auto_mission import AutoConfig, AutoMission
    params = {k: v for k, (v, _) in personality(autopilot).params.items()}
    m = AutoMission(items, origin, (0.0, 0.0, 0.0), AutoConfig.from_params(autopilot, params),
                    vehicle_pos=tuple(pos[0]), vehicle_yaw=yaw0)
    out = [m.yaw_sp]
    for k in range(1, len(t)):
        dt = float(t[k] - t[k - 1])
        m.step(dt, tuple(pos[k]), tuple((pos[k] - pos[k - 1]) / max(dt, 1e-9)))
        out.append(m.yaw_sp)
    return np.array(out)


def compare(name: str, comp, auto, free: list, yaw_limit_deg: float, rule=None, on_rule_track=None) -> list:
    """Rows (metric, companion, AUTO, target, ok) for one mission; rule: the figures of AUTO's rule
    along the companion's own track (rule_heading), where known; on_rule_track: the companion's
    figures on the track the rule was run along, where that is not comp's (a log's estimate)."""
    hd = _heading_diff(comp.headings, auto.headings, free) if comp.headings and auto.headings else math.nan
    rc = on_rule_track or comp
    hr = _heading_diff(rc.headings, rule.headings, free) if rule is not None and rule.headings else math.nan
    hlr = (_heading_diff(rc.leg_headings, rule.leg_headings, [True] * len(rc.leg_headings))
           if rule is not None and rc.leg_headings and rule.leg_headings else math.nan)
    hl = (_heading_diff(comp.leg_headings, auto.leg_headings, [True] * len(comp.leg_headings))
          if comp.leg_headings and auto.leg_headings else math.nan)
    yaw_bound = max(auto.yaw_rate_p99, yaw_limit_deg)

    def ok(c):
        return "ok" if c else "MISSED"
    return [
        (name, "first-to-last (s)", f"{comp.first_to_last_s:.1f}", f"{auto.first_to_last_s:.1f}", "<= AUTO",
         ok(comp.first_to_last_s <= auto.first_to_last_s)),
        ("", "off the drawn lines, max (m)", f"{comp.corridor_max_m:.2f}", f"{auto.corridor_max_m:.2f}",
         f"<= {DEFAULT_CORRIDOR:g}", ok(comp.corridor_max_m <= DEFAULT_CORRIDOR)),
        ("", "yaw rate p99 (deg/s)", f"{comp.yaw_rate_p99:.1f}", f"{auto.yaw_rate_p99:.1f}", f"<= {yaw_bound:.1f}",
         ok(comp.yaw_rate_p99 <= yaw_bound)),
        ("", "yaw rate RMS (deg/s)", f"{comp.yaw_rate_rms:.1f}", f"{auto.yaw_rate_rms:.1f}", "", ""),
        ("", "jerk RMS (m/s^3)", f"{comp.jerk_rms:.2f}", f"{auto.jerk_rms:.2f}", "<= AUTO", ok(comp.jerk_rms <= auto.jerk_rms)),
        ("", "heading vs AUTO's rule on the same track, at the waypoints, max (deg)", f"{hr:.1f}", "0", "<= 10",
         ok(hr <= 10.0) if math.isfinite(hr) else ""),
        ("", "heading vs AUTO's own flight at the waypoints, max (deg)", f"{hd:.1f}", "0", "<= 10", ok(hd <= 10.0)),
        ("", "heading vs AUTO's rule on the same track, mid-leg, max (deg)", f"{hlr:.1f}", "0", "", ""),
        ("", "heading vs AUTO's own flight mid-leg, max (deg)", f"{hl:.1f}", "0", "", ""),
    ]


def _sim_mission(items, origin, autopilot="px4"):
    """(companion figures, AUTO figures, waypoint NED list, free-heading flags) in the simulator."""
    params = {k: v for k, (v, _) in personality(autopilot).params.items()}
    route = build_route(items, origin=origin, home=origin, autopilot=autopilot)
    lim, ceil = flight_limits(autopilot, params)
    rule = heading_rule(autopilot, params)
    c = drag_feedforward(autopilot, params)[0]
    plan = plan_route(route, "timeopt", lim, start=np.zeros(3), ceiling=ceil, heading=rule, start_yaw=0.0,
                      corridor_reserve_m=corridor_reserve(c > 0))     # as the app plans it
    t, p, y = fly_plan(plan, autopilot, drag_ff=c)
    wp = [(tg.position, tg.yaw_deg) for tg in route.targets if tg.kind == "waypoint"]
    w = np.array([q for q, _ in wp])
    comp = flight_figures(t, p, t, y[:, 0], y[:, 1], w, RADIUS)
    ry = rule_heading(items, origin, t, p, float(y[0, 0]), autopilot)
    by_rule = flight_figures(t, p, t, ry, np.zeros(len(t)), w, RADIUS)
    _, ta, tra, ya = fly_mission(autopilot, items, origin, home=origin[:2], timeout=plan.total_time * 3 + 60,
                                 sample=0.02, with_yaw=True)
    auto = flight_figures(ta, tra, ta, ya[:, 0], ya[:, 1], w, RADIUS)
    return comp, auto, [yd is None for _, yd in wp], plan, rule, by_rule


def simulator(data: Path) -> None:
    survey = read_qgc_wpl(data / "survey-px4.txt")
    origin = (survey[0].x, survey[0].y, 489.4)      # home: the takeoff item's place, the README's altitude
    north = [replace(it, param4=0.0) if it.command == 16 else it for it in survey]
    demo = read_mission(ROOT / "companion" / "data" / "demo_mission.plan")
    missions = [("shared survey (param4 NaN)", survey, origin), ("survey, param4 = 0", north, origin),
                ("demo mission", list(demo.items), tuple(demo.home))]
    rows = []
    for name, items, org in missions:
        comp, auto, free, plan, rule, by_rule = _sim_mission(items, org)
        rows += compare(name, comp, auto, free, math.degrees(rule.rate), by_rule)
        print(f"{name}: {plan.heading_line()}")
    table("calibrated simulator: companion vs the simulator's AUTO (PX4 defaults), first to last waypoint",
          ("mission", "metric", "companion", "AUTO", "target", ""), rows)


def _ulog_figures(path: Path, w: np.ndarray):
    log = load_px4_ulog(path)
    t, pos = (log.truth_t, log.truth_pos) if log.truth_t is not None else (log.t, log.pos)
    yaw = np.interp(log.rate_t, log.att_t, np.unwrap(log.yaw))
    return flight_figures(t, pos, log.rate_t, yaw, log.yaw_rate, w, RADIUS), log


def ulog_pair(auto_path: Path, comp_path: Path, mission: Path) -> None:
    """The ULog pair's figures side by side; the heading choice also against AUTO's rule run along
    the companion log's own estimated track (what PX4's rule reads), both at that track's closest
    approaches."""
    from companion.sim.geo import latlon_to_ned
    items = read_qgc_wpl(mission)

    def waypoints(log):
        return np.array([(*latlon_to_ned(it.x, it.y, log.ref[0], log.ref[1]), -it.z) for it in items if it.command == 16])
    a_log, c_log = load_px4_ulog(auto_path), load_px4_ulog(comp_path)
    auto, _ = _ulog_figures(auto_path, waypoints(a_log))
    w = waypoints(c_log)
    comp, _ = _ulog_figures(comp_path, w)
    yaw = np.interp(c_log.t, c_log.att_t, np.unwrap(c_log.yaw))
    ry = rule_heading(items, c_log.ref, c_log.t, c_log.pos, float(yaw[0]))
    by_rule = flight_figures(c_log.t, c_log.pos, c_log.t, ry, np.zeros(len(ry)), w, RADIUS)
    comp_est = flight_figures(c_log.t, c_log.pos, c_log.t, yaw, np.zeros(len(yaw)), w, RADIUS)
    free = [not math.isfinite(it.param4) for it in items if it.command == 16]
    rows = compare(comp_path.name, comp, auto, free, c_log.params.get("MPC_YAWRAUTO_MAX", 60.0), by_rule, comp_est)
    short = [n for n, f in ((comp_path.name, comp), (auto_path.name, auto)) if not math.isfinite(f.first_to_last_s)]
    note = f" ({', '.join(short)}: the flight did not reach the last waypoint; its figures run to the end of its log)" if short else ""
    table(f"ULog pair: {comp_path.name} vs {auto_path.name}{note}", ("log", "metric", "companion", "AUTO", "target", ""), rows)


def lag_tables(data: Path) -> None:
    """The real vehicle's lag behind its setpoint, by speed and by turn rate (both shared logs)."""
    for name, nav in (("survey-companion.ulg", 14), ("survey-auto.ulg", 3)):
        log = load_px4_ulog(data / name)
        a, b = log.nav_intervals(nav)[0]
        L = setpoint_lag(log, a + 2.0, b - 1.0)
        rows = []
        for key, edges, unit in (("speed", (1, 3, 5, 7, 11), "m/s"), ("turn_rate", (0, 0.05, 0.15, 0.4, 2), "rad/s")):
            x = np.abs(L[key])
            for lo, hi in zip(edges, edges[1:]):
                m = (x >= lo) & (x < hi)
                if m.sum() < 10:
                    continue
                rows.append((f"{key} {lo}-{hi} {unit}", int(m.sum()), f"{np.mean(L['speed'][m]):.1f}",
                             f"{-np.mean(L['along'][m]):.2f}", f"{np.mean(-L['along'][m] / L['speed'][m]):.2f}",
                             f"{np.percentile(np.abs(L['cross'][m]), 95):.2f}", f"{np.abs(L['cross'][m]).max():.2f}"))
        table(f"lag of the real vehicle behind its setpoint, {name} (SIH ground truth)",
              ("bin", "samples", "speed m/s", "behind m", "behind s", "cross p95 m", "cross max m"), rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "px4-sitl")
    ap.add_argument("--ulog-auto", type=Path)
    ap.add_argument("--ulog-companion", type=Path)
    ap.add_argument("--mission", type=Path)
    ap.add_argument("--no-sim", action="store_true")
    a = ap.parse_args()
    if not a.no_sim:
        simulator(a.data)
    auto = a.ulog_auto or a.data / "survey-auto.ulg"
    comp = a.ulog_companion or a.data / "survey-companion.ulg"
    mission = a.mission or a.data / "survey-px4.txt"
    if auto.exists() and comp.exists() and mission.exists():
        ulog_pair(auto, comp, mission)
        if a.ulog_auto is None and a.ulog_companion is None:
            lag_tables(a.data)
    else:
        print(f"\nno ULog pair ({auto}, {comp}, {mission}): skipped")


if __name__ == "__main__":
    main()
