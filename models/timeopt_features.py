"""Dimensionless per-segment features of a leg for the time-optimal planner's warm start.

planner.plan_leg minimises flight time under speed / acceleration / jerk limits that differ
horizontally and vertically (NED: gravity picks the z axis), so the problem is invariant to
rotations about the vertical (yaw) and translations, not to every rotation. Under the
dimensional scaling x -> s x, t -> tau t with the limits scaled consistently (v -> s/tau v,
a -> s/tau^2 a, j -> s/tau^3 j, corridor and acceptance -> s x) every optimal time scales by
tau. With the horizontal units l0 = v_h^2 / a_h (metres) and t0 = v_h / a_h (seconds) these
features are invariant to both:

per segment i (token i):
  0 log(L_i / l0)                   length
  1 log(ts_i / t0)                  its rest-to-rest S-curve time at the limits along its line
  2 e_z                             vertical component of its unit direction (NED: + is down)
  3 turn at its start (0 for the first), 4/5 cos/sin of the torsion at its start (features.py)
  6 turn at its end (0 for the last)
  7 first segment flag, 8 last segment flag (the leg starts and ends at rest)
per leg (the same on every token):
  9 log(j v_h / a_h^2), 10 log(v_up / v_h), 11 log(v_down / v_h), 12 log(a_up / a_h),
  13 log(a_down / a_h), 14 log(corridor / l0), 15 log(acceptance / l0)

The label (models.timeopt_data) is log(T_i / ts_i): the converged time of segment i over its
S-curve time, dimensionless and invariant in the same way; the warm start is ts_i exp(y_i).
"""
from __future__ import annotations

import numpy as np

from .features import internal_coordinates

N_TIMEOPT_FEATURES = 16


def _line_scurve_times(d: np.ndarray, limits) -> np.ndarray:
    """Rest-to-rest S-curve time of each segment (k, 3) at the limits along its line."""
    try:  # planner's vectorised helpers (the same numbers plan_leg's cold start uses)
        from planner.stopandgo import line_limits, scurve_time
    except ImportError:  # pragma: no cover - the public per-leg function, one segment at a time
        import planner
        return np.array([planner.stop_and_go_time(np.array([np.zeros(3), s]), limits) for s in d])
    v, a, j = line_limits(d, limits)
    return scurve_time(np.linalg.norm(d, axis=1), v, a, j)


def scurve_segment_times(waypoints, limits=None) -> np.ndarray:
    """(N-1,) seconds: each drawn segment's S-curve time (plan_leg's default start)."""
    import planner
    limits = planner.LegLimits() if limits is None else limits
    w = np.asarray(waypoints, float)
    return _line_scurve_times(np.diff(w, axis=0), limits)


def leg_features(waypoints, limits=None, corridor: float = 2.0, acceptance: float = 2.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """((m, 16) float32 features, (m,) S-curve seconds) of an (N, 3) NED leg, m = N - 1."""
    import planner
    limits = planner.LegLimits() if limits is None else limits
    w = np.asarray(waypoints, float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
        raise ValueError(f"waypoints have shape {w.shape}; pass an (N, 3) NED array with N >= 2.")
    d = np.diff(w, axis=0)
    L = np.linalg.norm(d, axis=1)
    ts = _line_scurve_times(d, limits)
    _, turn, torsion = internal_coordinates(w)   # raises on a zero-length segment
    l0 = limits.v_horizontal ** 2 / limits.a_horizontal
    t0 = limits.v_horizontal / limits.a_horizontal
    m = len(L)
    f = np.zeros((m, N_TIMEOPT_FEATURES), np.float64)
    f[:, 0] = np.log(L / l0)
    f[:, 1] = np.log(ts / t0)
    f[:, 2] = d[:, 2] / L
    f[1:, 3] = turn
    f[:, 4] = 1.0
    f[1:, 4] = np.cos(torsion)
    f[1:, 5] = np.sin(torsion)
    f[:-1, 6] = turn
    f[0, 7] = 1.0
    f[-1, 8] = 1.0
    f[:, 9] = np.log(limits.jerk * limits.v_horizontal / limits.a_horizontal ** 2)
    f[:, 10] = np.log(limits.v_up / limits.v_horizontal)
    f[:, 11] = np.log(limits.v_down / limits.v_horizontal)
    f[:, 12] = np.log(limits.a_up / limits.a_horizontal)
    f[:, 13] = np.log(limits.a_down / limits.a_horizontal)
    f[:, 14] = np.log(corridor / l0)
    f[:, 15] = np.log(float(np.mean(acceptance)) / l0)
    return f.astype(np.float32), ts
