"""Rotation-, translation- and scale-invariant features of a waypoint polyline.

The optimal time fractions t*/T of rest-to-rest min-snap depend only on the shape of the
polyline (J is invariant to rigid motions, and scaling space by s scales J by s^2 without
moving its minimiser), so the learned allocators see only internal coordinates:

* segment lengths divided by the longest one, in (0, 1];
* the turn (bend) angle at each interior waypoint, the angle between consecutive segment
  directions, in [0, pi] (a subset of (-pi, pi]);
* the torsion (dihedral) angle at each waypoint after the second, the signed angle in
  (-pi, pi] between consecutive bend planes, measured about the incoming segment.

A 2D curve is the planar case: it is placed at z = 0, so its left/right turns show up as
torsion 0 (same side as the previous turn) or pi (side switched). The same curve rotated or
moved anywhere in 3D therefore gets exactly the same features (and a planar curve's features,
torsion in {0, pi}, do not change under mirroring either, as its min-snap cost does not).

Straight-through waypoints have no bend plane; torsion is then measured against the last
well-defined plane, so an almost-straight stretch does not inject a random angle.

Token layout (one token per segment, as the allocators predict one fraction per segment):
token i = (length_i, turn at the start of segment i, torsion at the start of segment i),
with 0 where the angle does not exist (first segment; torsion before the second bend).
"""
from __future__ import annotations

import numpy as np

from planner.stopandgo import segment_scurve_times
from planner.warmstart import cross_rows

N_FEATURES = 3
# a bend smaller than this (radians) defines no plane: its normal is noise
_PLANE_EPS = 1e-6


def _as_3d(waypoints) -> np.ndarray:
    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 2 or w.shape[0] < 2 or w.shape[1] not in (1, 2, 3):
        raise ValueError(f"waypoints have shape {w.shape}; pass an (N, D) array with N >= 2 and D = 1, 2 or 3.")
    if not np.isfinite(w).all():
        raise ValueError("waypoints contain NaN or infinite values; give every waypoint finite coordinates.")
    if w.shape[1] < 3:
        w = np.hstack([w, np.zeros((w.shape[0], 3 - w.shape[1]))])
    return w


def internal_coordinates(waypoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lengths (m,), turn (m-1,), torsion (m-1,)) of an (N, D) polyline, m = N - 1 segments.

    turn[k] and torsion[k] belong to interior waypoint k+1. Lengths are scaled into (0, 1].
    Raises ValueError for a zero-length segment (merge repeated waypoints first).
    """
    w = _as_3d(waypoints)
    d = np.diff(w, axis=0)
    length = np.linalg.norm(d, axis=1)
    scale = length.max()
    if not scale > 0 or np.any(length <= 1e-12 * scale):
        i = int(np.argmin(length))
        raise ValueError(f"segment {i} has zero length (waypoints {i} and {i + 1} coincide); "
                         "remove repeated waypoints (planner.merge_repeated) before computing features.")
    u = d / length[:, None]
    a, b = u[:-1], u[1:]
    cross = cross_rows(a, b)
    sin_t = np.linalg.norm(cross, axis=1)
    turn = np.arctan2(sin_t, np.einsum("ij,ij->i", a, b))
    torsion = np.zeros_like(turn)
    valid = sin_t > _PLANE_EPS  # bends that define a plane
    n = np.zeros_like(cross)
    n[valid] = cross[valid] / sin_t[valid, None]
    # for each waypoint, the latest earlier waypoint with a plane (-1: none yet)
    last = np.maximum.accumulate(np.where(valid, np.arange(len(turn)), -1))
    prev = np.r_[-1, last[:-1]]
    k = np.flatnonzero(valid & (prev >= 0))
    if k.size:
        pn = n[prev[k]]
        # signed angle from the previous plane normal to this one, about the incoming direction
        torsion[k] = np.arctan2(np.einsum("ij,ij->i", cross_rows(pn, n[k]), a[k]), np.einsum("ij,ij->i", pn, n[k]))
    # map -pi to pi so the range is (-pi, pi]
    torsion = np.where(torsion <= -np.pi + 1e-12, np.pi, torsion)
    return length / scale, turn, torsion


def segment_tokens(waypoints) -> np.ndarray:
    """(m, 3) float32 tokens, one per segment: scaled length, turn and torsion at its start."""
    length, turn, torsion = internal_coordinates(waypoints)
    tok = np.zeros((length.shape[0], N_FEATURES), dtype=np.float32)
    tok[:, 0] = length
    tok[1:, 1] = turn
    tok[1:, 2] = torsion
    return tok


# ---------------------------------------------------------------------------------------------
# the time-optimal planner's warm start (target "timeopt"): features per drawn segment and per piece
#
# Dimensionless per-segment features of a leg for the time-optimal planner's warm start.
#
# planner.plan_leg minimises flight time under speed / acceleration / jerk limits that differ
# horizontally and vertically (NED: gravity picks the z axis), so the problem is invariant to
# rotations about the vertical (yaw) and translations, not to every rotation. Under the
# dimensional scaling x -> s x, t -> tau t with the limits scaled consistently (v -> s/tau v,
# a -> s/tau^2 a, j -> s/tau^3 j, corridor and acceptance -> s x) every optimal time scales by
# tau. With the horizontal units l0 = v_h^2 / a_h (metres) and t0 = v_h / a_h (seconds) these
# features are invariant to both:
#
# per segment i (token i):
#   0 log(L_i / l0)                   length
#   1 log(ts_i / t0)                  its rest-to-rest S-curve time at the limits along its line
#   2 e_z                             vertical component of its unit direction (NED: + is down)
#   3 turn at its start (0 for the first), 4/5 cos/sin of the torsion at its start (features.py)
#   6 turn at its end (0 for the last)
#   7 first segment flag, 8 last segment flag (the leg starts and ends at rest)
# per leg (the same on every token):
#   9 log(j v_h / a_h^2), 10 log(v_up / v_h), 11 log(v_down / v_h), 12 log(a_up / a_h),
#   13 log(a_down / a_h), 14 log(corridor / l0), 15 log(acceptance / l0)
#
# The times-only label (issue 13) was log(T_i / ts_i): the converged time of segment i over its
# S-curve time, dimensionless and invariant in the same way; the warm start is ts_i exp(y_i).
#
# Per piece of plan_leg's split (planner.timeopt.leg_pieces), the warm start's head also sees
# piece_features: where the piece ends along its segment (fraction, and metres in l0 from both
# ends, compressed), its hand-made time in t0, whether it ends at a waypoint. Its outputs are the
# log ratio of the converged piece time to the hand-made one and the offset of the piece's end
# point from the drawn line in the frame of the nearer corner (planner.corner_frames), in units
# of the acceptance radius at a waypoint, of the corridor elsewhere: all invariant like the rest.

N_TIMEOPT_FEATURES = 16


def _line_scurve_times(d: np.ndarray, limits) -> np.ndarray:
    """Rest-to-rest S-curve time of each segment (k, 3) at the limits along its line (planner's:
    the same numbers plan_leg's cold start uses, computed once per plan)."""
    return segment_scurve_times(np.ascontiguousarray(d, dtype=float), limits)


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


N_PIECE_FEATURES = 6


def piece_inputs(waypoints, limits=None, corridor: float = 2.0, acceptance=2.0) -> dict:
    """Per piece of the leg as planner.plan_leg cuts it (rest start, no holds): segment (m,),
    features (m, 6) float32, hand-made time (m,) s, the frame (m, 3, 3) and scale (m,) m its end
    point's offset is measured in, the drawn point (m, 3) it is measured from, is_wp (m,)."""
    import planner
    from planner.timeopt import leg_pieces
    limits = planner.LegLimits() if limits is None else limits
    w = np.asarray(waypoints, float)
    n = len(w)
    r = np.broadcast_to(np.asarray(acceptance, float), (n,))
    lp = leg_pieces(w, r, limits)
    s, fr, th = lp["segment"], lp["frac"], lp["time"]
    L = np.linalg.norm(np.diff(w, axis=0), axis=1)
    l0 = limits.v_horizontal ** 2 / limits.a_horizontal
    t0 = limits.v_horizontal / limits.a_horizontal
    is_wp = np.abs(fr - 1.0) <= 1e-8 + 1e-5   # np.isclose(fr, 1.0), without its overhead
    fs = np.r_[0.0, fr[:-1]] * (np.r_[-1, s[:-1]] == s)   # where each piece starts along its segment
    f = np.stack([fr, fs, np.log1p(fr * L[s] / l0), np.log1p((1 - fr) * L[s] / l0), np.log(th / t0),
                  is_wp.astype(float)], axis=1).astype(np.float32)
    # the nearer corner's frame: the segment's start corner for its first half (not at the leg's start)
    near = np.where((fr <= 0.5) & (s > 0), s, s + 1)
    frames = planner.corner_frames(w)[near]
    base = w[s] + fr[:, None] * (w[s + 1] - w[s])
    scale = np.where(is_wp, r[np.minimum(s + 1, n - 1)], corridor)
    return dict(segment=s, features=f, time=th, frames=frames, scale=scale, base=base, is_wp=is_wp)
