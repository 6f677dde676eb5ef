"""The braking leg of a hand-over (companion.flight.planning._brake): continuous with the moving
state, at rest at its end, within the limits by an independent check (planner.limit_ratios, roots
on every piece), and, once its first guess broke a limit, close to the shortest such brake."""
from __future__ import annotations

import numpy as np
import pytest

import planner
from companion.flight.planning import DEFAULT_LIMITS, _brake, _brake_limits, _limit_args

LIM = _brake_limits(DEFAULT_LIMITS, None)
STATES = [((4.0, 1.5, 0.2), (1.0, -1.0, 0.1)),     # near cruise, turning
          ((2.0, 0.0, 0.0), (0.0, 0.0, 0.0)),      # coasting
          ((0.01, 0.0, 0.0), (0.5, 0.0, 0.0)),     # only an acceleration to cancel
          ((-3.0, 2.5, -1.0), (-0.8, 0.4, 0.3))]   # climbing, accelerating


def _worst(traj) -> float:
    return max(planner.limit_ratios(traj, **_limit_args(LIM)).values())


@pytest.mark.parametrize("v0,a0", STATES)
def test_a_brake_starts_on_the_state_ends_at_rest_and_keeps_the_limits(v0, a0):
    p0, v0, a0 = np.array([3.0, -2.0, -10.0]), np.array(v0), np.array(a0)
    b = _brake(p0, v0, a0, LIM)
    T = b.total_time
    assert np.allclose(b(0.0), p0) and np.allclose(b(0.0, 1), v0, atol=1e-9) and np.allclose(b(0.0, 2), a0, atol=1e-9)
    assert np.allclose(b(T, 1), 0.0, atol=1e-9) and np.allclose(b(T, 2), 0.0, atol=1e-9)
    assert _worst(b) <= 1.0 + 1e-9
    # where the first guess (a linear slow-down at a_horizontal, at least 0.5 s) broke a limit, the
    # brake is near the shortest: the same brake 2 % faster breaks one
    if T > max(0.5, 2.0 * np.linalg.norm(v0) / LIM.a_horizontal) + 1e-9:
        w = np.vstack([p0, p0 + v0 * 0.98 * T / 2.0])
        faster = planner.min_snap(w, [0.98 * T], start={"velocity": v0, "acceleration": a0})
        assert _worst(faster) > 1.0


def test_a_brake_first_hand_over_that_would_leave_the_corridor_is_not_flown():
    """ArduCopter's WPNAV jerk (1 m/s^3) brakes from 5.9 m/s in ~40 m straight ahead: near a corner
    that is far off the lines (SITL: 33 m past a 2 m corridor). A hand-over flies the direct plan then."""
    from companion.flight.planning import Limits, _brake_off_the_lines, plan_route
    from companion.mission.route import Leg, Route, Target
    targets = [Target(np.array(p, float), k, 2.0, 0.0, None, "waypoint")
               for k, p in enumerate([[0.0, 0.0, -20.0], [20.0, 0.0, -20.0], [20.0, 60.0, -20.0]])]
    route = Route([Leg(targets[1:])], "hold", (47.0, 8.0, 400.0), (47.0, 8.0, 400.0), "ardupilot")
    ap = Limits(v_horizontal=10.0, v_up=2.5, v_down=1.5, a_horizontal=2.5, a_up=1.0, a_down=1.0, jerk=1.0)
    start, v0, a0 = np.array([8.0, 0.0, -20.0]), np.array([5.9, 0.0, 0.0]), np.array([-2.16, 0.0, 0.0])
    plan = plan_route(route, "timeopt", ap, start=start, start_velocity=v0, start_acceleration=a0)
    braked = plan_route(route, "timeopt", ap, start=start, start_velocity=v0, start_acceleration=a0,
                        brake_first=True)
    off = _brake_off_the_lines(braked, route, start)
    # braking first: straight past the corner at (20, 0), ~40 m ahead, stopped far off both lines
    stop = braked.legs[0].trajectory.waypoints[-1]
    assert braked.legs[0].leg.kind == "brake" and stop[0] > 30.0 and off > 10.0, (stop, off)
    # the direct plan from the moving state turns at the corner (plan_route compares the two only
    # when the direct plan had to stop everywhere, and then never takes a brake that leaves the corridor)
    assert plan.legs[0].leg.kind != "brake" and _brake_off_the_lines(plan, route, start) == 0.0
