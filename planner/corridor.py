"""Minimum snap with inequality constraints, as a QP over the polynomial coefficients (OSQP).

Variables are the normalised coefficients of planner.minsnap (per segment, per axis).
Equalities: positions at waypoints, the boundary derivatives, and continuity of
derivatives 1..4 at interior waypoints (snap continuous; with no active inequality the
optimum is C^6 anyway and equals the banded solution). Inequalities at `samples` points
inside each segment:

* corridor r: the distance from the straight line between the segment's waypoints is kept
  <= r through a polygon inscribed in the circle of radius r in the plane normal to the
  segment (2D: the two sides; 3D: a regular octagon, facets at r cos(pi/8)), so every
  sample satisfies the true distance bound;
* vmax / amax: per-axis bounds |v_d| <= vmax, |a_d| <= amax (a box, not the norm).
Constraints hold at the samples, not between them: take enough samples for your scale.
"""
from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from . import minsnap
from .trajectory import Trajectory
from .validation import prepare_problem

_F = minsnap._F
_FACT = minsnap._FACT


class InfeasibleProblem(ValueError):
    """The constrained min-snap problem has no solution with these durations and bounds."""


def _normals(direction: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit directions spanning the plane normal to `direction`, and the facet distance factor."""
    D = direction.shape[0]
    if D == 2:
        return np.array([[-direction[1], direction[0]]]), 1.0
    # any vector not parallel to the segment gives an orthonormal normal basis
    helper = np.eye(3)[np.argmin(np.abs(direction))]
    n1 = np.cross(direction, helper)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(direction, n1)
    ang = np.pi / 4 * np.arange(4)
    return np.cos(ang)[:, None] * n1 + np.sin(ang)[:, None] * n2, np.cos(np.pi / 8)


def min_snap_constrained(waypoints, durations, *, start=None, end=None, corridor=None, vmax=None, amax=None,
                         samples: int = 16, eps: float = 1e-9, max_iter: int = 200000) -> Trajectory:
    """Minimum-snap trajectory with a corridor and/or per-axis velocity/acceleration bounds (OSQP)."""
    w, T, s0, s1 = prepare_problem(waypoints, durations, start, end)
    m, D = T.shape[0], w.shape[1]
    for name, val in (("corridor", corridor), ("vmax", vmax), ("amax", amax)):
        if val is not None and not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name}={val!r} must be a positive finite number, or None for no bound.")
    if corridor is not None and D == 1:
        raise ValueError("a corridor needs 2D or 3D waypoints; in 1D the path is the line itself, so drop corridor=.")
    n = m * 8 * D
    idx = np.arange(n).reshape(m, 8, D)

    # cost: sum_i T_i^-7 a^T Q a, normalised so its largest block is O(1)
    wgt = T ** -7.0
    wgt = wgt / wgt.max()
    P = sp.block_diag([sp.kron(minsnap._Q * wi, sp.eye(D)) for wi in wgt], format="csc")

    rows, cols, vals, lo, hi = [], [], [], [], []
    r = 0

    def add(entries, lower, upper):
        nonlocal r
        for c, v in entries:
            rows.append(r); cols.append(c); vals.append(v)
        lo.append(lower); hi.append(upper)
        r += 1

    for d in range(D):
        for k in range(4):  # boundary derivatives, scaled by T^k / k!
            b0 = w[0, d] if k == 0 else s0[k - 1, d] * T[0] ** k / _FACT[k]
            add([(idx[0, k, d], 1.0)], b0, b0)
            b1 = w[-1, d] if k == 0 else s1[k - 1, d] * T[-1] ** k / _FACT[k]
            add([(idx[-1, j, d], _F[k, j] / _FACT[k]) for j in range(k, 8)], b1, b1)
        for i in range(1, m):
            add([(idx[i - 1, j, d], 1.0) for j in range(8)], w[i, d], w[i, d])
            add([(idx[i, 0, d], 1.0)], w[i, d], w[i, d])
            rho = T[i] / T[i - 1]
            for k in range(1, 5):
                ent = [(idx[i - 1, j, d], _F[k, j] / _FACT[k] * rho ** (k / 2)) for j in range(k, 8)]
                ent.append((idx[i, k, d], -rho ** (-k / 2)))
                add(ent, 0.0, 0.0)

    s = (np.arange(samples) + 0.5) / samples
    powers = s[:, None] ** np.arange(8)[None, :]                      # value
    dpow = np.zeros_like(powers); dpow[:, 1:] = np.arange(1, 8) * s[:, None] ** np.arange(7)  # d/ds
    ddpow = np.zeros_like(powers)
    ddpow[:, 2:] = (np.arange(2, 8) * np.arange(1, 7)) * s[:, None] ** np.arange(6)
    for i in range(m):
        if corridor is not None:
            u = (w[i + 1] - w[i]) / np.linalg.norm(w[i + 1] - w[i])
            normals, factor = _normals(u)
            bound = corridor * factor
            for nu in normals:
                off = float(nu @ w[i])
                for l in range(samples):
                    ent = [(idx[i, j, d], nu[d] * powers[l, j]) for j in range(8) for d in range(D) if nu[d] != 0]
                    add(ent, off - bound, off + bound)
        for lim, basis, scale in ((vmax, dpow, T[i]), (amax, ddpow, T[i] ** 2)):
            if lim is None:
                continue
            for d in range(D):
                for l in range(samples):
                    add([(idx[i, j, d], basis[l, j]) for j in range(8) if basis[l, j] != 0], -lim * scale, lim * scale)

    A = sp.csc_matrix((vals, (rows, cols)), shape=(r, n))
    solver = osqp.OSQP()
    solver.setup(P, np.zeros(n), A, np.array(lo), np.array(hi), eps_abs=eps, eps_rel=eps, polishing=True,
                 max_iter=max_iter, verbose=False)
    res = solver.solve(raise_error=False)
    status = res.info.status_val
    if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
        raise InfeasibleProblem("the constrained min-snap problem is infeasible: no trajectory with these durations "
                                "meets the corridor/velocity/acceleration bounds; lengthen the durations or relax the bounds.")
    if status not in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
        raise RuntimeError(f"OSQP stopped without a solution ({res.info.status}); raise max_iter or relax eps.")
    a = res.x.reshape(m, 8, D)
    traj = Trajectory(w, T, a, s0, s1, minsnap.cost_from_coefficients(a, T))
    traj.solver_status = res.info.status
    return traj


def corridor_distance(traj: Trajectory, samples: int = 16) -> np.ndarray:
    """Distance from each segment's straight line at the same sample points the QP uses, (m, samples)."""
    w = traj.waypoints
    s = (np.arange(samples) + 0.5) / samples
    out = np.empty((len(traj.durations), samples))
    for i, (t0, Ti) in enumerate(zip(traj.breaks[:-1], traj.durations)):
        p = traj(t0 + s * Ti)
        u = (w[i + 1] - w[i]) / np.linalg.norm(w[i + 1] - w[i])
        rel = p - w[i]
        out[i] = np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1)
    return out
