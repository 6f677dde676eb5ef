"""The simulated vehicle against real PX4 SITL flights (../shared/data/px4-sitl, see its README).

(a) the companion's offboard flight: its logged trajectory_setpoint replayed into the sim's
    default airframe + PX4 position controller from the logged state must give the logged track;
(b) PX4 flying the survey in AUTO.MISSION: our AUTO mode flying the same file must take about
    as long between the first and last survey waypoints, pass every waypoint within the
    acceptance radius and issue the same camera commands at the same items.
Bounds (why these numbers):
  position RMS <= sqrt(0.5^2 + e^2), e = the logged estimate's own wander about SIH ground truth
  (measured from the log, ~0.3 m): the replay is compared with an estimate, not with the truth;
  top horizontal speed within 5 %; mean lag behind the setpoint at the speed limit within 20 %;
  saturation speed within 5 % of the README's 10.2 m/s; AUTO first-to-last time within 10 %.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from shared_data import shared_file

pytest.importorskip("pyulog", reason="pyulog is needed to read the reference ULogs")

from companion.sim.calibration import (  # noqa: E402
    README_SATURATION_SPEED,
    closest_approach,
    entry_times,
    fly_mission,
    load_px4_ulog,
    offboard_window,
    read_qgc_wpl,
    replay_setpoints,
    saturation_speed,
    track_metrics,
    waypoints_ned,
)
from companion.sim.dynamics import Airframe  # noqa: E402

CAM_TRIGG_DIST = 206


@pytest.fixture(scope="module")
def companion_log():
    return load_px4_ulog(shared_file("px4-sitl", "survey-companion.ulg"))


@pytest.fixture(scope="module")
def auto_log():
    return load_px4_ulog(shared_file("px4-sitl", "survey-auto.ulg"))


@pytest.fixture(scope="module")
def replay(companion_log):
    t0, t1 = offboard_window(companion_log)
    r = replay_setpoints(companion_log, t0, t1, Airframe())      # the sim's default airframe
    return r, track_metrics(r, companion_log, t0, t1), (t0, t1)


def test_replayed_offboard_setpoints_give_the_logged_track(companion_log, replay):
    r, m, (t0, t1) = replay
    assert t1 - t0 > 30 and len(r["t"]) > 1000           # the whole airborne offboard part was replayed
    floor = companion_log.estimate_error_rms(t0, t1)
    assert 0.0 < floor < 0.6
    assert m["pos_rms"] <= math.hypot(0.5, floor), m
    assert abs(m["vmax_sim"] - m["vmax_log"]) <= 0.05 * m["vmax_log"], m
    assert abs(m["lag_sim"] - m["lag_log"]) <= 0.20 * m["lag_log"], m
    assert m["vmax_log"] > 8.0 and m["lag_log"] > 3.0    # the check is made where the vehicle is saturated
    # the companion's own figure, distance from the setpoint, on the same setpoints: within a
    # factor 2 of real PX4's (issue 11's target), and not trivially small
    assert 0.5 * m["track_rms_log"] <= m["track_rms_sim"] <= 2.0 * m["track_rms_log"], m
    assert m["track_rms_log"] > 1.0, m


def test_ideal_tracking_would_fail_the_same_check(companion_log, replay):
    """The bound is discriminating: a vehicle that follows the setpoint (the old ideal model's
    behaviour) misses the logged lag by far more than 20 %."""
    _, m, (t0, t1) = replay
    stiff = Airframe(thrust_max=200.0, drag_lin=0.0, tau=0.01)   # 10 g of thrust, no drag
    mi = track_metrics(replay_setpoints(companion_log, t0, t1, stiff, params={"MPC_TILTMAX_AIR": 85.0}),
                       companion_log, t0, t1)
    assert abs(mi["lag_sim"] - mi["lag_log"]) > 0.20 * mi["lag_log"]
    assert mi["pos_rms"] > m["pos_rms"]


def test_saturation_speed_at_default_tilt_matches_the_sih_vehicle(companion_log):
    v = saturation_speed(Airframe(), companion_log.params)
    assert abs(v - README_SATURATION_SPEED) <= 0.05 * README_SATURATION_SPEED
    assert v < 10.8 - 0.3                         # the 10.8 m/s setpoint is not followed
    lower = saturation_speed(Airframe(), {**companion_log.params, "MPC_TILTMAX_AIR": 30.0})
    assert lower < 0.75 * v                       # the tilt limit is what saturates it


@pytest.fixture(scope="module")
def survey(auto_log):
    items = read_qgc_wpl(shared_file("px4-sitl", "survey-px4.txt"))
    home = (items[0].x, items[0].y)
    sim, t, track = fly_mission("px4", items, auto_log.ref, home=home, timeout=150.0,
                                params={k: auto_log.params[k] for k in ("MPC_XY_CRUISE", "MPC_ACC_HOR",
                                                                         "MPC_JERK_AUTO", "NAV_ACC_RAD")})
    return items, sim, t, track


def test_auto_survey_time_first_to_last_waypoint_matches_px4(auto_log, survey):
    items, sim, t, track = survey
    wps = waypoints_ned(items, auto_log.ref)
    rad = auto_log.params["NAV_ACC_RAD"]
    log_in = entry_times(auto_log.t, auto_log.pos, [p for _, p in wps], rad)
    sim_in = entry_times(t, track, [p for _, p in wps], rad)
    assert None not in log_in and None not in sim_in
    log_dt, sim_dt = log_in[-1] - log_in[0], sim_in[-1] - sim_in[0]
    assert 35.0 < log_dt < 50.0                               # README: 42.2 s measured on the GCS link
    assert abs(sim_dt - log_dt) <= 0.10 * log_dt, (sim_dt, log_dt)
    assert sim.mode == "AUTO.RTL"                            # the mission's last item handed over to RTL


def test_auto_survey_passes_every_waypoint_within_acceptance(auto_log, survey):
    items, sim, t, track = survey
    wps = waypoints_ned(items, auto_log.ref)
    rad = auto_log.params["NAV_ACC_RAD"]
    assert max(closest_approach(track, [p for _, p in wps])) < rad
    assert [s for _, s, _ in sim.mission_reached if s in {q for q, _ in wps}] == [q for q, _ in wps]


def test_auto_survey_issues_the_logged_camera_commands_at_the_same_items(auto_log, survey):
    items, sim, t, track = survey
    wps = waypoints_ned(items, auto_log.ref)
    rad = auto_log.params["NAV_ACC_RAD"]

    def after_waypoint(tt, pos, cmd_times):
        """The waypoint whose acceptance radius was entered last before each command."""
        ins = entry_times(tt, pos, [p for _, p in wps], rad)
        return [max((s for (s, _), ti in zip(wps, ins) if ti is not None and ti <= c + 0.05), default=None)
                for c in cmd_times]

    log_cmds = [(ct, p) for ct, c, p in auto_log.commands if c == CAM_TRIGG_DIST]
    sim_cmds = [(ct, p) for ct, c, p, _ in sim.vehicle_commands if c == CAM_TRIGG_DIST]
    assert [p[:4] for _, p in sim_cmds] == [p[:4] for _, p in log_cmds]
    assert [p[0] for _, p in log_cmds] == [25.0, 25.0, 25.0, 0.0]
    assert after_waypoint(t, track, [c for c, _ in sim_cmds]) == \
        after_waypoint(auto_log.t, auto_log.pos, [c for c, _ in log_cmds])
    assert [s for _, c, _, s in sim.vehicle_commands if c == CAM_TRIGG_DIST] == \
        [it.seq for it in items if it.command == CAM_TRIGG_DIST]
    # the camera really shot: once per command with "trigger now", and about every 25 m between
    photos = sim.photos()
    assert len(photos) >= 5
    pos = np.array([p for _, p in photos])
    gaps = np.hypot(*np.diff(pos[:, :2], axis=0).T)
    assert gaps.max() < 25.0 + 2.0


# ---------------------------------------------------------------- yaw (issue 18)
from companion.sim.calibration import fit_yaw_rate_loop, yaw_rate_stats  # noqa: E402


def test_the_yaw_rate_lag_fit_lands_on_the_airframe_defaults_and_reproduces_the_logged_rates(companion_log, auto_log):
    (tau, acc), rows = fit_yaw_rate_loop([companion_log, auto_log], taus=(0.2, 0.35, 0.5),
                                         accs_deg=(120, 240, 360))
    a = Airframe()
    assert tau == pytest.approx(a.yaw_tau) and acc == pytest.approx(a.yaw_acc)
    best = min(r[2] for r in rows)
    assert best < 6.0                                      # deg/s summed RMS, both logs
    # a stiffer airframe (shorter lag, more yaw torque) is clearly off the same logs
    assert max(r[2] for r in rows if r[0] == 0.2 and r[1] == 360) > 1.2 * best


def test_auto_survey_yaw_rate_p99_and_rms_within_20_percent_of_px4(auto_log):
    items = read_qgc_wpl(shared_file("px4-sitl", "survey-px4.txt"))
    sim, t, track, yaw = fly_mission("px4", items, auto_log.ref, home=(items[0].x, items[0].y), timeout=150.0,
                                     params={k: auto_log.params[k] for k in ("MPC_XY_CRUISE", "MPC_ACC_HOR",
                                                                              "MPC_JERK_AUTO", "NAV_ACC_RAD")},
                                     sample=0.02, with_yaw=True)
    wps = [p for _, p in waypoints_ned(items, auto_log.ref)]
    li, si = entry_times(auto_log.t, auto_log.pos, wps, 2.0), entry_times(t, track, wps, 2.0)
    log_p99, log_rms = yaw_rate_stats(auto_log.window_yaw_rates(li[0], li[-1]))
    m = (t >= si[0]) & (t <= si[-1])
    sim_p99, sim_rms = yaw_rate_stats(yaw[m, 1])
    assert 50.0 < log_p99 < 70.0                          # the issue's 61 deg/s: AUTO turns at MPC_YAWRAUTO_MAX
    assert abs(sim_p99 - log_p99) <= 0.2 * log_p99, (sim_p99, log_p99)
    assert abs(sim_rms - log_rms) <= 0.2 * log_rms, (sim_rms, log_rms)
    # AUTO's heading on each survey line is the line's bearing (MPC_YAW_MODE 0): mid-line, both agree
    for a, b in ((1, 2), (5, 6)):
        tm = 0.5 * (si[a] + si[b])
        d = np.subtract(wps[b], wps[a])
        k = int(np.searchsorted(t, tm))
        err = (yaw[k, 0] - math.atan2(d[1], d[0]) + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(err)) < 10.0


def test_companion_survey_in_the_calibrated_sim_keeps_corridor_and_yaw_limits_and_beats_auto(auto_log, survey):
    """The companion's plan of the shared survey flown through the calibrated vehicle (simulated
    time, the streamer's 50 Hz): ground truth within the 2 m corridor, yaw-rate p99 within
    MPC_YAWRAUTO_MAX, first to last waypoint no slower than the simulator's AUTO; without the drag
    feed-forward the vehicle swings wider after the corners."""
    from companion.flight.limits import drag_feedforward, flight_limits, heading_rule
    from companion.flight.planning import corridor_reserve, plan_route
    from companion.mission.route import build_route
    from companion.sim.calibration import flight_figures, fly_plan
    from companion.sim.personality import personality
    items, sim, t_auto, track_auto = survey
    params = {k: v for k, (v, _) in personality("px4").params.items()}
    origin = (items[0].x, items[0].y, auto_log.ref[2])
    route = build_route(items, origin=origin, home=origin, autopilot="px4")
    lim, ceil = flight_limits("px4", params)
    c = drag_feedforward("px4", params)[0]
    assert c == pytest.approx(1.0)                        # SIH_KDV / SIH_MASS of the simulated SIH airframe
    plan = plan_route(route, "timeopt", lim, start=np.zeros(3), ceiling=ceil, heading=heading_rule("px4", params),
                      start_yaw=0.0, corridor_reserve_m=corridor_reserve(True))
    w = np.array([tg.position for tg in route.targets if tg.kind == "waypoint"])
    t, p, y = fly_plan(plan, drag_ff=c)
    f = flight_figures(t, p, t, y[:, 0], y[:, 1], w, 2.0)
    wps = [q for _, q in waypoints_ned(items, auto_log.ref)]
    si = entry_times(t_auto, track_auto, wps, 2.0)
    assert f.corridor_max_m <= 2.0, f
    assert f.yaw_rate_p99 <= 60.0, f
    assert f.first_to_last_s <= si[-1] - si[0], (f, si[-1] - si[0])
    t0, p0, y0 = fly_plan(plan, drag_ff=0.0)
    f0 = flight_figures(t0, p0, t0, y0[:, 0], y0[:, 1], w, 2.0)
    assert f0.corridor_max_m > f.corridor_max_m + 0.4, (f0.corridor_max_m, f.corridor_max_m)
