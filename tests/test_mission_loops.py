"""DO_JUMP unrolled into the route, NAV_LOITER_TURNS / NAV_LOITER_TO_ALT as the autopilots fly them."""
import math
from dataclasses import replace

import numpy as np
import pytest

from companion.flight.actions import schedule
from companion.flight.planning import plan_route
from companion.mission.files import read_mission
from companion.mission.model import Mission, MissionItem
from companion.mission.route import RouteError, build_route
from shared_data import shared_file

ORIGIN = (47.397742, 8.545594, 488.0)
DEG_N = 1 / 111195.0
DEG_E = 1 / (111195.0 * math.cos(math.radians(ORIGIN[0])))


def wp(seq, n, e, alt=10.0, cmd=16, **kw):
    return MissionItem(seq, 3, cmd, x=ORIGIN[0] + n * DEG_N, y=ORIGIN[1] + e * DEG_E, z=alt, **kw)


def route(items, **kw):
    return build_route(Mission(items), origin=ORIGIN, home=ORIGIN, **kw)


def cmac(repeat):
    m = read_mission(shared_file("missions/ardupilot_cmac_copter_circuit.txt"))
    items = [replace(it, param2=repeat) if it.command == 177 else it for it in m.items]
    return Mission(items, home=m.home)


def test_the_shared_cmac_circuit_loops_forever_and_stays_refused_in_one_sentence():
    m = read_mission(shared_file("missions/ardupilot_cmac_copter_circuit.txt"))
    jump = next(it for it in m.items if it.command == 177)
    assert jump.param2 == -1
    with pytest.raises(RouteError, match=r"item 6 \(DO_JUMP\) makes the mission loop forever") as e:
        build_route(m, origin=m.home, autopilot="ardupilot")
    assert str(e.value).count(". ") == 0 and str(e.value).endswith(".")


@pytest.mark.parametrize("repeat", [0, 1, 3])
def test_a_finite_cmac_circuit_flies_every_unrolled_lap(repeat):
    m = cmac(repeat)
    r = build_route(m, origin=m.home, autopilot="ardupilot")
    seqs = [t.seq for t in r.targets]
    lap = [2, 3, 4, 5]
    # takeoff (ground, climb), the first pass 2..5, then `repeat` more laps from the jump's target
    assert seqs == [-1, 1] + lap * (repeat + 1)
    plan = plan_route(r, "tvp")
    passed = [tg.seq for tg, _ in plan.target_times()]
    assert passed == seqs
    ps = np.array([t.position for t in r.targets])
    for k in range(repeat):   # every lap goes through the same places
        assert np.allclose(ps[2 + 4 * (k + 1):6 + 4 * (k + 1)], ps[2:6])


def test_unrolled_loop_actions_are_repeated_with_their_lap_and_placed_lap_by_lap():
    items = [wp(0, 0, 0), wp(1, 30, 0), MissionItem(2, 2, 2000, param3=1), wp(3, 30, 30),
             MissionItem(4, 2, 177, param1=1, param2=2), wp(5, 0, 30)]
    r = route(items)
    assert [t.seq for t in r.targets] == [0, 1, 3, 1, 3, 1, 3, 5]
    acts = r.actions
    assert [a.key for a in acts] == [(2, 0), (2, 1), (2, 2)]
    plan = plan_route(r, "tvp")
    sched = schedule(plan, r)
    passes_of_1 = [t for tg, t in plan.target_times() if tg.seq == 1]
    assert [s.t for s in sched] == pytest.approx(passes_of_1, abs=0.05)


def test_jump_cap_and_zero_repeat():
    items = [wp(0, 0, 0), wp(1, 30, 0), MissionItem(2, 2, 177, param1=0, param2=600)]
    with pytest.raises(RouteError, match="more than 1000 waypoints"):
        route(items)
    r = route([wp(0, 0, 0), wp(1, 30, 0), MissionItem(2, 2, 177, param1=0, param2=0), wp(3, 0, 30)])
    assert [t.seq for t in r.targets] == [0, 1, 3]      # repeat 0: the jump is never taken


@pytest.mark.parametrize("radius,turns", [(10.0, 2.0), (-10.0, 1.0), (8.0, 0.5)])
def test_loiter_turns_is_a_circle_of_the_radius_for_the_turns_in_its_direction(radius, turns):
    items = [wp(0, 0, 0), MissionItem(1, 3, 18, param1=turns, param3=radius, x=ORIGIN[0] + 40 * DEG_N,
                                      y=ORIGIN[1], z=10.0), wp(2, 40, 40)]
    r = route(items)
    circle = np.array([t.position for t in r.targets if t.seq == 1])
    centre = r.targets[0].position + np.array([40.0, 0, 0])
    assert np.allclose(np.linalg.norm(circle[:, :2] - centre[:2], axis=1), abs(radius), atol=1e-3)
    ang = np.unwrap(np.arctan2(circle[:, 1] - centre[1], circle[:, 0] - centre[0]))
    swept = ang[-1] - ang[0]
    assert swept == pytest.approx(math.copysign(2 * math.pi * turns, radius), abs=1e-6)  # + = clockwise (NED)
    # entered at the point of the circle nearest to where the vehicle came from
    assert np.linalg.norm(circle[0, :2] - (centre[:2] - [abs(radius), 0])) < 1e-3
    plan = plan_route(r, "tvp")
    on = [t for tg, t in plan.target_times() if tg.seq == 1]
    pos = np.array([plan.state(t).position for t in np.linspace(on[0], on[-1], 200)])
    d = np.linalg.norm(pos[:, :2] - centre[:2], axis=1)
    assert np.abs(d - abs(radius)).max() < 0.15 * abs(radius)    # on the circle (the radial entry corner cuts in ~12 %)


def test_an_action_after_loiter_turns_waits_for_the_last_turn():
    items = [wp(0, 0, 0), MissionItem(1, 3, 18, param1=2, param3=10, x=ORIGIN[0] + 40 * DEG_N, y=ORIGIN[1], z=10.0),
             MissionItem(2, 2, 2000, param3=1), wp(3, 40, 40)]
    r = route(items)
    plan = plan_route(r, "tvp")
    (s,) = schedule(plan, r)
    last_circle = [t for tg, t in plan.target_times() if tg.seq == 1][-1]
    assert s.t == pytest.approx(last_circle, abs=0.05)


def test_loiter_to_alt_climbs_at_the_point():
    items = [wp(0, 0, 0, alt=10), MissionItem(1, 3, 31, x=ORIGIN[0] + 30 * DEG_N, y=ORIGIN[1], z=25.0),
             wp(2, 30, 30, alt=25)]
    r = route(items)
    pts = [(t.seq, t.position) for t in r.targets]
    (_, above), (_, up) = [(s, p) for s, p in pts if s == 1]
    assert above[:2] == pytest.approx(up[:2]) and above[2] == pytest.approx(pts[0][1][2])
    assert up[2] == pytest.approx(pts[0][1][2] - 15.0)
    plan = plan_route(r, "tvp")
    # the climb is vertical: a leg from above the point to the altitude, stopping at both ends
    climb = next(pl for pl in plan.legs if np.allclose(pl.trajectory.waypoints[0], above))
    _, pos = climb.trajectory.sample(30).t, climb.trajectory.sample(30).position
    assert np.abs(pos[:, :2] - above[:2]).max() < 1e-6
