"""Ground clearance: a smooth plan that undershoots towards the ground is refused, not flown."""
import numpy as np
import pytest

from companion.flight.planning import GROUND_CLEARANCE_M, PlanningError, plan_route
from companion.mission.route import Leg, Route, Target

HOME = (47.0, 8.0, 400.0)


def _route(altitudes, home=HOME, origin=HOME):
    targets = [Target(np.array([3.0 * k, 0.0, -a]), k, 1.0, 0.0, None, "waypoint") for k, a in enumerate(altitudes)]
    return Route([Leg(targets)], "hold", origin, home, "px4")


def test_low_zigzag_that_undershoots_near_the_ground_is_refused():
    # 1.5 m -> 25 m -> 1.5 m over 3 m steps: min-snap sinks below 1 m between the low points
    with pytest.raises(PlanningError, match=r"leg 0 would dip to 0\.\d m above home.*raise the low waypoints"):
        plan_route(_route([1.5, 25, 1.5, 25]), "tvp")


def test_the_same_shape_high_up_is_flown():
    plan = plan_route(_route([21.5, 45, 21.5, 45]), "tvp")
    lowest = plan.legs[0].trajectory.axis_extremes(0, 2)[1]
    assert -lowest < 21.5  # it does undershoot the low waypoints ...
    assert -lowest > GROUND_CLEARANCE_M  # ... but stays far above the ground


def test_the_floor_follows_home_not_the_origin():
    # home 10 m above the EKF origin: 12 m waypoints are only 2 m above the ground there
    home = (HOME[0], HOME[1], HOME[2] + 10.0)
    with pytest.raises(PlanningError, match="above home"):
        plan_route(_route([11.5, 35, 11.5, 35], home=home), "tvp")
    plan_route(_route([11.5, 35, 11.5, 35], home=HOME), "tvp")
