"""Initial point for planner.timeopt: a speed profile that does not stop at the corners.

The stop-and-go allocation (rest at every waypoint) is far from the time optimum of a leg with
many corners, and L-BFGS spends most of its iterations getting there. Here each interior waypoint
gets a corner speed: the vehicle turns on a circular arc tangent to both drawn lines that stays
within the acceptance sphere (the arc's middle is `depth` inside the corner), at a centripetal
acceleration `k_corner` times the horizontal limit; the speed along the polyline is then the
largest one within each segment's line speed that reaches those corner speeds under the
trapezoid acceleration with the S-curve's ramp time (forward and backward passes). Piece
times are the times of that profile at the piece points, and each interior waypoint starts
moved along the corner's bisector towards the arc. Only an initial guess: the optimiser and
the exact verification decide what is flown.
"""
from __future__ import annotations

import numpy as np

from .stopandgo import _accel_phase, line_limits

K_CORNER = 0.7     # centripetal acceleration at a corner, in units of the horizontal limit
DEPTH = 0.5        # how far inside the (optimiser's) sphere the arc's middle lies, in radii
GRID = 48          # speed-profile cells per drawn segment


def corner_profile(W, r_opt, start_speed, limits):
    """(corner speeds (n,), per-segment line speed, ramp acceleration, unit bisector offsets
    (n, 3) scaled in [0, 1) of the sphere radius) for the sub-leg through W (n, 3)."""
    d = np.diff(W, axis=0)
    L = np.linalg.norm(d, axis=1)
    e = d / np.maximum(L, 1e-300)[:, None]
    v, a, j = line_limits(d, limits)
    ta, _ = _accel_phase(v, a, j)
    a_r = v / ta                                           # trapezoid with the S-curve's ramp time
    n = len(W)
    vc = np.zeros(n)
    off = np.zeros((n, 3))
    if n > 2:
        cosang = np.clip((e[:-1] * e[1:]).sum(1), -1.0, 1.0)      # cos of the deflection angle
        half = np.arccos(cosang) / 2.0
        c = np.cos(half)
        depth = DEPTH * r_opt[1:-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            R = np.where(c < 1.0 - 1e-12, depth / (1.0 / np.maximum(c, 1e-9) - 1.0), np.inf)
        a_h = K_CORNER * limits.a_horizontal
        vc[1:-1] = np.minimum(np.minimum(v[:-1], v[1:]), np.sqrt(a_h * R))
        bis = e[1:] - e[:-1]                                       # points to the inside of the turn
        nb = np.linalg.norm(bis, axis=1)
        ok = nb > 1e-9
        off[1:-1][ok] = (bis[ok] / nb[ok, None]) * DEPTH
    vc[0] = min(start_speed, v[0])
    # reachable corner speeds: forward then backward passes
    for i in range(1, n):
        vc[i] = min(vc[i], np.sqrt(vc[i - 1] ** 2 + 2.0 * a_r[i - 1] * L[i - 1]))
    for i in range(n - 2, -1, -1):
        vc[i] = min(vc[i], np.sqrt(vc[i + 1] ** 2 + 2.0 * a_r[i] * L[i]))
    return vc, v, a_r, L, off


def segment_times_at(vc, v, a_r, L, fracs):
    """Times at the fractions fracs (n_seg, k) (in [0, 1]) of each segment along the profile."""
    g = (np.arange(GRID) + 0.5) / GRID
    x = g[None, :] * L[:, None]
    sp = np.minimum(v[:, None], np.minimum(np.sqrt(vc[:-1, None] ** 2 + 2.0 * a_r[:, None] * x),
                                           np.sqrt(vc[1:, None] ** 2 + 2.0 * a_r[:, None] * (L[:, None] - x))))
    t = np.zeros((len(L), GRID + 1))
    np.cumsum((L / GRID)[:, None] / np.maximum(sp, 1e-6), axis=1, out=t[:, 1:])
    u = np.clip(np.asarray(fracs, float), 0.0, 1.0) * GRID                 # linear interpolation in the grid
    i0 = np.minimum(u.astype(int), GRID - 1)
    w = u - i0
    rows = np.arange(len(L))[:, None]
    return t[rows, i0] * (1.0 - w) + t[rows, i0 + 1] * w


def sphere_coordinates(f):
    """xi with 2 xi / (1 + |xi|^2) = f (|f| < 1): the inverse of timeopt's sphere map."""
    phi = np.linalg.norm(f, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(phi > 1e-12, (1.0 - np.sqrt(np.maximum(1.0 - phi * phi, 0.0))) / (phi * phi), 0.5)
    return f * k
