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

from .memo import memo
from .stopandgo import _accel_phase, line_limits

K_CORNER = 0.7     # centripetal acceleration at a corner, in units of the horizontal limit
DEPTH = 0.5        # how far inside the (optimiser's) sphere the arc's middle lies, in radii
GRID = 48          # speed-profile cells per drawn segment


@memo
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
    # reachable corner speeds, forward then backward: in squared speeds u the pass
    # u_i = min(u_i, u_{i-1} + c_{i-1}) (c = 2 a L) is a running minimum of u - C, C = cumsum(c)
    c = 2.0 * a_r * L
    C = np.r_[0.0, np.cumsum(c)]
    u = C + np.minimum.accumulate(vc * vc - C)
    Cb = np.r_[np.cumsum(c[::-1])[::-1], 0.0]
    u = Cb + np.minimum.accumulate((u - Cb)[::-1])[::-1]
    return np.sqrt(np.maximum(u, 0.0)), v, a_r, L, off


@memo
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


# ---------------------------------------------------------------------------------------------
# a complete start given from outside (a learned model): plan_leg(start=LegStart(...) or a name)


class LegStart:
    """A complete initial point for plan_leg, used as given (only the pieces whose sampled peaks
    exceed a limit are stretched, locally; the rest ends start on the S-curve's jerk step).

    segment_times: (N-1,) seconds per drawn segment, shared among its pieces as the hand-made
    corner-speed profile shares them. corner_cuts: (N, 3) or None, each waypoint's offset from
    the drawn one in units of its acceptance radius (NED; only the interior waypoints' are used;
    None: the drawn corners); the intermediate points then start on the straight lines between
    the cut waypoints. piece_times (m,) and piece_points (m+1, 3): every piece of the leg as
    planner.timeopt.leg_pieces cuts it (used instead of the above when the leg is planned in one
    piece structure: no holds, a rest start). source: the name the report gives the start."""

    def __init__(self, segment_times, corner_cuts=None, piece_times=None, piece_points=None, source: str = "given"):
        self.segment_times = np.asarray(segment_times, dtype=float).reshape(-1)
        self.corner_cuts = None if corner_cuts is None else np.asarray(corner_cuts, dtype=float).reshape(-1, 3)
        self.piece_times = None if piece_times is None else np.asarray(piece_times, dtype=float).reshape(-1)
        self.piece_points = None if piece_points is None else np.asarray(piece_points, dtype=float).reshape(-1, 3)
        self.source = source

    def check(self, n: int) -> "LegStart":
        t, c = self.segment_times, self.corner_cuts
        if t.shape != (n - 1,) or not (np.isfinite(t).all() and (t > 0).all()):
            raise ValueError(f"segment_times must be {n - 1} positive finite seconds, one per drawn segment; "
                             f"got shape {t.shape}.")
        if c is not None and (c.shape != (n, 3) or not np.isfinite(c).all()):
            raise ValueError(f"corner_cuts must be ({n}, 3) finite offsets in acceptance radii, one per waypoint; "
                             f"got shape {c.shape}.")
        pt, pq = self.piece_times, self.piece_points
        if (pt is None) != (pq is None) or (pt is not None and (
                pq.shape != (len(pt) + 1, 3) or not (np.isfinite(pt).all() and (pt > 0).all() and np.isfinite(pq).all()))):
            raise ValueError("piece_times (m,) positive seconds and piece_points (m+1, 3) finite metres go together.")
        return self

    def part(self, i0: int, i1: int, whole: bool):
        """(times, cuts, (piece times, points) or None) of the sub-leg through waypoints i0..i1;
        the pieces only for the whole leg from rest (`whole`)."""
        pieces = (self.piece_times, self.piece_points) if whole and self.piece_times is not None else None
        return (self.segment_times[i0:i1], None if self.corner_cuts is None else self.corner_cuts[i0:i1 + 1],
                pieces)


def cross_rows(a, b) -> np.ndarray:
    """np.cross of (n, 3) rows, without its axis handling (that is most of its time on a leg)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def corner_frames(W) -> np.ndarray:
    """(n, 3, 3) per waypoint of the polyline W (n, 3): rows b (the bisector, towards the inside
    of the turn), t (along the travel, in the turn's plane) and c = t x b (across the turn's
    plane), orthonormal. A straight-through (or end) waypoint takes b horizontal,
    perpendicular to its direction. The frame depends only on the drawn geometry, so a corner
    cut expressed in it is invariant to yaw, translation and scale."""
    W = np.asarray(W, float)
    d = np.diff(W, axis=0)
    e = d / np.maximum(np.linalg.norm(d, axis=1), 1e-300)[:, None]
    e_in = np.vstack([e[:1], e])           # direction into each waypoint (the first: its outgoing one)
    e_out = np.vstack([e, e[-1:]])
    t = e_in + e_out
    t /= np.maximum(np.linalg.norm(t, axis=1), 1e-12)[:, None]
    b = e_out - e_in
    nb = np.linalg.norm(b, axis=1)
    straight = nb < 1e-6
    # straight through: b horizontal, perpendicular to t (or north when t is vertical)
    h = np.stack([-t[:, 1], t[:, 0], np.zeros(len(t))], axis=1)   # z x t
    nh = np.sqrt((h * h).sum(1))
    h = np.where(nh[:, None] > 1e-9, h / np.maximum(nh, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
    b = np.where(straight[:, None], h, b / np.maximum(nb, 1e-12)[:, None])
    b -= (b * t).sum(1, keepdims=True) * t  # exactly perpendicular to t
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return np.stack([b, t, cross_rows(t, b)], axis=1)


STARTS_GROUP = "planner.starts"
_STARTS: dict = {}


def register_start(name: str, fn) -> None:
    """fn(waypoints (N, 3), limits, corridor, acceptance (N,)) -> LegStart: a named start for
    plan_leg(start=name)."""
    _STARTS[name] = fn


def start_provider(name: str):
    """The start provider called `name`: registered, or an installed plugin (entry point group
    planner.starts; installs whose metadata predates that group: the planner.allocators plugin
    of the same name, if its module has `timeopt_start`). Raises LookupError if there is none."""
    if name in _STARTS:
        return _STARTS[name]
    from importlib import import_module
    from importlib.metadata import entry_points
    for ep in entry_points(group=STARTS_GROUP):
        if ep.name == name:
            _STARTS[name] = ep.load()
            return _STARTS[name]
    for ep in entry_points(group="planner.allocators"):
        if ep.name == name:
            fn = getattr(import_module(ep.module), "timeopt_start", None)
            if fn is not None:
                _STARTS[name] = fn
                return fn
    raise LookupError(f"no start called {name!r} is installed")
