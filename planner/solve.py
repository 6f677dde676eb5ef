"""The solves that make a Trajectory: unconstrained min-snap (one banded system), its cost,
gradient and Hessian in the durations, time rescaling; the corridor variant is dispatched to
planner.corridor. Kept apart from trajectory.py so that corridor -> trajectory stays one-way."""
from __future__ import annotations

import numpy as np

from . import minsnap
from .corridor import min_snap_constrained
from .hessian import hessian_from_coefficients
from .trajectory import Trajectory
from .validation import prepare_problem


def min_snap(waypoints, durations, *, start=None, end=None, corridor=None, **constraints) -> Trajectory:
    """Minimum-snap trajectory through `waypoints` (N, D) with segment `durations` (N-1,).

    Rest to rest unless `start`/`end` give velocity, acceleration and jerk (a dict with
    those keys, or up to three rows). With `corridor=r` (and/or vmax/amax bounds) the
    inequality-constrained variant is solved by OSQP (planner.corridor).
    """
    if corridor is not None or constraints:
        return min_snap_constrained(waypoints, durations, start=start, end=end, corridor=corridor, **constraints)
    w, T, s, e = prepare_problem(waypoints, durations, start, end)
    a = minsnap.solve_coefficients(w, T, s, e)
    return Trajectory(w, T, a, s, e, minsnap.cost_from_coefficients(a, T))


def cost_and_gradient(waypoints, durations, *, start=None, end=None) -> tuple[float, np.ndarray]:
    """(J, dJ/dT) for the min-snap trajectory with these durations; the gradient is exact."""
    w, T, s, e = prepare_problem(waypoints, durations, start, end)
    a = minsnap.solve_coefficients(w, T, s, e)
    return minsnap.cost_from_coefficients(a, T), minsnap.gradient_from_coefficients(a, T)


def cost_hessian(waypoints, durations, *, start=None, end=None) -> np.ndarray:
    """d2J/dT2, the exact (m, m) Hessian of the optimal cost in the durations (planner.hessian)."""
    w, T, s, e = prepare_problem(waypoints, durations, start, end)
    return hessian_from_coefficients(minsnap.solve_coefficients(w, T, s, e), T)


def rescaled(traj: Trajectory, factor: float) -> Trajectory:
    """The same path flown with every duration multiplied by `factor`.

    Exact for rest-to-rest boundaries (the normalised coefficients do not change; speed
    scales by 1/factor, acceleration 1/factor^2, cost factor^-7). With moving boundaries
    the problem is re-solved with the boundary derivatives kept.
    """
    T = traj.durations * factor
    if not traj.start.any() and not traj.end.any():
        return Trajectory(traj.waypoints, T, traj.coefficients, traj.start, traj.end, traj.cost * factor ** -7.0)
    a = minsnap.solve_coefficients(traj.waypoints, T, traj.start, traj.end)
    return Trajectory(traj.waypoints, T, a, traj.start, traj.end, minsnap.cost_from_coefficients(a, T))
