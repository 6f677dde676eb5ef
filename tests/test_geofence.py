"""Geofence: shapes from fence items, plans checked against them with the corridor margin,
.plan geoFence, and the app refusing / holding against the simulated autopilot's fence."""
import json
import math
import threading

import numpy as np
import pytest
from sim_clock import sim_clock  # noqa: F401  (fixture)

from companion import clock
from companion.flight.fence import fence_violation
from companion.flight.planning import plan_route
from companion.mission.files import parse_plan
from companion.mission.geofence import FenceError, fence_from_items, first_violation
from companion.mission.model import Mission, MissionItem
from companion.mission.route import build_route

ORIGIN = (47.397742, 8.545594, 488.0)
DEG_N = 1 / 111195.0
DEG_E = 1 / (111195.0 * math.cos(math.radians(ORIGIN[0])))


def ll(n, e):
    return ORIGIN[0] + n * DEG_N, ORIGIN[1] + e * DEG_E


def wp(seq, n, e, alt=10.0, cmd=16):
    lat, lon = ll(n, e)
    return MissionItem(seq, 3, cmd, x=lat, y=lon, z=alt)


def polygon(corners, inclusion=True, seq0=0):
    cmd = 5001 if inclusion else 5002
    return [MissionItem(seq0 + k, 0, cmd, param1=len(corners), x=ll(n, e)[0], y=ll(n, e)[1], mission_type=1)
            for k, (n, e) in enumerate(corners)]


def circle(n, e, r, inclusion=True, seq=0):
    lat, lon = ll(n, e)
    return [MissionItem(seq, 0, 5003 if inclusion else 5004, param1=r, x=lat, y=lon, mission_type=1)]


def square_plan():
    items = [wp(0, 0, 0), wp(1, 40, 0), wp(2, 40, 40), wp(3, 0, 40)]
    route = build_route(Mission(items), origin=ORIGIN, home=ORIGIN)
    return plan_route(route, "tvp")


BOX = [(-20, -20), (70, -20), (70, 70), (-20, 70)]   # room for the smooth path's corner swing


def test_polygon_and_circle_signed_distance():
    f = fence_from_items(polygon(BOX) + circle(20, 20, 5, inclusion=False, seq=4), ORIGIN)
    inc, exc = f.zones
    sd = inc.signed_distance(np.array([[25.0, 25.0], [0.0, 0.0], [80.0, 0.0], [-20.0, 25.0]]))
    assert sd == pytest.approx([45.0, 20.0, -10.0, 0.0], abs=0.05)
    assert exc.signed_distance(np.array([[20.0, 20.0], [20.0, 30.0]])) == pytest.approx([5.0, -5.0], abs=0.05)
    assert inc.name == "inclusion polygon (fence items 0-3)" and exc.name == "exclusion circle (fence item 4)"


def test_malformed_fences_are_refused_in_one_sentence():
    with pytest.raises(FenceError, match="polygon of 4 vertices"):
        fence_from_items(polygon(BOX)[:3], ORIGIN)
    with pytest.raises(FenceError, match="radius"):
        fence_from_items(circle(0, 0, 0.0), ORIGIN)


def test_a_plan_inside_the_fence_passes_and_the_margin_counts():
    plan = square_plan()
    assert fence_violation(plan, fence_from_items(polygon(BOX), ORIGIN)) is None
    # 1 m of room beyond the path's northernmost point: inside, but not by the 2 m corridor
    _, pos, _, _ = plan.sample(50)
    top = float(pos[:, 0].max())
    tight = [(-20, -20), (top + 1.0, -20), (top + 1.0, 70), (-20, 70)]
    why = fence_violation(plan, fence_from_items(polygon(tight), ORIGIN))
    assert why is not None and "inclusion polygon (fence items 0-3)" in why and "2 m margin" in why
    assert fence_violation(plan, fence_from_items(polygon(tight), ORIGIN), margin=0.5) is None


def test_a_violation_names_the_leg_and_the_fence_item():
    plan = square_plan()
    why = fence_violation(plan, fence_from_items(polygon(BOX) + circle(40, 40, 3, inclusion=False, seq=4), ORIGIN))
    assert why.startswith("the leg from item 0 to item 3 comes too close to the geofence exclusion circle "
                          "(fence item 4)")
    assert why.endswith("move the waypoints or change the fence.") and why.count(": ") == 1


def test_px4_needs_one_inclusion_zone_ardupilot_all():
    pts = np.array([[0.0, 0.0], [30.0, 0.0]])
    f = fence_from_items(circle(0, 0, 10) + circle(30, 0, 10, seq=1), ORIGIN)
    assert first_violation(f, pts, 2.0, autopilot="px4") is None
    v = first_violation(f, pts, 2.0, autopilot="ardupilot")
    assert v is not None and v.index == 0


def test_the_rest_of_the_plan_is_what_a_mid_flight_fence_is_checked_against():
    plan = square_plan()
    # an exclusion zone about the start: behind the vehicle once it is at item 1
    fence = fence_from_items(polygon(BOX) + circle(0, 0, 5, inclusion=False, seq=4), ORIGIN)
    assert fence_violation(plan, fence) is not None
    t_in = next(t for tg, t in plan.target_times() if tg.seq == 1)
    assert fence_violation(plan, fence, t_from=t_in) is None


def test_plan_file_geofence_and_rally_points_become_fence_and_rally_items():
    plan = {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": 5,
                        "plannedHomePosition": [ORIGIN[0], ORIGIN[1], ORIGIN[2]],
                        "items": [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
                                   "doJumpId": 1, "params": [0, 0, 0, None, *ll(40, 0), 10]}]},
            "geoFence": {"version": 2,
                         "polygons": [{"inclusion": True, "version": 1, "polygon": [list(ll(n, e)) for n, e in BOX]}],
                         "circles": [{"inclusion": False, "version": 1,
                                      "circle": {"center": list(ll(20, 20)), "radius": 5}}]},
            "rallyPoints": {"version": 2, "points": [[*ll(5, 5), 20]]}}
    m = parse_plan(json.dumps(plan))
    assert [it.command for it in m.fence] == [5001] * 4 + [5004]
    assert all(it.mission_type == 1 and it.param1 == 4 for it in m.fence[:4]) and m.fence[4].param1 == 5
    assert [it.command for it in m.rally] == [5100]
    f = fence_from_items(m.fence, ORIGIN)
    assert [z.inclusion for z in f.zones] == [True, False]


# --- the app against the simulated autopilot ---------------------------------------------------

def _sim_items(sim, side=20.0, alt=8.0):
    lat0, lon0, _ = sim.origin
    dlat, dlon = 1 / 111195.0, 1 / (111195.0 * np.cos(np.radians(lat0)))
    items = [MissionItem(0, 3, 22, x=lat0, y=lon0, z=alt)]
    for n, e in [(side, 0), (side, side), (0, side)]:
        items.append(MissionItem(0, 3, 16, x=lat0 + n * dlat, y=lon0 + e * dlon, z=alt))
    items.append(MissionItem(0, 2, 20))
    return [it.with_seq(i) for i, it in enumerate(items)]


def _sim_fence(sim, corners, inclusion=True):
    lat0, lon0, _ = sim.origin
    dlat, dlon = 1 / 111195.0, 1 / (111195.0 * np.cos(np.radians(lat0)))
    return [MissionItem(k, 0, 5001 if inclusion else 5002, param1=len(corners), x=lat0 + n * dlat,
                        y=lon0 + e * dlon, mission_type=1) for k, (n, e) in enumerate(corners)]


@pytest.mark.timeout(90)
def test_app_refuses_a_plan_that_leaves_the_vehicle_fence_and_does_not_move():
    from companion.flight.app import Companion, CompanionConfig
    from companion.sim import SimAutopilot
    from companion.sim.gcs import Gcs
    lines = []
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            assert g.upload(_sim_fence(sim, [(-5, -5), (15, -5), (15, 25), (-5, 25)]), mission_type=1).accepted
            assert g.upload(_sim_items(sim)).accepted
        cfg = CompanionConfig(connect=sim.url("onboard"), allocator="tvp", arm=True, mission_wait_s=4.0)
        report = Companion(cfg, status=lines.append).run()
        armed_ever = bool(sim.events_of("armed"))
        sps = [s for s in sim.setpoints if s.link == "onboard"]
    assert not report.completed and "not moved" in report.stop_reason
    err = next(e for e in report.errors if "geofence" in e)
    assert "inclusion polygon (fence items 0-3)" in err and "the leg from item" in err
    assert not armed_ever and not sps


@pytest.mark.timeout(120)
@pytest.mark.usefixtures("sim_clock")
def test_app_holds_within_2_s_when_a_new_fence_cuts_the_rest_of_the_plan():
    from companion.flight.app import Companion, CompanionConfig
    from companion.sim import SimAutopilot
    from companion.sim.gcs import Gcs
    lines = []
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            assert g.upload(_sim_items(sim, side=30.0)).accepted
        cfg = CompanionConfig(connect=sim.url("onboard"), allocator="tvp", arm=True, mission_wait_s=8.0)
        app = Companion(cfg, status=lines.append)
        result = {}
        th = threading.Thread(target=lambda: result.setdefault("r", app.run()))
        th.start()
        assert sim.wait_for(lambda s: s.mode == "OFFBOARD" and s.vehicle.position[2] < -5.0, timeout=40), lines
        with Gcs(sim.url("gcs")) as g:
            g.wait_heartbeat()
            # the far corner (30, 30) is now outside
            assert g.upload(_sim_fence(sim, [(-5, -5), (35, -5), (35, 20), (-5, 20)]), mission_type=1).accepted
        t_up = clock.monotonic()
        assert sim.wait_for(lambda s: s.mode == "AUTO.LOITER", timeout=5), lines[-5:]
        t_hold = clock.monotonic()
        th.join(10)
    report = result["r"]
    assert t_hold - t_up < 2.0
    assert not report.completed and "new geofence" in report.stop_reason
    assert any(line.startswith("geofence changed") for line in lines)


def test_a_refusal_names_the_deepest_incursion_not_the_first_sample_inside():
    # a straight leg through the centre of a 15 m exclusion circle: 15 m + the 2 m margin deep at
    # the centre, although the first sample inside is only a few centimetres past the margin
    items = [wp(0, 0, 0), wp(1, 60, 0)]
    plan = plan_route(build_route(Mission(items), origin=ORIGIN, home=ORIGIN), "tvp")
    fence = fence_from_items(circle(30, 0, 15.0, inclusion=False), ORIGIN)
    _, pos, _, _ = plan.sample(50)
    first = first_violation(fence, pos, 2.0)
    deepest = first_violation(fence, pos, 2.0, deepest=True)
    assert first.depth_m < 0.5 and deepest.depth_m == pytest.approx(17.0, abs=0.1)
    assert pos[deepest.index, 0] == pytest.approx(30.0, abs=0.3)
    why = fence_violation(plan, fence)
    assert "at its deepest 17.0 m past the 2 m margin at N 30.0 E 0.0 m" in why, why
