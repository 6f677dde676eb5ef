"""The heading planned with the path (flight/planning.attach_heading) by the autopilot's AUTO rule
(flight/limits.heading_rule), streamed with its rate (flight/streamer), and the drag feed-forward."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion import clock
from companion.flight.limits import drag_feedforward, flight_limits, heading_rule, default_params
from companion.flight.planning import plan_route
from companion.flight.streamer import TYPE_MASK_POS_VEL_ACC_YAW_RATE, Streamer
from companion.mission.model import Mission, MissionItem
from companion.mission.route import build_route, flown_deviation, polyline_distance
from planner.heading import turn_time, wrap_pi

from test_companion_streamer import FakeLink, setpoints  # noqa: E402  (tests/ is on the path)

ORIGIN = (47.397742, 8.545594, 488.0)
DLAT, DLON = 1 / 111195.0, 1 / (111195.0 * math.cos(math.radians(ORIGIN[0])))
LIM, CEIL = flight_limits("px4", default_params("px4"))


def mission(points, yaw=math.nan, autopilot="px4"):
    """Waypoints at 20 m, (north, east) metres from the origin; param4 = yaw on every one."""
    items = [MissionItem(i, 3, 16, 0.0, 0.0, 0.0, yaw, ORIGIN[0] + n * DLAT, ORIGIN[1] + e * DLON, 20.0)
             for i, (n, e) in enumerate(points)]
    if autopilot == "ardupilot":
        items = [MissionItem(0, 0, 16, x=ORIGIN[0], y=ORIGIN[1], z=ORIGIN[2])] + \
            [MissionItem(i + 1, it.frame, it.command, it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
             for i, it in enumerate(items)]
    return build_route(Mission(items), origin=ORIGIN, home=ORIGIN, autopilot=autopilot)


SQUARE = [(0, 0), (60, 0), (60, 60), (0, 60)]


def plan_of(route, autopilot="px4", params=None, **kw):
    rule = heading_rule(autopilot, params or {})
    return plan_route(route, "timeopt", LIM, ceiling=CEIL, heading=rule, **kw), rule


def test_rules_and_limits_are_read_with_their_units():
    px4 = heading_rule("px4", {})
    assert (px4.mode, px4.param4) == ("next_waypoint", True)
    assert math.degrees(px4.rate) == pytest.approx(60.0) and math.degrees(px4.acc) == pytest.approx(20.0)
    assert "MPC_YAW_MODE 0" in px4.describe()
    assert heading_rule("px4", {"MPC_YAW_MODE": 3}).mode == "along_track"
    assert heading_rule("px4", {"MPC_YAW_MODE": 1}).mode == "home"
    ap = heading_rule("ardupilot", {})
    # ATC_SLEW_YAW centideg/s, ATC_ACCEL_Y_MAX centideg/s^2, ATC_RATE_Y_MAX deg/s (0: no limit)
    assert (ap.mode, ap.param4) == ("next_waypoint", False)
    # the slew (or the rate limit) with the linear maxima's margin: the attitude loop overshoots it
    assert math.degrees(ap.rate) == pytest.approx(0.9 * 60.0) and math.degrees(ap.acc) == pytest.approx(270.0)
    assert math.degrees(heading_rule("ardupilot", {"ATC_RATE_Y_MAX": 30.0}).rate) == pytest.approx(0.9 * 30.0)
    assert heading_rule("ardupilot", {"WP_YAW_BEHAVIOR": 0}).mode == "hold"
    assert drag_feedforward("px4", {"SIH_KDV": 1.5, "SIH_MASS": 2.0})[0] == pytest.approx(0.75)
    assert drag_feedforward("px4", {})[0] == 0.0 and drag_feedforward("ardupilot", {"SIH_KDV": 1.0})[0] == 0.0


def test_heading_faces_each_leg_turns_through_the_corner_within_the_limits():
    route = mission(SQUARE)
    plan, rule = plan_of(route, start=np.array([0.0, 0.0, -20.0]), start_yaw=math.radians(-90.0))
    times = {tg.seq: t for tg, t in plan.target_times()}
    legs = [(0, 1, 0.0), (1, 2, 90.0), (2, 3, 180.0)]
    for a, b, bearing in legs:
        mid = 0.5 * (times[a] + times[b])
        assert math.degrees(abs(wrap_pi(plan.state(mid).yaw - math.radians(bearing)))) < 1.0, (a, b)
    # the turn at the corner (seq 1) has begun when the vehicle passes it (from entering its
    # acceptance radius, as AUTO switches), not after it; before that the leg's heading is held
    at = math.degrees(plan.state(times[1]).yaw)
    assert 0.1 < at < 45.0
    assert abs(math.degrees(plan.state(times[1] - 3.0).yaw)) < 1e-6
    # within MPC_YAWRAUTO_MAX / _ACC, and C^2: yaw rate is the derivative of the yaw (finite differences)
    rate, acc = plan.heading.peaks()
    assert rate <= rule.rate * (1 + 1e-6) and acc <= rule.acc * (1 + 1e-6)
    t = np.linspace(0.5, plan.total_time - 0.5, 400)
    y = np.unwrap([plan.state(x).yaw for x in t])
    fd = np.gradient(y, t)
    assert np.allclose(fd, [plan.state(x).yaw_rate for x in t], atol=0.02)
    assert "towards the next waypoint" in plan.heading_line()


def test_param4_is_an_absolute_heading_on_px4_and_ignored_by_ardupilot():
    north = mission(SQUARE, yaw=0.0)
    plan, _ = plan_of(north, start=np.array([0.0, 0.0, -20.0]), start_yaw=0.0)
    t = np.linspace(0.0, plan.total_time, 300)
    assert max(abs(plan.state(x).yaw) for x in t) < 1e-9           # PX4 AUTO holds north the whole mission
    ap_route = mission(SQUARE, yaw=0.0, autopilot="ardupilot")
    plan_ap, _ = plan_of(ap_route, "ardupilot", start=np.array([0.0, 0.0, -20.0]), start_yaw=0.0)
    times = {tg.seq: t for tg, t in plan_ap.target_times()}
    mid = 0.5 * (times[2] + times[3])                                # the east leg (items shift by home)
    assert math.degrees(wrap_pi(plan_ap.state(mid).yaw)) == pytest.approx(90.0, abs=1.0)


def test_a_replan_continues_the_heading_and_its_rate():
    route = mission(SQUARE)
    r0 = math.radians(40.0)
    plan, rule = plan_of(route, start=np.array([0.0, 0.0, -20.0]), start_yaw=1.0, start_yaw_rate=r0,
                         start_yaw_acc=math.radians(5.0))
    s = plan.heading_state(0.0)
    assert s == pytest.approx((1.0, r0, math.radians(5.0)))
    rate, acc = plan.heading.peaks()
    assert rate <= max(rule.rate, r0) * (1 + 1e-6) and acc <= rule.acc * (1 + 1e-6)


def test_stream_sends_the_planned_heading_with_its_yawspeed_and_the_drag_feedforward():
    link = FakeLink()
    route = mission([(0, 0), (12, 0), (12, 12)])
    plan, rule = plan_of(route, start=np.array([0.0, 0.0, -20.0]), start_yaw=0.0)
    s = Streamer(link, rate_hz=50, drag_ff=0.5).start((0.0, 0.0, -20.0), yaw=0.0)
    t0 = clock.monotonic() + 0.1
    s.set_plan(plan, t0)
    assert s.wait_done(plan.total_time + 5)
    clock.sleep(0.3)
    s.stop()
    s.join()
    msgs = [m for t, m in setpoints(link) if t >= t0]
    assert {m.type_mask for m in msgs} == {TYPE_MASK_POS_VEL_ACC_YAW_RATE}
    turning = 0
    for m in msgs[::5]:
        st = plan.state(s._t_boot + m.time_boot_ms / 1000.0 - t0)
        assert abs(wrap_pi(m.yaw - st.yaw)) < 0.02 and m.yaw_rate == pytest.approx(st.yaw_rate, abs=0.02)
        if st.phase == "moving":
            assert (m.afx, m.afy) == pytest.approx(tuple(st.acceleration[:2] + 0.5 * st.velocity[:2]), abs=0.08)
        turning += abs(m.yaw_rate) > 0.1
    assert turning > 3
    yaws = np.unwrap([m.yaw for m in msgs])
    # never a step: each message turns at most what the yaw rate allows since the one before
    # (50 Hz ticks; a tick late under load carries the time it waited)
    dt = np.maximum(np.diff([m.time_boot_ms for m in msgs]) / 1000.0, 0.02)
    assert np.all(np.abs(np.diff(yaws)) <= rule.rate * dt * 1.5), np.abs(np.diff(yaws)).max()
    assert math.degrees(wrap_pi(yaws[-1])) == pytest.approx(90.0, abs=1.0)


def test_a_hold_brakes_a_turn_instead_of_stopping_it_dead():
    link = FakeLink()
    s = Streamer(link, rate_hz=50).start((0.0, 0.0, -20.0), yaw=0.0)
    s._yaw_rate = math.radians(50.0)                       # mid-turn when the hold comes
    s.hold()
    clock.sleep(4.0)
    s.stop()
    s.join()
    rates = [m.yaw_rate for _, m in setpoints(link)]
    assert rates[1] > math.radians(45.0)                    # braked, not stopped in one tick
    assert abs(rates[-1]) < math.radians(1.0)
    assert np.abs(np.diff(rates[1:])).max() <= s.yaw_acc_max * 0.02 * 2.5   # (the first tick went before)


def test_flown_deviation_measures_the_track_between_first_and_last_waypoint():
    w = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0]])
    track = np.array([[-5.0, 3, 0], [0, 0.5, 0], [5, 1.5, 0], [10, 0.5, 0], [13, 5, 0], [10, 10, 0], [3, 20, 0]])
    assert polyline_distance(track[2:3], w).tolist() == [1.5]
    # the first point (before the first sphere) and the last (after the last) do not count
    assert flown_deviation(track, w, [1.0, 1.0, 1.0]) == pytest.approx(3.0)
    assert flown_deviation(track[:1], w, [1.0, 1.0, 1.0]) is None
    # a loop: the last waypoint is also the first; the window ends on its second visit
    loop = np.array([[0.0, 0, 0], [10, 0, 0], [0, 0, 0]])
    out_and_back = np.array([[0.0, 0, 0], [5, 3, 0], [10, 0, 0], [5, -4, 0], [0, 0, 0], [0, 9, 0]])
    assert flown_deviation(out_and_back, loop, [1.0, 1.0, 1.0]) == pytest.approx(4.0)


def test_a_handover_mid_turn_continues_the_streamed_heading_and_rate():
    """Re-plan while the heading turns: the new plan starts from yaw_state_at(hand-over), as the
    app does it; the stream shows no step in the heading or its rate at the switch."""
    link = FakeLink()
    first, rule = plan_of(mission([(0, 0), (15, 0), (15, 15), (0, 15)]), start=np.array([0.0, 0.0, -20.0]),
                          start_yaw=0.0)
    times = {tg.seq: t for tg, t in first.target_times()}
    s = Streamer(link, rate_hz=50).start((0.0, 0.0, -20.0), yaw=0.0)
    t0 = clock.monotonic() + 0.1
    s.set_plan(first, t0)
    turn = times[1] + 1.0                                   # in the middle of the turn at the first corner
    handover = t0 + turn
    clock.sleep(max(0.0, handover - 0.3 - clock.monotonic()))
    pos, vel, acc = s.state_at(handover)
    yaw = s.yaw_state_at(handover)
    assert abs(yaw[1]) > math.radians(5.0)                  # really mid-turn
    second = plan_route(mission([(15, 0), (15, 15), (30, 15)]), "timeopt", LIM, ceiling=CEIL, heading=rule,
                        start=pos, start_velocity=vel, start_acceleration=acc, start_yaw=yaw[0],
                        start_yaw_rate=yaw[1], start_yaw_acc=yaw[2])
    s.set_plan(second, handover)
    clock.sleep(max(0.0, handover + 1.0 - clock.monotonic()))
    s.stop()
    s.join()
    msgs = [(t, m) for t, m in setpoints(link) if handover - 0.5 <= t <= handover + 0.5]
    yaws = np.unwrap([m.yaw for _, m in msgs])
    rates = np.array([m.yaw_rate for _, m in msgs])
    assert len(msgs) > 30
    assert np.abs(np.diff(yaws)).max() <= rule.rate * 0.02 * 1.6
    assert np.abs(np.diff(rates)).max() <= rule.acc * 0.02 * 2.5


def closest_approaches(plan):
    """seq -> plan time of the closest approach (horizontal) near each target's break."""
    out = {}
    for tg, tb in plan.target_times():
        t = np.linspace(max(0.0, tb - 3.0), min(plan.total_time, tb + 3.0), 601)
        d = [math.hypot(*(plan.state(x).position[:2] - tg.position[:2])) for x in t]
        out[tg.seq] = float(t[int(np.argmin(d))])
    return out


def rule_heading_along(plan, points, t):
    """PX4 AUTO's heading rule (the simulator's independent re-statement, companion/sim/auto_mission)
    driven along the plan's positions: the heading AUTO would choose on this very path."""
    from companion.sim.auto_mission import AutoConfig, AutoMission
    items = [MissionItem(i, 3, 16, 0.0, 0.0, 0.0, math.nan, ORIGIN[0] + n * DLAT, ORIGIN[1] + e * DLON, 20.0)
             for i, (n, e) in enumerate(points)]
    m = AutoMission(items, ORIGIN, (0.0, 0.0, 0.0), AutoConfig.from_params("px4", {}),
                    vehicle_pos=tuple(plan.state(0.0).position), vehicle_yaw=plan.state(0.0).yaw)
    out = [m.yaw_sp]
    for a, b in zip(t[:-1], t[1:]):
        m.step(b - a, tuple(plan.state(b).position), (0.0, 0.0, 0.0))
        out.append(m.yaw_sp)
    return np.array(out)


def test_close_corners_get_the_time_the_heading_turn_needs():
    """A reversal at A and the next waypoint B 10 m on (a survey's end): the heading cannot turn
    180 deg at MPC_YAWRAUTO_MAX / _ACC in the time the path alone takes from A to B, so that
    stretch is slowed until it can; at both passes the planned heading is AUTO's rule's on the
    same path (the simulator's AUTO logic, an independent statement of it) within the planner's
    tolerance; the path keeps its limits."""
    from companion.flight.planning import HEADING_PASS_TOL, _plan_path
    points = [(0, 0), (0, 50), (0, 40), (0, 0)]
    route = mission(points)
    plan, rule = plan_of(route, start=np.array([0.0, 0.0, -20.0]), start_yaw=math.radians(90.0))
    fast = _plan_path(route, "timeopt", LIM, start=np.array([0.0, 0.0, -20.0]), ceiling=CEIL)
    ca, before = closest_approaches(plan), closest_approaches(fast)
    assert any("close corners" in n for n in plan.notes)
    assert ca[2] - ca[1] > before[2] - before[1] + 0.5              # A to B given more time
    assert plan.total_time - fast.total_time <= 3.5                  # and no more than that costs
    t = np.arange(0.0, plan.total_time, 0.02)
    ref = rule_heading_along(plan, points, t)
    tol = 10.0                 # issue 18's target; the planner aims at HEADING_PASS_TOL on its own statement of the rule
    assert math.degrees(HEADING_PASS_TOL) < tol
    for seq in (1, 2):
        k = int(np.searchsorted(t, ca[seq]))
        assert abs(math.degrees(wrap_pi(plan.state(t[k]).yaw - ref[k]))) <= tol, seq
    assert abs(math.degrees(wrap_pi(plan.state(ca[2]).yaw + math.pi / 2))) <= tol   # facing the new leg at B
    for pl in plan.legs:
        assert pl.trajectory.report.within_limits
    rate, acc = plan.heading.peaks()
    assert rate <= rule.rate * (1 + 1e-6) and acc <= rule.acc * (1 + 1e-6)


def test_turn_window_places_a_turn_between_two_passes():
    """The three cases of planning.turn_window, checked on the profile planner.heading makes of
    the turn it places (the turn's share at a time, not the placement's own arithmetic)."""
    from companion.flight.planning import HEADING_PASS_TOL, turn_window
    from planner.heading import YawLimits, plan_heading
    lim = YawLimits(math.radians(60.0), math.radians(20.0))
    d = math.pi / 2
    share = lambda start, t: plan_heading([0.0, start], [0.0, d], lim, start_yaw=0.0)(t) / d   # noqa: E731
    assert turn_window(10.0, 10.5, 30.0, d, lim) == (10.0, 0.0)            # room: AUTO's own start
    s, missing = turn_window(10.0, 10.5, 30.0, d, lim, 0.2)                # AUTO's rule 20 % through at A
    assert missing == 0.0 and share(s, 10.5) == pytest.approx(0.2, abs=1e-6)
    s, missing = turn_window(10.0, 10.5, 12.5, d, lim, 0.2)                # B 2 s after A: too short
    tol = HEADING_PASS_TOL / d
    err_a, err_b = share(s, 10.5) - 0.2, 1.0 - share(s, 12.5)
    assert missing > 0 and err_a == pytest.approx(err_b, abs=1e-6) and err_a > tol
    s, again = turn_window(10.0, 10.5, 12.5 + missing, d, lim, 0.2)        # given the time it lacked
    assert again == pytest.approx(0.0, abs=1e-9)
    assert abs(share(s, 10.5) - 0.2) <= tol + 1e-6 and 1.0 - share(s, 12.5 + missing) <= tol + 1e-6
