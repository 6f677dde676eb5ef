"""Inputs of planner.plan_leg: the kinematic limits and the checks of waypoints, radii, start state.

Every message is one sentence: what was wrong and what to do about it.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class LegLimits:
    """Kinematic limits, NED: horizontal norm (axes 0, 1) and vertical separately (climb = -z).

    Defaults are PX4's mission settings: MPC_XY_CRUISE 5, MPC_Z_V_AUTO_UP 3, MPC_Z_V_AUTO_DN 1.5,
    MPC_ACC_HOR 3, MPC_ACC_UP_MAX 4, MPC_ACC_DOWN_MAX 3, MPC_JERK_AUTO 4 (jerk: 3-D norm).
    """

    v_horizontal: float = 5.0
    v_up: float = 3.0
    v_down: float = 1.5
    a_horizontal: float = 3.0
    a_up: float = 4.0
    a_down: float = 3.0
    jerk: float = 4.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v) and v > 0):
                raise ValueError(f"LegLimits.{f.name}={v!r} is not a positive finite number; give it in SI units (m/s, m/s^2, m/s^3).")

    def scaled(self, k: float) -> "LegLimits":
        return LegLimits(*(getattr(self, f.name) * k for f in fields(self)))


def as_waypoints3(waypoints) -> np.ndarray:
    """Waypoints as a float (N, 3) NED array, N >= 2, finite, no repeated consecutive point."""
    try:
        w = np.asarray(waypoints, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"waypoints could not be read as numbers ({exc}); pass an (N, 3) NED array of floats.") from None
    if w.ndim != 2 or w.shape[1] != 3:
        raise ValueError(f"waypoints have shape {w.shape}; pass an (N, 3) array of NED positions in metres.")
    if len(w) < 2:
        raise ValueError(f"got {len(w)} waypoint(s); a leg needs at least 2 (the start and one target).")
    if not np.isfinite(w).all():
        bad = int(np.flatnonzero(~np.isfinite(w).all(axis=1))[0])
        raise ValueError(f"waypoint {bad} is NaN or infinite; give every waypoint finite coordinates.")
    short = np.linalg.norm(np.diff(w, axis=0), axis=1) < 1e-6
    if short.any():
        i = int(np.flatnonzero(short)[0])
        raise ValueError(f"waypoints {i} and {i + 1} are the same point; remove the repeat (planner.merge_repeated) before planning.")
    return w


def per_point(value, n, name, default, *, allow_zero):
    """One non-negative number per waypoint (or one for all) as an (n,) array."""
    arr = np.full(n, float(default)) if value is None else np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} has shape {arr.shape}; pass one value per waypoint ({n},) or a single number.")
    ok = np.isfinite(arr) & ((arr >= 0) if allow_zero else (arr > 0))
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise ValueError(f"{name}[{i}] = {arr[i]!r}; every {name} must be a finite number >= 0 metres.")
    return arr


def vector3(value, name):
    """A 3-vector (zeros for None), finite."""
    if value is None:
        return np.zeros(3)
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be 3 finite NED components (m/s or m/s^2), got {value!r}.")
    return v
