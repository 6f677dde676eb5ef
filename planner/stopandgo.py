"""The stop-and-go reference: fly each drawn straight segment on its own, rest to rest.

Each segment is a jerk-limited S-curve (a trapezoid in acceleration) along its line, at the
largest speed/acceleration whose horizontal and vertical components both respect their own
limits (climb and descent separately). It is the time a careful autopilot needs when it stops
dead at every waypoint, and the yardstick for planner.plan_leg.
"""
from __future__ import annotations

import numpy as np

from .leginput import LegLimits, as_waypoints3
from .memo import memo


@memo
def line_limits(d: np.ndarray, limits):
    """(v, a, j) along each segment direction d (k, 3): each component within its own limit."""
    L = np.linalg.norm(d, axis=1)
    e = d / np.maximum(L, 1e-300)[:, None]
    ch = np.hypot(e[:, 0], e[:, 1])
    ez = e[:, 2]
    with np.errstate(divide="ignore"):
        vz = np.where(ez > 0, limits.v_down, limits.v_up)
        v = np.minimum(limits.v_horizontal / ch, vz / np.abs(ez))
        # accelerating and braking use both vertical directions: the smaller bounds both
        a = np.minimum(limits.a_horizontal / ch, min(limits.a_up, limits.a_down) / np.abs(ez))
    return v, a, np.full_like(v, float(limits.jerk))


def _accel_phase(u, a, j):
    """(time, distance) to reach speed u from rest (and back down: the same) under a, j."""
    t = np.where(u * j <= a * a, 2.0 * np.sqrt(u / j), u / a + a / j)
    return t, u * t / 2.0


def scurve_time(d, v, a, j) -> np.ndarray:
    """Minimum rest-to-rest time over distance d with |speed| <= v, |accel| <= a, |jerk| <= j."""
    d, v, a, j = np.broadcast_arrays(*(np.asarray(x, float) for x in (d, v, a, j)))
    ta, da = _accel_phase(v, a, j)
    cruise = 2.0 * da <= d
    out = np.where(cruise, 2.0 * ta + (d - 2.0 * da) / np.where(v > 0, v, 1.0), 0.0)
    # no cruise: the peak speed u < v with u * t_acc(u) = d, in closed form: with a jerk-only
    # ramp (u j <= a^2) d = 2 u^1.5 / sqrt(j); with a trapezoid ramp d = u^2 / a + u a / j
    with np.errstate(divide="ignore", invalid="ignore"):
        u1 = (d * np.sqrt(j) / 2.0) ** (2.0 / 3.0)
        u2 = 0.5 * a * (np.sqrt((a / j) ** 2 + 4.0 * d / a) - a / j)
    u = np.minimum(np.where(u1 * j <= a * a, u1, u2), v)
    t, _ = _accel_phase(u, a, j)
    return np.where(cruise, out, 2.0 * t)


@memo
def segment_scurve_times(d: np.ndarray, limits) -> np.ndarray:
    """(k,) rest-to-rest S-curve seconds of each drawn segment d (k, 3) at the limits along its
    line (shared within a plan: the split, the learned start's features and the report use it)."""
    v, a, j = line_limits(d, limits)
    return scurve_time(np.linalg.norm(d, axis=1), v, a, j)


def scurve_times_at(d, v, a, j, x) -> np.ndarray:
    """Approximate times at which rest-to-rest S-curves over d (k,) reach distances x (k, n):
    a trapezoid in speed with the S-curve's ramp time, stretched to the S-curve's total time.
    Only used to share a segment's time among its pieces (the optimiser starts from it)."""
    d, v, a, j = (np.asarray(q, float) for q in (d, v, a, j))
    T = scurve_time(d, v, a, j)
    ta, da = _accel_phase(v, a, j)
    u = np.where(2 * da <= d, v, d / np.maximum(ta, 1e-300))  # peak speed of the model
    tr = np.where(2 * da <= d, ta, T / 2)
    u = np.where(2 * da <= d, u, d / tr)                        # no cruise: a triangle over T
    x = np.clip(np.asarray(x, float), 0.0, d[:, None])
    ramp = (u * tr / 2)[:, None]
    t = np.where(x <= ramp, np.sqrt(2 * x * tr[:, None] / u[:, None]),
                 np.where(x <= d[:, None] - ramp, tr[:, None] + (x - ramp) / u[:, None],
                          0.0))
    model_T = 2 * tr + (d - u * tr) / u
    back = model_T[:, None] - np.sqrt(np.maximum(2 * (d[:, None] - x) * tr[:, None] / u[:, None], 0.0))
    t = np.where(x > d[:, None] - ramp, back, t)
    return t * (T / model_T)[:, None]


def stop_and_go_time(waypoints, limits) -> float:
    """Seconds to fly the drawn straight lines through `waypoints` (N, 3) NED, stopping dead at
    every waypoint, each segment an S-curve at `limits` (planner.LegLimits)."""
    if not isinstance(limits, LegLimits):
        raise ValueError(f"limits is a {type(limits).__name__}; pass a planner.LegLimits.")
    return _stop_and_go(as_waypoints3(waypoints), limits)


@memo
def _stop_and_go(w, limits) -> float:
    return float(segment_scurve_times(np.diff(w, axis=0), limits).sum())
