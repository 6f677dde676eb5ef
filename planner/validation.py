"""Input checks shared by the planner's public functions.

Every message is one sentence: what was wrong and what to do about it.
"""
from __future__ import annotations

import numpy as np


def as_waypoints(waypoints) -> np.ndarray:
    """Return waypoints as a float (N, D) array, D in {1, 2, 3}, N >= 2, all finite."""
    try:
        w = np.asarray(waypoints, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"waypoints could not be read as numbers ({exc}); pass an (N, D) array of floats.") from None
    if w.ndim == 1:
        w = w[:, None]
    if w.ndim != 2 or w.shape[1] not in (1, 2, 3):
        raise ValueError(f"waypoints have shape {w.shape}; pass an (N, D) array with D = 1, 2 or 3.")
    if w.shape[0] < 2:
        raise ValueError(f"got {w.shape[0]} waypoint(s); a trajectory needs at least 2, so add a start and an end point.")
    if not np.isfinite(w).all():
        bad = int(np.flatnonzero(~np.all(np.isfinite(w), axis=1))[0])
        raise ValueError(f"waypoint {bad} is NaN or infinite; give every waypoint finite coordinates.")
    d = w[1:] - w[:-1]
    short = (d * d).sum(axis=1) <= (1e-12 * max(1.0, float(np.abs(w).max()))) ** 2
    if short.any():
        i = int(np.flatnonzero(short)[0])
        raise ValueError(
            f"waypoints {i} and {i + 1} are the same point (a zero-length segment); "
            "remove the repeated waypoint (planner.merge_repeated does it) before planning."
        )
    return w


def as_durations(durations, n_segments: int) -> np.ndarray:
    """Return durations as a positive finite float (m,) array with m == n_segments."""
    try:
        t = np.asarray(durations, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"durations could not be read as numbers ({exc}); pass one positive float per segment.") from None
    if t.shape[0] != n_segments:
        raise ValueError(f"got {t.shape[0]} durations for {n_segments} segments; pass exactly one duration per segment (N - 1).")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        i = int(np.flatnonzero(~(np.isfinite(t) & (t > 0)))[0])
        raise ValueError(f"duration {i} is {t[i]!r}; every segment duration must be a positive finite number of seconds.")
    return t


def as_boundary(value, dim: int, name: str) -> np.ndarray:
    """Boundary derivatives as a (3, D) array: rows velocity, acceleration, jerk.

    Accepts None (rest), a mapping with keys velocity/acceleration/jerk, or an
    array-like of up to three rows.
    """
    out = np.zeros((3, dim))
    if value is None:
        return out
    if isinstance(value, dict):
        unknown = set(value) - {"velocity", "acceleration", "jerk"}
        if unknown:
            raise ValueError(f"{name} has unknown keys {sorted(unknown)}; use velocity, acceleration and jerk.")
        rows = [value.get(k) for k in ("velocity", "acceleration", "jerk")]
    else:
        arr = np.asarray(value, dtype=float)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[0] > 3:
            raise ValueError(f"{name} has shape {arr.shape}; pass up to three rows (velocity, acceleration, jerk) of length {dim}.")
        rows = list(arr)
    for k, row in enumerate(rows):
        if row is None:
            continue
        r = np.asarray(row, dtype=float).reshape(-1)
        if r.shape[0] != dim:
            raise ValueError(f"{name} row {k} has {r.shape[0]} components but the waypoints have {dim}; give one per axis.")
        if not np.all(np.isfinite(r)):
            raise ValueError(f"{name} row {k} is NaN or infinite; give finite boundary derivatives.")
        out[k] = r
    return out


def merge_repeated(waypoints, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Drop consecutive waypoints closer than `tol`; returns (kept waypoints, kept indices).

    The planner refuses zero-length segments; callers that want them merged
    (mission routes with a repeated point) call this first and report it.
    """
    w = np.asarray(waypoints, dtype=float)
    if w.ndim == 1:
        w = w[:, None]
    keep = [0]
    for i in range(1, len(w)):
        if np.linalg.norm(w[i] - w[keep[-1]]) > tol:
            keep.append(i)
    idx = np.asarray(keep)
    return w[idx], idx


def prepare_problem(waypoints, durations, start, end):
    """Validated (waypoints, durations, start, end) arrays for a min-snap solve."""
    w = as_waypoints(waypoints)
    T = as_durations(durations, w.shape[0] - 1)
    s = as_boundary(start, w.shape[1], "start")
    e = as_boundary(end, w.shape[1], "end")
    return w, T, s, e
