"""Geodesy, mission -> route rules, limits and planning within them."""
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import planner
from companion.flight.limits import Limits
from companion.flight.planning import PlanningError, plan_route
from companion.mavlink.dialect import mavlink
from companion.mission.geodesy import EARTH_RADIUS_M, LocalProjection
from companion.mission.model import Mission, MissionItem
from companion.mission.route import RouteError, build_route

ORIGIN = (47.397742, 8.545594, 488.0)
HOME = (47.397842, 8.545694, 490.0)   # 11 m N, 7.5 m E and 2 m above the EKF origin


def haversine(lat1, lon1, lat2, lon2):
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(math.sqrt(a))


# --- geodesy --------------------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.floats(-80, 80), st.floats(-179, 179), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2))
def test_projection_is_azimuthal_equidistant_and_invertible(lat0, lon0, dlat, dlon):
    p = LocalProjection(lat0, lon0)
    lat, lon = lat0 + dlat, ((lon0 + dlon + 180) % 360) - 180
    n, e = p.to_ne(lat, lon)
    # distance from the origin is the great-circle distance (what "equidistant" means)
    assert math.hypot(n, e) == pytest.approx(haversine(lat0, lon0, lat, lon), rel=1e-7, abs=1e-6)
    lat2, lon2 = p.to_latlon(n, e)
    assert lat2 == pytest.approx(lat, abs=1e-9)
    assert ((lon2 - lon + 180) % 360 - 180) == pytest.approx(0.0, abs=1e-9)


def test_projection_axes_and_altitude():
    p = LocalProjection(*ORIGIN)
    ned = p.to_ned(ORIGIN[0] + 1e-3, ORIGIN[1], ORIGIN[2] + 10.0)
    assert ned[0] == pytest.approx(EARTH_RADIUS_M * math.radians(1e-3), rel=1e-9)
    assert abs(ned[1]) < 1e-9 and ned[2] == pytest.approx(-10.0)
    east = p.to_ned(ORIGIN[0], ORIGIN[1] + 1e-3, ORIGIN[2])
    assert east[1] > 0 and abs(east[0]) < 0.01


# --- route ---------------------------------------------------------------------------------------

def wp(seq, dn, de, alt, frame=3, cmd=16, **kw):
    lat = ORIGIN[0] + dn / (EARTH_RADIUS_M * math.pi / 180)
    lon = ORIGIN[1] + de / (EARTH_RADIUS_M * math.pi / 180 * math.cos(math.radians(ORIGIN[0])))
    return MissionItem(seq, frame, cmd, x=lat, y=lon, z=alt, **kw)


def route(items, **kw):
    kw.setdefault("origin", ORIGIN)
    kw.setdefault("home", HOME)
    return build_route(Mission(items), **kw)


def test_frames_relative_and_amsl_agree_and_use_the_ekf_origin_not_home():
    rel = route([wp(0, 0, 0, 10.0, frame=3), wp(1, 30, 0, 10.0, frame=6)])
    amsl = route([wp(0, 0, 0, HOME[2] + 10.0, frame=0), wp(1, 30, 0, HOME[2] + 10.0, frame=5)])
    for r in (rel, amsl):
        w = r.legs[0].waypoints
        assert w[0, 2] == pytest.approx(-(HOME[2] + 10.0 - ORIGIN[2]))  # 12 m above the origin
        assert w[1, 0] == pytest.approx(30.0, abs=1e-3)
    np.testing.assert_allclose(rel.legs[0].waypoints, amsl.legs[0].waypoints, atol=1e-6)


def test_frame_3_inside_mission_item_int_with_1e7_integers_is_read_as_degrees():
    item = wp(0, 100, 50, 15.0, frame=3)
    x, y = item.wire_xy()
    msg = mavlink.MAVLink_mission_item_int_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, x, y, 15.0, 0)
    back = MissionItem.from_wire(msg, is_int=True)
    r = route([wp(0, 0, 0, 15.0), back])
    assert r.legs[0].waypoints[1, :2] == pytest.approx([100.0, 50.0], abs=0.02)


def test_hold_takeoff_and_end_actions_split_the_route():
    items = [wp(0, 0, 0, 10, cmd=22), wp(1, 20, 0, 10), wp(2, 20, 20, 10, param1=5.0, param2=3.0),
             wp(3, 0, 20, 10), MissionItem(4, 2, 20)]
    r = route(items)
    assert [leg.kind for leg in r.legs] == ["takeoff", "cruise", "cruise"]
    takeoff = r.legs[0].waypoints
    assert takeoff[0, 2] == pytest.approx(-(HOME[2] - ORIGIN[2]))  # starts on the ground at home altitude
    assert takeoff[1, 2] == pytest.approx(-(HOME[2] + 10 - ORIGIN[2]))
    assert r.legs[1].hold_s == 5.0 and r.legs[1].targets[-1].acceptance_radius == 3.0
    assert r.end_action == "rtl"
    assert r.takeoff_altitude == pytest.approx(10.0)


def test_land_flies_to_above_the_land_point_then_lands():
    r = route([wp(0, 0, 0, 10), wp(1, 20, 0, 10), wp(2, 20, 30, 0, cmd=21)])
    assert r.end_action == "land"
    last = r.legs[-1].waypoints[-1]
    assert last[:2] == pytest.approx([20.0, 30.0], abs=1e-3)
    assert last[2] == pytest.approx(r.legs[-1].waypoints[-2][2])  # at cruise altitude, landing is the autopilot's


def test_ardupilot_item_0_is_home_and_is_skipped_with_a_note():
    home_item = MissionItem(0, 0, 16, x=HOME[0], y=HOME[1], z=HOME[2])
    r = build_route(Mission([home_item, wp(1, 0, 0, 10), wp(2, 20, 0, 10)]), origin=ORIGIN, autopilot="ardupilot")
    assert len(r.targets) == 2 and r.targets[0].seq == 1
    assert r.home == (HOME[0], HOME[1], HOME[2])
    assert any("home" in n for n in r.notes)


def test_do_change_speed_limits_the_following_legs():
    items = [wp(0, 0, 0, 10), wp(1, 20, 0, 10), MissionItem(2, 2, 178, param1=1, param2=2.0),
             wp(3, 40, 0, 10), wp(4, 60, 0, 10)]
    r = route(items)
    assert r.legs[0].v_horizontal is None and r.legs[1].v_horizontal == 2.0
    plan = plan_route(r, "tvp", Limits(v_horizontal=8, a_horizontal=3, v_up=2, v_down=1, a_up=2, a_down=2))
    assert plan.legs[0].trajectory.max_speed > 2.5
    assert plan.legs[1].trajectory.max_speed == pytest.approx(2.0, rel=1e-3)


def test_repeated_points_are_merged_with_a_note():
    r = route([wp(0, 0, 0, 10), wp(1, 20, 0, 10), wp(2, 20, 0.01, 10), wp(3, 40, 0, 10)])
    assert len(r.targets) == 3
    assert any("same place" in n for n in r.notes)


def test_action_items_become_route_actions_placed_after_the_waypoint_before_them():
    r = route([wp(0, 0, 0, 10), MissionItem(1, 2, 2000), MissionItem(2, 2, 206, param1=5), wp(3, 20, 0, 10),
               MissionItem(4, 2, 179)])  # DO_SET_HOME: not an action, still skipped
    assert len(r.targets) == 2
    assert [(a.item.seq, a.anchor_seq, a.kind) for a in r.actions] == [(1, 0, "camera"), (2, 0, "camera")]
    assert r.actions[0].anchor == pytest.approx(r.targets[0].position)
    assert sum("does not move" in n for n in r.notes) == 1


@pytest.mark.parametrize("item,match", [
    (MissionItem(1, 2, 177, param1=0, param2=-1), "loop forever"),
    (MissionItem(1, 2, 177, param1=9, param2=2), "not in the mission"),
    (wp(1, 10, 0, 10, frame=10), "terrain"),
    (wp(1, 10, 0, 10, frame=1), "frame 1"),
    (MissionItem(1, 3, 83, x=47.4, y=8.5, z=10), "not supported"),
    (MissionItem(1, 3, 31337, x=47.4, y=8.5, z=10), "not supported"),
    (MissionItem(1, 3, 16, x=95.0, y=8.5, z=10), "outside"),
    (MissionItem(1, 3, 16, x=float("nan"), y=8.5, z=10), "no latitude"),
    (wp(1, 10, 0, float("nan")), "no altitude"),
    (wp(1, 200_000, 0, 10), "km from the EKF origin"),
    (MissionItem(1, 2, 192), "changes the path"),
])
def test_what_cannot_be_flown_is_refused_clearly(item, match):
    with pytest.raises(RouteError, match=match):
        route([wp(0, 0, 0, 10), item, wp(2, 20, 0, 10)])


def test_relative_altitude_without_home_is_refused():
    with pytest.raises(RouteError, match="home is unknown"):
        build_route(Mission([wp(0, 0, 0, 10), wp(1, 20, 0, 10)]), origin=ORIGIN, home=None)


def test_empty_mission_and_unknown_origin_are_refused():
    with pytest.raises(RouteError, match="no items"):
        route([])
    with pytest.raises(RouteError, match="EKF origin"):
        route([wp(0, 0, 0, 10)], origin=None)


# --- planning ------------------------------------------------------------------------------------

LIM = Limits(v_horizontal=6.0, a_horizontal=3.0, v_up=2.5, v_down=1.2, a_up=2.0, a_down=1.5)


def test_plan_keeps_horizontal_and_vertical_limits_separately():
    # a long descent and a long horizontal run: each must hit its own limit, not the other's
    # (high enough that the path's undershoot below the 35 m points stays clear of the ground)
    r = route([wp(0, 0, 0, 60), wp(1, 5, 0, 35), wp(2, 80, 0, 35), wp(3, 80, 10, 55)])
    plan = plan_route(r, "optimal", LIM)
    traj = plan.legs[0].trajectory
    vz_min, vz_max = traj.axis_extremes(1, 2)
    assert vz_max <= LIM.v_down * (1 + 1e-6)   # descent (NED +z) within MPC_Z_VEL_MAX_DN-like bound
    assert -vz_min <= LIM.v_up * (1 + 1e-6)
    assert traj.peak_norm(1, (0, 1)) <= LIM.v_horizontal * (1 + 1e-6)
    az_min, az_max = traj.axis_extremes(2, 2)
    assert az_max <= LIM.a_down * (1 + 1e-6) and -az_min <= LIM.a_up * (1 + 1e-6)
    ratios = planner.limit_ratios(traj, LIM.v_horizontal, LIM.a_horizontal, axes=(0, 1),
                                  axis_limits=[planner.AxisLimit(2, LIM.v_down, LIM.v_up, LIM.a_down, LIM.a_up)])
    assert max(ratios.values()) == pytest.approx(1.0, rel=1e-6)  # one limit active: not slower than needed


def test_plan_timeline_passes_every_target_and_holds():
    r = route([wp(0, 0, 0, 10), wp(1, 20, 0, 10, param1=3.0), wp(2, 20, 20, 10)])
    plan = plan_route(r, "tvp", LIM, start=np.array([0.0, 0.0, -(HOME[2] - ORIGIN[2])]))
    for target, t in plan.target_times():
        assert np.linalg.norm(plan.state(t).position - target.position) < 1e-6
    t_hold = plan.legs[0].t_end + 1.5
    s = plan.state(t_hold)
    assert s.phase == "holding" and np.allclose(s.velocity, 0)
    assert plan.state(plan.total_time + 1).phase == "done"
    assert plan.total_time == pytest.approx(sum(pl.trajectory.total_time for pl in plan.legs) + 3.0)


def test_moving_start_is_kept_continuous():
    r = route([wp(0, 0, 0, 10), wp(1, 40, 0, 10), wp(2, 40, 40, 10)])
    p0 = r.legs[0].waypoints[0] - np.array([0, 10, 0])
    v0 = np.array([0.0, 2.0, 0.0])
    plan = plan_route(r, "tvp", LIM, start=p0, start_velocity=v0, start_acceleration=np.zeros(3))
    s = plan.state(0.0)
    np.testing.assert_allclose(s.position, p0, atol=1e-9)
    np.testing.assert_allclose(s.velocity, v0, atol=1e-9)


def _register(monkeypatch, name, fn):
    from planner import allocation
    monkeypatch.setitem(allocation._REGISTRY, name, fn)


def test_learned_is_flown_only_when_cheaper_than_tvp(monkeypatch):
    r = route([wp(0, 0, 0, 10), wp(1, 30, 0, 10), wp(2, 32, 2, 10), wp(3, 60, 40, 10), wp(4, 0, 50, 10)])
    _register(monkeypatch, "learned", lambda w, T, **kw: planner.allocate(w, T, "optimal"))
    good = plan_route(r, "learned", LIM)
    assert good.allocator_flown == "learned" and good.legs[0].cost <= good.legs[0].tvp_cost

    def bad(w, T, **kw):  # all the time on the first segment
        t = np.full(len(w) - 1, 1e-3 * T)
        t[0] = T
        return t
    _register(monkeypatch, "learned", bad)
    worse = plan_route(r, "learned", LIM)
    assert worse.allocator_flown.startswith("tvp") and "cheaper" in worse.allocator_flown


def test_learned_failure_falls_back_to_tvp_with_a_note(monkeypatch):
    def broken(w, T, **kw):
        raise RuntimeError("weights missing")
    _register(monkeypatch, "learned", broken)
    r = route([wp(0, 0, 0, 10), wp(1, 30, 0, 10), wp(2, 30, 30, 10)])
    plan = plan_route(r, "learned", LIM)
    assert "unavailable" in plan.allocator_flown
    assert any("weights missing" in n for n in plan.notes)


def test_unknown_allocator_and_single_point_without_start_are_refused():
    r = route([wp(0, 0, 0, 10), wp(1, 30, 0, 10)])
    with pytest.raises(PlanningError, match="unknown allocator"):
        plan_route(r, "magic", LIM)
    lone = route([wp(0, 10, 0, 10)])
    with pytest.raises(PlanningError, match="single point"):
        plan_route(lone, "tvp", LIM)
    assert plan_route(lone, "tvp", LIM, start=np.zeros(3)).total_time > 0


def test_limits_from_parameters_convert_units():
    px4 = Limits.from_params("px4", {"MPC_XY_VEL_MAX": 12, "MPC_Z_VEL_MAX_DN": 1.5, "MPC_Z_VEL_MAX_UP": 3,
                                     "MPC_ACC_HOR_MAX": 5, "MPC_ACC_UP_MAX": 4, "MPC_ACC_DOWN_MAX": 3})
    assert (px4.v_horizontal, px4.v_down, px4.a_up) == (12, 1.5, 4)
    ap = Limits.from_params("ardupilot", {"WPNAV_SPEED": 1000, "WPNAV_SPEED_UP": 250, "WPNAV_SPEED_DN": 150,
                                          "WPNAV_ACCEL": 250})
    assert ap.v_horizontal == pytest.approx(10.0) and ap.v_down == pytest.approx(1.5)
    assert ap.a_horizontal == pytest.approx(2.5)
    both = px4.combine(Limits(v_horizontal=4.0, v_down=None))
    assert both.v_horizontal == 4.0 and both.v_down == 1.5
    with pytest.raises(ValueError, match="positive"):
        Limits(v_up=-1)


def test_too_many_waypoints_are_refused():
    items = [wp(i, (i % 40) * 3.0, (i // 40) * 3.0, 10) for i in range(1001)]
    with pytest.raises(RouteError, match="1001 waypoints"):
        route(items)


def test_missions_are_planned_at_the_mission_settings_within_the_hard_maxima():
    from companion.flight.limits import PX4_DEFAULTS, flight_limits
    params = dict(PX4_DEFAULTS)
    lim, ceiling = flight_limits("px4", params)
    # what AUTO flies the mission at, not 0.9 x MPC_XY_VEL_MAX (10.8 m/s) as before
    assert (lim.v_horizontal, lim.a_horizontal, lim.jerk) == (5.0, 3.0, 4.0)
    assert (lim.v_up, lim.v_down) == (3.0, 1.5)
    assert lim.sources["v_horizontal"] == "MPC_XY_CRUISE" and "MPC_XY_CRUISE" in lim.describe()
    assert ceiling.v_horizontal == pytest.approx(10.8) and "MPC_XY_VEL_MAX" in ceiling.sources["v_horizontal"]
    # a user's flag replaces the setting, but never passes margin x the hard maximum
    fast, _ = flight_limits("px4", params, Limits(v_horizontal=20.0, a_horizontal=1.0, sources={"v_horizontal": "--vmax"}))
    assert fast.v_horizontal == pytest.approx(10.8) and fast.a_horizontal == 1.0
    slow, _ = flight_limits("px4", params, Limits(v_horizontal=2.0, sources={"v_horizontal": "--vmax"}))
    assert slow.v_horizontal == 2.0 and slow.sources["v_horizontal"] == "--vmax"
    # a cruise setting above the hard maximum is clamped to it
    odd, _ = flight_limits("px4", {**params, "MPC_XY_CRUISE": 15.0})
    assert odd.v_horizontal == 12.0
    ap, _ = flight_limits("ardupilot", {"WPNAV_SPEED": 800, "WPNAV_SPEED_UP": 250, "WPNAV_SPEED_DN": 150,
                                        "WPNAV_ACCEL": 250, "WPNAV_ACCEL_Z": 100, "WPNAV_JERK": 1})
    assert ap.v_horizontal == pytest.approx(8.0) and ap.jerk == 1.0 and ap.a_down == pytest.approx(1.0)


def test_do_change_speed_raises_the_leg_speed_up_to_the_ceiling_only():
    from companion.flight.planning import _leg_limits
    from companion.mission.route import Leg
    lim = Limits(v_horizontal=5.0, a_horizontal=3.0, sources={"v_horizontal": "MPC_XY_CRUISE"})
    ceiling = Limits(v_horizontal=10.8, a_horizontal=4.5)
    faster = _leg_limits(Leg([], "cruise", v_horizontal=8.0), lim, ceiling)
    assert faster.v_horizontal == 8.0 and faster.sources["v_horizontal"] == "DO_CHANGE_SPEED"
    assert _leg_limits(Leg([], "cruise", v_horizontal=30.0), lim, ceiling).v_horizontal == 10.8
    assert _leg_limits(Leg([], "cruise", v_horizontal=2.0), lim, ceiling).v_horizontal == 2.0


def test_a_time_optimal_plan_can_be_handed_over_anywhere_continuously():
    """A re-plan mid-flight starts from the state the old plan is in (at its limits, often): it
    is always planned, continuous in position, velocity and acceleration, and within the limits
    (the braking leg, where one is needed, within the ceiling)."""
    from companion.flight.limits import PX4_DEFAULTS, flight_limits
    from companion.logs.reader import read_mission
    m = read_mission(Path(__file__).resolve().parents[1] / "companion" / "data" / "demo_mission.plan")
    r = build_route(m, origin=m.home, home=m.home, autopilot="px4")
    lim, ceiling = flight_limits("px4", PX4_DEFAULTS)
    plan = plan_route(r, "timeopt", lim, start=np.array([0.0, 0.0, -10.0]), ceiling=ceiling)
    for t in np.arange(1.0, plan.total_time - 1.0, 2.3):
        s = plan.state(t)
        new = plan_route(r, "timeopt", lim, start=s.position, start_velocity=s.velocity,
                         start_acceleration=s.acceleration, ceiling=ceiling)
        s0 = new.state(0.0)
        assert np.allclose(s0.position, s.position, atol=1e-6)
        assert np.allclose(s0.velocity, s.velocity, atol=1e-6) and np.allclose(s0.acceleration, s.acceleration, atol=1e-6)
        for pl in new.legs:
            cap = ceiling if pl.leg.kind == "brake" else lim
            assert pl.trajectory.max_speed <= math.hypot(cap.v_horizontal, max(cap.v_up, cap.v_down)) * 1.001
