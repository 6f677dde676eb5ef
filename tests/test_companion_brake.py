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
