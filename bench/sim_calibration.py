"""Calibration of the simulated vehicle against the PX4 SITL reference flights; prints tables.

    python bench/sim_calibration.py [--data ../shared/data/px4-sitl] [--fit] [--perf-seconds 10]

1. offboard replay (survey-companion.ulg): the logged trajectory_setpoint into the sim's default
   airframe + PX4 position controller; metric, sim, real log, bound;
2. --fit: the airframe grid fit (thrust lag, drag) behind the defaults in sim/dynamics.py;
3. AUTO (survey-auto.ulg + survey-px4.txt): our AUTO mode flying the survey vs PX4 flying it;
   with its heading: body yaw-rate p99 and RMS between the first and last survey waypoint;
   --fit also fits the yaw-rate lag and acceleration (both logs' vehicle_rates_setpoint -> body rate);
4. cost of a simulated second (physics + controller; full autopilot in AUTO; the real-time loop).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.sim.calibration import (  # noqa: E402
    README_SATURATION_SPEED,
    closest_approach,
    entry_times,
    fit_airframe,
    fit_yaw_rate_loop,
    fly_mission,
    load_px4_ulog,
    offboard_window,
    read_qgc_wpl,
    replay_setpoints,
    saturation_speed,
    track_metrics,
    waypoints_ned,
    yaw_rate_stats,
)
from companion.sim.dynamics import Airframe  # noqa: E402


def table(title: str, header: tuple, rows: list) -> None:
    print(f"\n{title}")
    w = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(str(h).ljust(w[i]) for i, h in enumerate(header)))
    for r in rows:
        print("  ".join(str(c).ljust(w[i]) for i, c in enumerate(r)))


def offboard(data: Path, fit: bool) -> None:
    log = load_px4_ulog(data / "survey-companion.ulg")
    t0, t1 = offboard_window(log)
    frame = Airframe()
    m = track_metrics(replay_setpoints(log, t0, t1, frame), log, t0, t1)
    floor = log.estimate_error_rms(t0, t1)
    vs = saturation_speed(frame, log.params)
    rows = [
        ("replayed window (s)", f"{t0:.1f}-{t1:.1f}", "", ""),
        ("estimate wander vs SIH truth (m)", "", f"{floor:.3f}", ""),
        ("position RMS sim - log (m)", f"{m['pos_rms']:.3f}", "0", f"<= {math.hypot(0.5, floor):.3f}"),
        ("position max sim - log (m)", f"{m['pos_max']:.3f}", "0", ""),
        ("top horizontal speed (m/s)", f"{m['vmax_sim']:.2f}", f"{m['vmax_log']:.2f}", "+-5 %"),
        ("lag at the speed limit (m)", f"{m['lag_sim']:.2f}", f"{m['lag_log']:.2f}", "+-20 %"),
        ("tracking RMS from the setpoint (m)", f"{m['track_rms_sim']:.2f}", f"{m['track_rms_log']:.2f}", "x0.5..x2"),
        ("saturation speed, 10.8 m/s setpoint (m/s)", f"{vs:.2f}", f"{README_SATURATION_SPEED} (README)", "+-5 %"),
    ]
    table(f"offboard replay, survey-companion.ulg, airframe {frame}", ("metric", "sim", "real log", "bound"), rows)
    if fit:
        best, grid = fit_airframe(log, t0, t1)
        grid.sort(key=lambda r: r[3])
        table("airframe fit (best 12 by position RMS; 'ok' = saturation within 5 % of 10.2 m/s)",
              ("tau s", "drag x SIH_KDV", "quad drag", "pos RMS m", "v_sat m/s", "ok"),
              [(f"{a:.2f}", f"{b:.2f}", f"{c:.3f}", f"{d:.3f}", f"{e:.2f}",
                "ok" if abs(e - README_SATURATION_SPEED) <= 0.05 * README_SATURATION_SPEED else "")
               for a, b, c, d, e in grid[:12]])
        print(f"best admissible: {best}")
        (tau, acc), yrows = fit_yaw_rate_loop([log, load_px4_ulog(data / "survey-auto.ulg")])
        yrows.sort(key=lambda r: r[2])
        table("yaw-rate loop fit (best 8; body rate RMS vs the logs, summed over both, deg/s)",
              ("yaw_tau s", "yaw_acc deg/s^2", "RMS"), [(f"{a:.2f}", f"{b:.0f}", f"{c:.2f}") for a, b, c in yrows[:8]])
        print(f"best: yaw_tau {tau} s, yaw_acc {math.degrees(acc):.0f} deg/s^2 (Airframe: {frame.yaw_tau} s, "
              f"{math.degrees(frame.yaw_acc):.0f} deg/s^2)")


def auto(data: Path) -> None:
    log = load_px4_ulog(data / "survey-auto.ulg")
    items = read_qgc_wpl(data / "survey-px4.txt")
    keys = ("MPC_XY_CRUISE", "MPC_ACC_HOR", "MPC_JERK_AUTO", "NAV_ACC_RAD")
    sim, t, track, yaw = fly_mission("px4", items, log.ref, home=(items[0].x, items[0].y), timeout=150.0,
                                     params={k: log.params[k] for k in keys}, sample=0.02, with_yaw=True)
    wps = waypoints_ned(items, log.ref)
    rad = log.params["NAV_ACC_RAD"]
    pts = [p for _, p in wps]
    li, si = entry_times(log.t, log.pos, pts, rad), entry_times(t, track, pts, rad)
    lc, sc = closest_approach(log.pos[log.t > li[0] - 20], pts), closest_approach(track, pts)
    rows = [(f"wp {s}", f"{a - si[0]:.2f}", f"{b - li[0]:.2f}", f"{c:.2f}", f"{d:.2f}")
            for (s, _), a, b, c, d in zip(wps, si, li, sc, lc)]
    table("AUTO survey: time since first survey waypoint (s), closest approach (m)",
          ("waypoint", "sim t", "PX4 t", "sim pass", "PX4 pass"), rows)
    dt_s, dt_l = si[-1] - si[0], li[-1] - li[0]
    cam_l = [p[:4] for _, c, p in log.commands if c == 206]
    cam_s = [p[:4] for _, c, p, _ in sim.vehicle_commands if c == 206]
    table("AUTO survey summary", ("metric", "sim", "real log", "bound"), [
        ("first-to-last survey waypoint (s)", f"{dt_s:.2f}", f"{dt_l:.2f}", f"+-10 % ({100 * (dt_s / dt_l - 1):+.1f} %)"),
        ("worst waypoint pass (m)", f"{max(sc):.2f}", f"{max(lc):.2f}", f"< NAV_ACC_RAD {rad}"),
        ("DO_SET_CAM_TRIGG_DIST params", str(cam_s), str(cam_l), "equal"),
        ("photos taken", str(len(sim.photos())), "-", ""),
        *_yaw_rows(log, t, yaw, li, si),
    ])


def _yaw_rows(log, t, yaw, li, si) -> list:
    lp, lr = yaw_rate_stats(log.window_yaw_rates(li[0], li[-1]))
    m = (t >= si[0]) & (t <= si[-1])
    sp, sr = yaw_rate_stats(yaw[m, 1])
    return [("yaw rate p99, first to last (deg/s)", f"{sp:.1f}", f"{lp:.1f}", f"+-20 % ({100 * (sp / lp - 1):+.1f} %)"),
            ("yaw rate RMS, first to last (deg/s)", f"{sr:.1f}", f"{lr:.1f}", f"+-20 % ({100 * (sr / lr - 1):+.1f} %)")]


def perf(seconds: float) -> None:
    from companion.sim.autopilot import SimAutopilot
    from companion.sim.personality import personality
    from companion.sim.vehicle import Limits, Target, VehicleModel
    rows = []
    params = {k: v for k, (v, _) in personality("px4").params.items()}
    v = VehicleModel(position=(0, 0, -20), params=params)
    tgt = Target(position=np.array([100.0, 0, -20]), velocity=np.array([5.0, 0, 0]))
    n, dt = int(seconds / 0.005), 0.005
    c0 = time.process_time()
    for _ in range(n):
        v.step(dt, tgt, Limits(), armed=True)
    rows.append(("vehicle + PX4 controller + estimator, 200 Hz", f"{100 * (time.process_time() - c0) / seconds:.2f} %"))
    sim = SimAutopilot("px4")
    items = _square_mission(sim.origin)
    sim.set_mission(items)
    sim._arm(True, False)
    sim._set_mode("AUTO.MISSION", source="bench")
    c0 = time.process_time()
    sim.step_sim(seconds)
    rows.append(("SimAutopilot physics in AUTO (no streams), 200 Hz", f"{100 * (time.process_time() - c0) / seconds:.2f} %"))
    for l in sim.links.values():
        l.close()
    with SimAutopilot("px4") as sim:
        sim.set_mission(items)
        with sim._lock:
            sim._arm(True, False)
            sim._set_mode("AUTO.MISSION", source="bench")
        c0 = time.process_time()
        time.sleep(seconds)
        cpu = time.process_time() - c0
        flown = sim.now
    rows.append((f"real-time SimAutopilot thread, AUTO, PX4 streams ({flown:.1f} sim s)", f"{100 * cpu / flown:.2f} %"))
    table(f"cost of one simulated second, share of one core ({seconds:.0f} s runs)", ("what", "CPU"), rows)


def _square_mission(origin):
    from companion.mission.model import MissionItem
    from companion.sim.geo import ned_to_latlon
    out = [MissionItem(0, 3, 22, z=20.0)]
    for i, (n, e) in enumerate([(60, 0), (60, 60), (0, 60), (0, 0)] * 3):
        lat, lon = ned_to_latlon(n, e, origin[0], origin[1])
        out.append(MissionItem(i + 1, 3, 16, x=lat, y=lon, z=20.0))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "px4-sitl")
    ap.add_argument("--fit", action="store_true", help="run the airframe grid fit (~15 s)")
    ap.add_argument("--perf-seconds", type=float, default=10.0)
    a = ap.parse_args()
    if (a.data / "survey-companion.ulg").exists():
        offboard(a.data, a.fit)
        auto(a.data)
    else:
        print(f"{a.data}: reference logs absent, calibration tables skipped")
    perf(a.perf_seconds)


if __name__ == "__main__":
    main()
