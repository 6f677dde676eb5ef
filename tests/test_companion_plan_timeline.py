"""The flight plan's timeline: legs one after another, holds between them, rest at the end."""
import numpy as np

from companion.flight.planning import plan_route
from companion.mission.route import Leg, Route, Target

HOME = (47.0, 8.0, 400.0)


def test_sampling_the_whole_timeline_at_once_matches_it_instant_by_instant():
    # three legs (rest to rest), a 2 s hold at the end of the first: sample() evaluates each
    # leg's polynomials over all its instants at once; state(t) walks the timeline per instant
    def tg(n, e, seq, hold=0.0):
        return Target(np.array([n, e, -10.0]), seq, 1.0, hold)
    legs = [Leg([tg(0, 0, 0), tg(12, 0, 1), tg(12, 9, 2, hold=2.0)]),
            Leg([tg(12, 9, 2), tg(0, 15, 3)]),
            Leg([tg(0, 15, 3), tg(-5, 5, 4), tg(0, 0, 5)])]
    plan = plan_route(Route(legs, "hold", HOME, HOME, "px4"), "tvp")
    assert len(plan.legs) == 3 and plan.legs[0].hold_s == 2.0
    t, p, v, a = plan.sample(25.0)
    assert t[-1] <= plan.total_time < t[-1] + 1 / 25.0
    ref = [plan.state(x) for x in t]
    np.testing.assert_allclose(p, [s.position for s in ref], atol=1e-9)
    np.testing.assert_allclose(v, [s.velocity for s in ref], atol=1e-9)
    np.testing.assert_allclose(a, [s.acceleration for s in ref], atol=1e-9)
    held = (t > plan.legs[0].t_end + 0.05) & (t < plan.legs[0].t_end + 1.95)
    assert held.sum() > 40 and np.allclose(p[held], [12, 9, -10]) and not v[held].any()
