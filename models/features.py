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
    cross = np.cross(a, b)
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
        torsion[k] = np.arctan2(np.einsum("ij,ij->i", np.cross(pn, n[k]), a[k]), np.einsum("ij,ij->i", pn, n[k]))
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
