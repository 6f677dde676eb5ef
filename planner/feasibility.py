"""Feasibility scaling: stretch (or shrink) time until the limits hold, one of them exactly.

Multiplying every duration by eta leaves a rest-to-rest min-snap path unchanged and scales
velocity by 1/eta, acceleration by 1/eta^2 and jerk by 1/eta^3, so the smallest feasible
eta has a closed form from the exact peaks. With moving boundary conditions the boundary
derivatives are kept and the factor is found by a few fixed-point steps instead.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .solve import rescaled
from .trajectory import Trajectory


@dataclass(frozen=True)
class AxisLimit:
    """Signed bounds on one axis: e.g. NED down (axis 2) with v_pos = descent, v_neg = climb speed."""

    axis: int
    v_pos: float | None = None   # max velocity in the +axis direction
    v_neg: float | None = None   # max velocity in the -axis direction (a positive number)
    a_pos: float | None = None
    a_neg: float | None = None


def _check_limit(name, value):
    if value is not None and not (np.isfinite(value) and value > 0):
        raise ValueError(f"limit {name}={value!r} must be a positive finite number (or None for no limit).")


def limit_ratios(traj: Trajectory, vmax=None, amax=None, jmax=None, *, axes=None,
                 axis_limits=()) -> dict[str, float]:
    """eta each limit needs on its own: (peak/limit)^(1/order). A ratio > 1 means violated."""
    out = {}
    for name, lim, k in (("velocity", vmax, 1), ("acceleration", amax, 2), ("jerk", jmax, 3)):
        _check_limit(name, lim)
        if lim is not None:
            out[name] = (traj.peak_norm(k, axes) / lim) ** (1.0 / k)
    for al in axis_limits:
        if not 0 <= al.axis < traj.dim:
            raise ValueError(f"axis limit for axis {al.axis} but the trajectory has {traj.dim} axes; use 0..{traj.dim - 1}.")
        for k, pos, neg, label in ((1, al.v_pos, al.v_neg, "velocity"), (2, al.a_pos, al.a_neg, "acceleration")):
            _check_limit(f"axis {al.axis} {label}", pos)
            _check_limit(f"axis {al.axis} {label}", neg)
            if pos is None and neg is None:
                continue
            lo, hi = traj.axis_extremes(k, al.axis)
            if pos is not None:
                out[f"axis {al.axis} +{label}"] = (max(hi, 0.0) / pos) ** (1.0 / k)
            if neg is not None:
                out[f"axis {al.axis} -{label}"] = (max(-lo, 0.0) / neg) ** (1.0 / k)
    return out


def scale_to_limits(traj: Trajectory, vmax=None, amax=None, jmax=None, *, axes=None,
                    axis_limits=(), tol: float = 0.005, max_iter: int = 30) -> Trajectory:
    """Scale all durations by one factor so that the limits hold and at least one is active.

    vmax/amax/jmax bound the Euclidean norm of velocity/acceleration/jerk over `axes`
    (default all; e.g. axes=(0, 1) for horizontal); `axis_limits` adds signed per-axis
    bounds (AxisLimit), e.g. different climb and descent speeds. With rest-to-rest ends the
    result is exact (the binding limit active to float precision); with moving ends it is
    within `tol` (0.5%) after at most `max_iter` fixed-point steps.
    """
    ratios = limit_ratios(traj, vmax, amax, jmax, axes=axes, axis_limits=axis_limits)
    if not ratios:
        raise ValueError("scale_to_limits got no limits; pass vmax, amax, jmax or axis_limits.")
    eta = max(ratios.values())
    if eta <= 0:
        return traj  # a trajectory that does not move: nothing to scale
    out = rescaled(traj, eta)
    if not traj.start.any() and not traj.end.any():
        return out
    total = eta
    for _ in range(max_iter):
        eta = max(limit_ratios(out, vmax, amax, jmax, axes=axes, axis_limits=axis_limits).values())
        if abs(eta - 1.0) <= tol and eta <= 1.0 + 1e-9:
            return out
        # the boundary terms do not scale, so the step is damped towards feasibility
        total *= eta if eta > 1 else 1 + 0.5 * (eta - 1)
        out = rescaled(traj, total)
    if max(limit_ratios(out, vmax, amax, jmax, axes=axes, axis_limits=axis_limits).values()) > 1 + tol:
        raise ValueError("the limits cannot be met by stretching time with these boundary velocities "
                         "(the start or end state itself exceeds them); relax the limits or start from rest.")
    return out
