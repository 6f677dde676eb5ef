"""Time-optimal leg planning: minimise rho * T + J (snap) under speed/accel/jerk limits and a
corridor, with the trajectory's waypoints free inside their acceptance spheres.

Algorithm (MINCO/GCOPTER, Wang et al. T-RO 2022, on our Hermite banded solve):
- a leg splits at holds (`stops`) into rest-to-rest sub-legs (the first may start moving);
- each drawn segment is cut into pieces no longer than 2 d_acc (d_acc: the distance an S-curve
  needs to reach cruise speed from rest) nor than PIECE_SECONDS at the line's speed, so a long
  segment can accelerate, cruise and brake, plus
  three short pieces where the sub-leg starts or stops at rest (the S-curve's jerk phases);
- decision variables: log-durations of every piece, interior waypoints through a smooth map onto
  their acceptance sphere (q = w + r 2 xi / (1 + |xi|^2): always inside, no constraint needed;
  free rather than fixed because a corner cut inside the sphere is what lets the vehicle keep its
  speed), intermediate points (kept in the corridor by the penalty), the jerk at both ends
  (rest means v = a = 0; a free jerk lets the start and stop follow the S-curve's jerk step);
- objective rho * sum T + J + penalties integrated along each piece (planner.penalties); the
  coefficients and the gradient come from one banded Cholesky factorisation used twice (the solve
  and its adjoint; planner.fasteval, compiled by numba when installed, else numpy; the same maths
  as planner.minsnap + planner.adjoint, which the tests check), O(pieces); L-BFGS with simple
  bounds (planner.lbfgs: memory 20, one H0 scale per variable block, none of scipy's per-iteration
  overhead) until the objective falls by less than CONV_TOL over CONV_WINDOW iterations, at most
  max_iter (100), so the whole plan is linear in N;
- the optimiser sees limits as penalties, so afterwards every sub-leg is verified exactly
  (planner.verify) and repaired: the pieces still over a limit are stretched on their own (a few
  rounds, the path re-solved through the same points), then a rest-to-rest sub-leg is time-scaled
  so the binding limit is exactly active (that factor alone when the local stretch does not pay
  or leaves the corridor; it does not move the path); a corridor failure re-solves
  with a 10x corridor weight and a tighter margin, and as a last resort the sub-leg stops at every
  waypoint on the drawn lines (inside the corridor by construction).
Initial point (planner.warmstart): a speed profile with a corner speed at every interior
waypoint (the arc that fits its acceptance sphere at a fraction of the acceleration limit) gives
each piece's time, and each interior waypoint starts moved towards that arc; the pieces whose
sampled peaks exceed the limits are stretched locally (then one factor for what is left). A
single straight line keeps the S-curve shares. A given start (planner.LegStart, e.g. the learned
model's through start="learned": every piece's time and end point, or segment times and corner
cuts) is used as given: only the pieces whose sampled peaks exceed a limit are stretched, never
one global factor, and the rest ends start on the S-curve's jerk step; if the verification
cannot accept its plan, the sub-leg is planned again from the hand-made start.
Verification costs O(pieces) too: exact peaks from roots only on the pieces whose Bernstein bound
can reach the peak, the corridor samples in one compiled pass when numba is installed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import lbfgs, minsnap
from .memo import memo, scope as memo_scope
from .adjoint import chain, snap_cost_terms
from . import warmstart
from .brake import brake_to_rest
from .fasteval import Evaluator, coefficients, piece_factors
from .penalties import PenaltySpec, penalty_terms, sampled_peaks
from .leginput import LegLimits, as_waypoints3, per_point, vector3
from .stopandgo import _accel_phase, line_limits, scurve_time, scurve_times_at, segment_scurve_times, stop_and_go_time
from .trajectory import Trajectory
from .verify import LIMIT_NAMES, LIMIT_ORDER, corridor_check, limit_peaks, speed_bound, time_factor


@dataclass
class PlanReport:
    """What plan_leg achieved, verified on the returned polynomials."""

    total_time: float
    stop_and_go_time: float
    corridor: float
    corridor_deviation: float        # max distance from the drawn lines outside acceptance spheres (+ bound slack)
    corridor_bound: float            # certified max of the allowed-set violation; <= 0 means inside everywhere
    peaks: dict                      # exact peaks, keys as LegLimits fields
    limits: LegLimits
    iterations: int
    evaluations: int
    solve_ms: float
    sublegs: int
    pieces: int
    repairs: list = field(default_factory=list)  # what the verification had to fix, one line each
    piece_segment: np.ndarray | None = None      # (pieces,) drawn segment (waypoint i -> i+1) of each piece
    start: str = "hand-made"                     # the initial point: hand-made, learned, segment times (+ why not learned)

    @property
    def ratio(self) -> float:
        return self.total_time / self.stop_and_go_time if self.stop_and_go_time > 0 else float("nan")

    @property
    def within_limits(self) -> bool:
        return all(self.peaks[k] <= getattr(self.limits, k) * (1 + 1e-6) for k in LIMIT_NAMES)

    def __str__(self) -> str:
        pk = ", ".join(f"{k} {self.peaks[k]:.2f}/{getattr(self.limits, k):g}" for k in LIMIT_NAMES)
        return (f"T {self.total_time:.1f} s ({self.ratio:.2f}x stop-and-go {self.stop_and_go_time:.1f} s), "
                f"corridor dev {self.corridor_deviation:.2f}/{self.corridor:g} m, {pk}; "
                f"{self.iterations} it from the {self.start} start, {self.solve_ms:.1f} ms")


class PlannedTrajectory(Trajectory):
    """A Trajectory (sampled by the companion as usual) with the plan's `report`."""

    report: PlanReport


# ---------------------------------------------------------------------------------------------
# one sub-leg (rest at the end; rest or moving at the start)


@dataclass
class _SubLeg:
    W: np.ndarray            # (n, 3) drawn waypoints
    r: np.ndarray            # (n,) acceptance radii used for the corridor exemption
    start: np.ndarray        # (3, 3) v, a, j at the start
    piece_seg: np.ndarray    # (m,) drawn segment of each piece
    Q0: np.ndarray           # (m+1, 3) initial piece points
    T0: np.ndarray           # (m,) initial durations
    wp_idx: np.ndarray       # piece-point indices that are interior waypoints (free in their sphere)
    wp_of: np.ndarray        # their drawn waypoint index
    in_idx: np.ndarray       # piece-point indices that are intermediate points
    xi0: np.ndarray | None = None  # initial sphere coordinates of the interior waypoints
    Qs: np.ndarray | None = None   # a given start's piece points (its intermediate points off the drawn lines)


MAXCOR = 20
W_KIN, W_COR = 1e3, 1e4  # penalty weights, in units of rho
MARGIN = 0.1  # the optimiser keeps this fraction of the corridor and sphere radii in reserve
PIECE_LENGTH = 2.0  # in units of the distance to reach cruise speed from rest
# ... and a piece lasts at most this long at its line's speed: a degree-7 piece follows a few jerk
# phases, and where the S-curve takes longer than this to reach cruise speed (low jerk or
# acceleration limits at a high speed: ArduPilot's WPNAV defaults, 10 m/s, 2.5 m/s^2, 1 m/s^3,
# take 6.5 s) a 2 d_acc piece must speed up and slow down in one polynomial; where the corners
# force slow passes the plan came out slower than stopping at every waypoint (1.27-1.39x
# stop-and-go on an ArduPilot SITL mission, 0.85-0.89x with this bound). PX4's defaults (2.4 s)
# are not affected.
PIECE_SECONDS = 2.5
WARM = True  # initial allocation from planner.warmstart's corner speeds (else the S-curves, stop-and-go)
STRETCH_ROUNDS = 4
GIVEN_STRETCH_ROUNDS = 3  # a given start is only stretched locally (2 rounds do as well as 8), no global factor
CONV_WINDOW = 5  # the convergence stop compares the objective with the one this many iterations back
# default relative decrease of the objective over CONV_WINDOW iterations below which the optimiser
# stops: the largest of 3e-3 / 1e-3 / 3e-4 / 1e-4 whose plans stay within 0.3 % (mean, every row)
# of the hand-made start's 100-iteration flight time on bench/warmstart.py's held-out legs, for
# each start: the hand-made one (CONV_TOL) and a given one such as the learned start (CONV_TOL_GIVEN)
CONV_TOL = 1e-4       # (3e-4 passed in one of four runs of the bench, 1e-4 in all)
CONV_TOL_GIVEN = 1e-3  # (3e-3 passed in two of four)
MAX_CUT = 0.95   # a given corner cut is kept this far inside the optimiser's sphere (the map's edge is at infinity)


@memo
def _pieces(W, moving: bool, limits):
    """The piece structure of a sub-leg through W: per drawn segment its pieces' end fractions
    F (n_seg, k) (valid where `valid`), their count, and the lines' figures."""
    d = np.diff(W, axis=0)
    L = np.linalg.norm(d, axis=1)
    v, a, j = line_limits(d, limits)
    _, dacc = _accel_phase(v, a, j)
    ts = segment_scurve_times(d, limits)
    n_seg = len(L)
    # pieces no longer than ~2x the distance to reach cruise speed: each piece is short enough
    # in time for its K samples to see the limits, and a long line can cruise
    k = np.maximum(1, np.ceil(L / np.minimum(PIECE_LENGTH * dacc, PIECE_SECONDS * v))).astype(int)
    fracs = {}
    for s in {0, n_seg - 1}:
        # where the leg starts or ends at rest the S-curve has three jerk phases within
        # d_acc: two extra pieces there let the polynomial follow them
        e = min(dacc[s], L[s] / 2)
        ends = ([0.35 * e, 0.7 * e, e] if s == 0 and not moving else []) + \
               ([L[s] - e, L[s] - 0.7 * e, L[s] - 0.35 * e] if s == n_seg - 1 else [])
        if ends:
            dist = list(np.arange(1, k[s]) / k[s] * L[s])
            dist = [x for x in dist if min(abs(x - y) for y in ends) > 0.3 * e] + ends
            dist = np.unique(np.round(np.array(dist + [L[s]]), 9))
            fracs[s] = dist[dist > 1e-9 * L[s]] / L[s]
    cnt = k.copy()
    for s, f in fracs.items():
        cnt[s] = len(f)
    n_max = int(cnt.max())
    col = np.arange(1, n_max + 1)[None, :]
    valid = col <= cnt[:, None]
    F = np.where(valid, np.round(col / k[:, None] * L[:, None], 9) / L[:, None], 1.0)  # evenly spaced
    for s, f in fracs.items():
        F[s] = 1.0
        F[s, :len(f)] = f
    return d, L, v, a, j, ts, cnt, F, valid


def leg_pieces(waypoints, acceptance, limits: LegLimits | None = None) -> dict:
    """The pieces plan_leg cuts a rest-to-rest leg with no holds into, and the hand-made start's
    time for each: dict(segment (m,) drawn segment of each piece, frac (m,) the fraction of its
    segment at the piece's end, time (m,) seconds). What a piece-level LegStart must match."""
    limits = LegLimits() if limits is None else limits
    W = as_waypoints3(waypoints)
    r = per_point(acceptance, len(W), "acceptance", 2.0, allow_zero=True)
    d, L, v, a, j, ts, cnt, F, valid = _pieces(W, False, limits)
    tq = _profile_times(W, r * (1.0 - MARGIN), np.zeros((3, 3)), limits, L, v, a, j, ts, cnt, F)
    T = np.diff(np.concatenate([np.zeros((len(L), 1)), tq], axis=1), axis=1)[valid]
    return dict(segment=np.repeat(np.arange(len(L)), cnt), frac=F[valid], time=np.maximum(T, 1e-2))


def _profile_times(W, r_opt, start, limits, L, v, a, j, ts, cnt, F, profile=None):
    """Cumulative times (n_seg, k) at the piece ends of the hand-made start's speed profile
    (profile: warmstart.corner_profile's result when the caller has it)."""
    if WARM and len(L) > 1:
        vc, vl, a_r, _, _ = profile or warmstart.corner_profile(W, r_opt, float(np.linalg.norm(start[0])), limits)
        return warmstart.segment_times_at(vc, vl, a_r, L, F)
    tq = scurve_times_at(L, v, a, j, F * L[:, None])
    tq[np.arange(len(L)), cnt - 1] = ts
    return tq


def _split(W, r, start, limits, given=None):
    """Pieces per drawn segment and the initial point. given: (segment times (n-1,), corner cuts
    (n, 3) in acceptance radii or None, corner speeds or None, piece times, piece points or
    None), a start from outside (a learned model): each segment's pieces share its time in the
    corner-speed profile's proportions, the waypoints start at the given cuts, the intermediate
    points on the lines between them (or all pieces as given, when their count matches), and
    only the pieces whose sampled peaks exceed a limit are stretched."""
    d, L, v, a, j, ts, cnt, F, valid = _pieces(W, bool(start.any()), limits)
    n_seg = len(L)
    warm = WARM and n_seg > 1  # one straight line: its S-curve is the optimum's shape
    r_opt = r * (1.0 - MARGIN)
    off, profile = np.zeros((len(W), 3)), None
    if warm:
        profile = warmstart.corner_profile(W, r_opt, float(np.linalg.norm(start[0])), limits)
        off = profile[4]
    tq = _profile_times(W, r_opt, start, limits, L, v, a, j, ts, cnt, F, profile)
    Qs, pieces = None, None
    if given is not None:
        seg_times, cuts, pieces = given
        tq = tq * (seg_times / tq[np.arange(n_seg), cnt - 1])[:, None]
        off = np.zeros((len(W), 3))
        if cuts is not None:  # acceptance radii -> the optimiser's radii
            off = cuts * (r / r_opt)[:, None]
    T0 = np.diff(np.concatenate([np.zeros((n_seg, 1)), tq], axis=1), axis=1)[valid]
    Q0 = np.vstack([W[:1], (W[:-1, None, :] + F[:, :, None] * d[:, None, :])[valid]])
    seg = np.repeat(np.arange(n_seg), cnt)
    is_wp = np.zeros(len(T0), bool)
    is_wp[np.cumsum(cnt) - 1] = True                  # the last point of each segment is its waypoint
    wp_idx = 1 + np.flatnonzero(is_wp[:-1])
    in_idx = 1 + np.flatnonzero(~is_wp[:-1])
    T0 = np.maximum(T0, 1e-2)
    wp_of = np.arange(1, n_seg)
    if pieces is not None and len(pieces[0]) == len(T0):   # every piece given (same structure)
        T0, Qs = np.maximum(pieces[0], 1e-2), pieces[1].copy()
        off[wp_of] = (Qs[wp_idx] - W[wp_of]) / r_opt[wp_of, None]
    # start the optimiser within the limits: the polynomial through these points with the
    # S-curve's times overshoots them (much in jerk); one time factor from sampled peaks
    xi0 = None
    if given is not None:
        nrm = np.linalg.norm(off, axis=1, keepdims=True)   # inside the sphere map's reach
        off = off * np.minimum(1.0, MAX_CUT / np.maximum(nrm, 1e-12))
        off[0] = off[-1] = 0.0
        C = W + r_opt[:, None] * off                  # the cut waypoints; the points between on their lines
        if Qs is None:
            Qs = np.vstack([W[:1], (C[:-1, None, :] + F[:, :, None] * (C[1:] - C[:-1])[:, None, :])[valid]])
        Qs[0], Qs[wp_idx], Qs[-1] = W[0], C[wp_of], W[-1]
        T0 = _local_stretch(Qs, T0, start, limits, GIVEN_STRETCH_ROUNDS, finish=False, end=_end_jerk_state(W, start, limits))
        xi0 = warmstart.sphere_coordinates(off[wp_of])
    elif warm:
        Qw = Q0.copy()
        Qw[wp_idx] = W[wp_of] + r_opt[wp_of, None] * off[wp_of]
        T0 = _local_stretch(Qw, T0, start, limits)
        xi0 = warmstart.sphere_coordinates(off[wp_of])
    else:
        a = coefficients(Q0, T0, start, np.zeros((3, 3)))
        T0 = T0 * max(1.0, time_factor(sampled_peaks(a, T0), limits))
    return _SubLeg(W, r, start, seg, Q0, T0, wp_idx, wp_of, in_idx, xi0, Qs)


def _end_jerk_state(W, start, limits):
    """(start, end) states of a given start: at a rest end the S-curve's jerk step, the line's
    jerk limit along the first (last) line (the optimum's ends follow it; a polynomial started
    with zero jerk there needs ~5-8 % more time within the same limits). A moving start keeps 0."""
    d = np.diff(W[[0, 1, -2, -1]], axis=0)[[0, 2]]
    _, _, j = line_limits(d, limits)
    e = d / np.linalg.norm(d, axis=1, keepdims=True)
    st, en = start.copy(), np.zeros((3, 3))
    if not start[:2].any():
        st[2] = j[0] * e[0]
    en[2] = j[1] * e[1]
    return st, en


def _end_jerks(sl: _SubLeg, limits: LegLimits) -> np.ndarray:
    """The packed end jerks (units of the jerk limit) of _end_jerk_state."""
    st, en = _end_jerk_state(sl.W, sl.start, limits)
    return np.clip(np.r_[st[2], en[2]] / limits.jerk, -1.0, 1.0)


def _local_stretch(Q, T, start, limits, rounds=STRETCH_ROUNDS, finish=True, end=None):
    """Stretch the pieces whose sampled peaks exceed the limits (each by its own factor, spread
    to its neighbours), a few rounds, then (finish) one global factor for what is left.
    end: (start, end) states with the end jerks, else the start and rest with zero jerk."""
    st, en = (start, np.zeros((3, 3))) if end is None else end
    for _ in range(rounds):
        a = coefficients(Q, T, st, en)
        f = piece_factors(a, T, limits)
        f = np.maximum(f, np.maximum(np.r_[f[1:], 1.0], np.r_[1.0, f[:-1]]) ** 0.5)
        if f.max() <= 1.0:
            return T
        T = T * np.maximum(f, 1.0)
    if not finish:
        return T
    a = coefficients(Q, T, start, np.zeros((3, 3)))
    return T * max(1.0, time_factor(sampled_peaks(a, T), limits))


def _piece_sets(sl: _SubLeg, radius_scale=1.0):
    """Per piece: own and neighbouring drawn segments, and the spheres at its segment's ends."""
    n_seg = len(sl.W) - 1
    s = sl.piece_seg
    cand = np.stack([s, np.maximum(s - 1, 0), np.minimum(s + 1, n_seg - 1)], axis=1)
    seg_a, seg_b = sl.W[cand], sl.W[cand + 1]
    ball_c = np.stack([sl.W[s], sl.W[s + 1]], axis=1)
    ball_r = np.stack([sl.r[s], sl.r[s + 1]], axis=1) * radius_scale
    return seg_a, seg_b, ball_c, ball_r


def _sphere_map(xi):
    """q offset = 2 xi / (1 + |xi|^2) (inside the unit ball) and its Jacobian (symmetric)."""
    n2 = (xi * xi).sum(-1, keepdims=True)
    f = 2.0 * xi / (1.0 + n2)
    Jm = 2.0 / (1.0 + n2)[..., None] * np.eye(3) - 4.0 * xi[..., :, None] * xi[..., None, :] / ((1.0 + n2) ** 2)[..., None]
    return f, Jm


class _Objective:
    """rho * sum T + J + P as a function of the packed variables, with its exact gradient.

    Variables: log duration factors (m), interior waypoints' sphere coordinates (3 each),
    intermediate points' offsets in corridor units (3 each), and the jerk at both ends in units
    of the jerk limit (3 + 3): at rest only velocity and acceleration must vanish, and a free
    end jerk lets the start and stop follow the S-curve's immediate jerk step."""

    def __init__(self, sl: _SubLeg, limits: LegLimits, corridor, rho, w_kin, w_cor, K, margin):
        self.sl, self.rho = sl, rho
        self.m = len(sl.T0)
        s = sl.piece_seg
        self.spec = PenaltySpec(limits.v_horizontal, limits.v_up, limits.v_down, limits.a_horizontal, limits.a_up,
                                limits.a_down, limits.jerk, sl.W[s], sl.W[s + 1],
                                np.stack([sl.r[s], sl.r[s + 1]], axis=1) * (1.0 - margin),
                                corridor * (1.0 - margin), w_kin * rho, w_cor * rho, K)
        self.r_wp = sl.r[sl.wp_of] * (1.0 - margin)
        self.c = corridor
        self.jl = limits.jerk
        self.scale = rho * sl.T0.sum()
        self.fast = Evaluator(self.m, self.spec, rho)
        self.evaluations = 0
        # fixed parts of the unpacking, computed once
        self._nw = len(sl.wp_idx)
        self._Q = sl.Q0.copy()
        self._wp_c = sl.W[sl.wp_of]
        self._r2 = 2.0 * self.r_wp
        self._in_c = sl.Q0[sl.in_idx]
        self._start, self._end = sl.start.copy(), np.zeros((3, 3))
        self._g = np.empty(self.n_vars())
        self._wp_i, self._in_i = sl.wp_idx.astype(np.int64), sl.in_idx.astype(np.int64)
        self._buf = (np.empty(self.m), np.empty_like(sl.Q0), np.empty((3, 3)), np.empty((3, 3)), np.empty(self._nw))

    def unpack(self, x):
        """(T, Q, (xi, 1 + |xi|^2) of the sphere map, start, end) for the packed variables x."""
        sl, m, nw = self.sl, self.m, self._nw
        T = sl.T0 * np.exp(x[:m])
        xi = x[m:m + 3 * nw].reshape(nw, 3)
        n1 = 1.0 + (xi * xi).sum(1)
        Q = self._Q
        Q[sl.wp_idx] = self._wp_c + (self._r2 / n1)[:, None] * xi  # the sphere map, 2 xi / (1 + |xi|^2)
        Q[sl.in_idx] = self._in_c + self.c * x[m + 3 * nw:-6].reshape(-1, 3)
        start, end = self._start, self._end
        start[2] = self.jl * x[-6:-3]
        end[2] = self.jl * x[-3:]
        return T, Q.copy(), (xi, n1), start.copy(), end.copy()

    def __call__(self, x):
        if self.fast.compiled:   # one compiled call: no numpy warnings to silence (errstate costs ~10 us)
            self.evaluations += 1
            try:
                return self._evaluate_compiled(x)
            except ZeroDivisionError:  # the compiled kernel's scalar division (a piece time underflowed)
                return 1e30, np.zeros_like(x)
        with np.errstate(all="ignore"):  # a trial step far out may overflow: it is then rejected
            try:
                return self._evaluate(x)
            except ZeroDivisionError:  # the compiled kernel's scalar division (a piece time underflowed)
                return 1e30, np.zeros_like(x)

    def _evaluate(self, x):
        self.evaluations += 1
        if self.fast.compiled:
            return self._evaluate_compiled(x)
        sl, m, nw = self.sl, self.m, self._nw
        T, Q, (xi, n1), start, end = self.unpack(x)
        F, dQ, dT, ds, de = self.fast.gradient(Q, T, start, end)
        if not np.isfinite(F):
            return 1e30, np.zeros_like(x)
        g = self._g
        g[:m] = dT * T
        # the sphere map's Jacobian (symmetric) applied to dQ: 2 / n1 v - 4 xi (xi . v) / n1^2, times r
        v = dQ[sl.wp_idx]
        g[m:m + 3 * nw] = ((self._r2 / n1)[:, None] * v - ((2.0 * self._r2 / (n1 * n1)) * (xi * v).sum(1))[:, None] * xi).ravel()
        g[m + 3 * nw:-6] = self.c * dQ[sl.in_idx].ravel()
        g[-6:-3] = self.jl * ds[2]
        g[-3:] = self.jl * de[2]
        return F / self.scale, g / self.scale

    def _evaluate_compiled(self, x):
        """_evaluate with the unpacking and packing compiled too (numba installed)."""
        k, sl, b = self.fast._kernel, self.sl, self._buf
        T, Q, start, end, n1 = b
        x = np.ascontiguousarray(x, dtype=float)
        k._unpack(x, sl.T0, sl.Q0, self._wp_i, self._wp_c, self._r2, self._in_i, self._in_c, self.c, self.jl,
                  self._start, T, Q, start, end, n1)
        F, dQ, dT, ds, de = self.fast.gradient(Q, T, start, end)
        if not np.isfinite(F):
            return 1e30, np.zeros_like(x)
        g = np.empty(x.size)
        k._pack(x, T, n1, self._wp_i, self._r2, self._in_i, self.c, self.jl, dQ, dT, ds, de, self.scale, g)
        return F / self.scale, g

    def n_vars(self):
        return self.m + 3 * (len(self.sl.wp_idx) + len(self.sl.in_idx)) + 6


def _optimise(sl, limits, corridor, rho, w_kin, w_cor, K, margin, x0, max_iter, tol, conv_tol=0.0):
    """L-BFGS with simple bounds (planner.lbfgs) from x0, at most max_iter
    iterations (0: x0 itself); with conv_tol > 0 it stops once the objective fell by less than
    conv_tol (relative) over the last CONV_WINDOW iterations."""
    obj = _Objective(sl, limits, corridor, rho, w_kin, w_cor, K, margin)
    x0 = np.zeros(obj.n_vars()) if x0 is None else x0
    if max_iter == 0:
        T, Q, _, start, end = obj.unpack(x0)
        return x0, _trajectory(Q, T, start, end), 0, 0
    lo, hi = np.full(obj.n_vars(), -np.inf), np.full(obj.n_vars(), np.inf)
    lo[:obj.m], hi[:obj.m] = -4.0, 4.0
    lo[-6:], hi[-6:] = -1.0, 1.0
    # one H0 scale per variable block (times, sphere points, corridor offsets, end jerks): fewer
    # iterations from the learned start
    nw, ni = len(sl.wp_idx), len(sl.in_idx)
    blocks = np.repeat(np.arange(4), [obj.m, 3 * nw, 3 * ni, 6])
    hist = []

    def stop(f):
        hist.append(f)
        return conv_tol > 0 and len(hist) > CONV_WINDOW and \
            hist[-1 - CONV_WINDOW] - hist[-1] <= conv_tol * abs(hist[-1])

    xs, _, nit, _ = lbfgs.minimize(obj, x0, lo, hi, max_iter=max_iter, memory=MAXCOR, ftol=tol, gtol=1e-9,
                                   blocks=blocks, callback=stop)
    T, Q, _, start, end = obj.unpack(xs)
    return xs, _trajectory(Q, T, start, end), nit, obj.evaluations


def _trajectory(Q, T, start, end=None, a=None) -> Trajectory:
    """The min-snap trajectory through Q with durations T (a: its coefficients when solved already)."""
    end = np.zeros((3, 3)) if end is None else end
    a = coefficients(Q, T, start, end) if a is None else a
    return Trajectory(Q, T, a, start, end, minsnap.cost_from_coefficients(a, T))


def _time_scaled(traj: Trajectory, eta: float) -> Trajectory:
    """Every duration times eta, exactly: with v = a = 0 at both ends the normalised coefficients
    do not change (the boundary jerk scales by eta^-3 with the rest)."""
    k = eta ** -np.arange(1.0, 4.0)[:, None]
    return Trajectory(traj.waypoints, traj.durations * eta, traj.coefficients, traj.start * k, traj.end * k,
                      traj.cost * eta ** -7.0)


LOCAL_FIT_ROUNDS = 3   # local stretches of the pieces over a limit before the one global factor
LOCAL_FIT_K = 24       # samples per piece for the local factors (the global fit is exact)


def _fit_and_check(traj: Trajectory, limits: LegLimits, sets, corridor):
    """The optimiser's plan within the limits: (trajectory, exact peaks, corridor bound, deviation).
    The penalties leave a few pieces over a limit (between samples, or where the weight is
    balanced by time); one time factor for the whole sub-leg then costs ~2-3 % of its flight
    time. So first only the pieces over a limit are stretched (each by its own factor, the path
    re-solved through the same points), then the global factor takes what is left; kept when
    that is faster than the global factor alone and stays in the corridor."""
    T, st, en = traj.durations, traj.start.copy(), traj.end.copy()
    best, best_total = None, np.inf
    for r in range(LOCAL_FIT_ROUNDS + 1):
        try:   # round 0: the optimiser's plan itself, its coefficients already solved
            a = traj.coefficients if r == 0 else coefficients(traj.waypoints, T, st, en)
        except ArithmeticError:  # a stretched piece made the system singular: one factor only
            break
        with np.errstate(all="ignore"):
            f = np.maximum(piece_factors(a, T, limits, LOCAL_FIT_K), 1.0)
        if not np.isfinite(f).all():
            break
        # what one factor on top would give (sampled peaks: at most the exact factor's total, so
        # a plan below round 0's figure is below the global factor's too)
        total = T.sum() * f.max()
        if r == 0:
            glob_total = total
        if r and total < min(best_total, glob_total):
            best, best_total = (T, st.copy(), en.copy(), a), total
        if f.max() <= 1.0 or r == LOCAL_FIT_ROUNDS:
            break
        T = T * f
        st[2] *= f[0] ** -3.0   # the free end jerks scale with their pieces, as under one factor
        en[2] *= f[-1] ** -3.0
    if best is not None:
        loc, lpk = _fit_limits(_trajectory(traj.waypoints, *best), limits)   # (its coefficients kept)
        if loc.total_time < glob_total:
            bound, dev = corridor_check(loc, sets, corridor, vmax=speed_bound(lpk))
            if bound <= 0.0:
                return loc, lpk, bound, dev
    glob, pk = _fit_limits(traj, limits)
    bound, dev = corridor_check(glob, sets, corridor, vmax=speed_bound(pk))
    return glob, pk, bound, dev


def _fit_limits(traj: Trajectory, limits: LegLimits) -> tuple[Trajectory, dict]:
    """Time-scale so that the binding limit is active; returns the result and its exact peaks.
    Exact when starting at rest (peaks scale as eta^-k); a moving start: fixed-point iterations
    that keep the start state, ending on the feasible side."""
    peaks = limit_peaks(traj)
    eta = time_factor(peaks, limits)
    if not traj.start[:2].any():
        if eta <= 0:
            return traj, peaks
        return _time_scaled(traj, eta), {k: v * eta ** -LIMIT_ORDER[k] for k, v in peaks.items()}

    def at(total):  # the start's v, a are the vehicle's: kept; the free end jerks scale with time
        st, en = traj.start.copy(), traj.end.copy()
        st[2] *= total ** -3.0
        en[2] *= total ** -3.0
        out = _trajectory(traj.waypoints, traj.durations * total, st, en)
        pk = limit_peaks(out)
        return out, pk, time_factor(pk, limits)

    # log eta against log total is nearly a line (slope -1 exactly at rest): a secant on it,
    # kept inside the bracket of the infeasible (eta > 1) and feasible totals seen so far
    # (each step costs one solve and one exact peak search; a fixed-point iteration took 20-40)
    if FIT_BAND[0] < eta <= FIT_BAND[1]:
        return traj, peaks
    x, y, slope = 0.0, math.log(max(eta, 1e-9)), -1.0
    lo, hi = (x if eta > FIT_BAND[1] else -math.inf), (x if eta <= FIT_BAND[1] else math.inf)
    best = (traj, peaks) if eta <= FIT_BAND[1] else None
    out = traj
    for _ in range(FIT_STEPS):
        nx = min(x + (FIT_TARGET - y) / slope, FIT_MAX_LOG)
        if not lo < nx < hi:      # the line left the bracket: halve it (or step out of its open side)
            nx = 0.5 * (lo + hi) if math.isfinite(lo + hi) else (lo + 0.5 if math.isfinite(lo) else hi - 0.5)
            nx = min(nx, FIT_MAX_LOG)
        out, peaks, eta = at(math.exp(nx))
        ny = math.log(max(eta, 1e-9))
        if abs(nx - x) > 1e-12 and (ny - y) / (nx - x) < -1e-3:
            slope = (ny - y) / (nx - x)
        x, y = nx, ny
        if eta > FIT_BAND[1]:
            lo = max(lo, x)
            if x >= FIT_MAX_LOG - 1e-12:
                break              # stretching cannot undo what the start state itself forces
        else:
            hi = min(hi, x)
            if best is None or out.total_time < best[0].total_time:
                best = (out, peaks)
            if eta > FIT_BAND[0]:
                return out, peaks
    return best if best is not None else (out, peaks)   # the caller checks the peaks


FIT_BAND = (0.995, 1.0)         # the time factor a fit from a moving start ends in
FIT_TARGET = math.log(sum(FIT_BAND) / 2)   # the secant aims at the middle of that band
FIT_MAX_LOG = math.log(4.0)     # the most a moving start's fit stretches its sub-leg
FIT_STEPS = 40


def _brake(p0, start, limits: LegLimits):
    """(brake, its exact peaks): planner.brake from the moving start, the shortest T in a 1.25x
    ladder that keeps the limits (the hand-over fallback's first piece)."""
    traj = brake_to_rest(p0, start[0], start[1], lambda t: time_factor(limit_peaks(t), limits), limits.a_horizontal)
    return traj, limit_peaks(traj)


def _stop_everywhere(sl: _SubLeg, limits: LegLimits):
    """Fallback: rest at every drawn waypoint, pieces on the drawn lines (zero corridor deviation;
    a min-snap rest-to-rest polynomial through collinear points stays on their line). A moving
    start first brakes straight ahead and comes back to the start point, both inside the start
    sphere (widened to contain the braking). Returns (trajectory, peaks, drawn segment per piece)."""
    trajs, peaks, segs = [], [], []
    W = sl.W
    if sl.start[:2].any():
        b, pk = _brake(W[0], sl.start, limits)
        trajs.append(b)
        peaks.append(pk)
        W = np.vstack([b.waypoints[-1:], W])
        segs.append(0)
    for s in range(len(W) - 1):
        w = W[s:s + 2]
        v, a, j = line_limits(np.diff(w, axis=0), limits)
        T = scurve_time(np.linalg.norm(w[1] - w[0]), v, a, j)
        t, pk = _fit_limits(_trajectory(w, np.atleast_1d(T), np.zeros((3, 3))), limits)
        trajs.append(t)
        peaks.append(pk)
        segs.append(max(0, s - (len(W) - len(sl.W))))
    return _concat(trajs), {k: max(p[k] for p in peaks) for k in LIMIT_NAMES}, np.array(segs)


def _concat(trajs) -> Trajectory:
    Q = np.concatenate([trajs[0].waypoints] + [t.waypoints[1:] for t in trajs[1:]])
    T = np.concatenate([t.durations for t in trajs])
    a = np.concatenate([t.coefficients for t in trajs])
    return Trajectory(Q, T, a, trajs[0].start, trajs[-1].end, float(sum(t.cost for t in trajs)))


def _plan_subleg(W, r, start, limits, given, corridor, rho, K, max_iter, tol, conv_tol, k, repairs):
    """Optimise one sub-leg from its start (given or hand-made), verify it exactly and repair:
    (sub-leg, trajectory, peaks, corridor bound, deviation, accepted, iterations, evaluations)."""
    try:
        sl = _split(W, r, start, limits, given)
    except ArithmeticError:  # a given start so far off that its stretched pieces make the solve singular
        return None, None, None, np.inf, np.inf, False, 0, 0
    sets = _piece_sets(sl)
    x, margin, w_cor, w_kin, ok, nit, nev = None, MARGIN, W_COR, W_KIN, False, 0, 0
    if sl.xi0 is not None:
        m, nw = len(sl.T0), len(sl.wp_idx)
        x = np.zeros(m + 3 * (nw + len(sl.in_idx)) + 6)
        x[m:m + 3 * nw] = sl.xi0.ravel()
        if sl.Qs is not None:  # the unpacking measures intermediate points from the drawn lines
            x[m + 3 * nw:-6] = ((sl.Qs[sl.in_idx] - sl.Q0[sl.in_idx]) / corridor).ravel()
            x[-6:] = _end_jerks(sl, limits)
    for attempt in range(3):
        # a moving start cannot be repaired by one time factor (the start state is fixed):
        # there the optimiser works to limits 5 % (then 10 %, 15 %) inside the real ones
        lim_opt = limits.scaled(1.0 - 0.05 * (attempt + 1)) if start[:2].any() else limits
        x, traj, it, ev = _optimise(sl, lim_opt, corridor, rho, w_kin, w_cor, K, margin, x, max_iter, tol, conv_tol)
        nit, nev = nit + it, nev + ev
        traj, peaks, bound, dev = _fit_and_check(traj, limits, sets, corridor)
        feasible = time_factor(peaks, limits) <= 1.0 + 1e-9
        if bound <= 0.0 and feasible:
            return sl, traj, peaks, bound, dev, True, nit, nev
        if not feasible:  # only a moving start can leave the limits after time scaling
            repairs.append(f"sub-leg {k}: limits exceeded near the moving start; re-solved with 10x penalties")
            w_kin *= 10
        elif max_iter == 0:  # no iterations to move the points: bring them halfway back to the drawn lines
            repairs.append(f"sub-leg {k}: corridor exceeded by {bound:.3f} m; start points moved halfway to the lines")
            x = x.copy()
            x[len(sl.T0):-6] *= 0.5
        else:
            repairs.append(f"sub-leg {k}: corridor exceeded by {bound:.3f} m; re-solved with a 10x corridor weight")
        margin, w_cor = min(0.3, margin + 0.1), w_cor * 10
    return sl, traj, peaks, bound, dev, False, nit, nev


def plan_leg(waypoints, *, limits: LegLimits | None = None, corridor: float = 2.0, acceptance=2.0, stops=None,
             start_velocity=None, start_acceleration=None, rho: float = 1000.0, max_iter: int = 100,
             tol: float = 1e-9, samples_per_piece: int = 6, segment_times=None, start=None,
             conv_tol: float | None = None) -> PlannedTrajectory:
    """Time-optimal trajectory through `waypoints` (N, 3) NED, ending at rest at the last one.

    limits: planner.LegLimits (PX4 mission defaults). corridor: every point within this many
    metres of the drawn polyline, except inside acceptance spheres. acceptance: radius per
    waypoint (N,) or one number; the trajectory passes every waypoint within it (the start and
    the end exactly). stops: (N,) bools, a hold: passed exactly, at rest. start_velocity /
    start_acceleration: a moving start (re-plan hand-over); the start sphere is widened to the
    braking distance so that the vehicle may turn. rho: weight of time against snap (J + rho T).
    max_iter: the hard cap on L-BFGS iterations per sub-leg (0: the start itself, verified and
    repaired); conv_tol: stop once the objective fell by less than this share over the last
    CONV_WINDOW iterations (0: run to the cap or to the optimiser's own tol; None: CONV_TOL from
    the hand-made start, CONV_TOL_GIVEN from a given or provided one). samples_per_piece: K,
    the penalty quadrature's intervals per piece.
    start: the initial point. None: the hand-made one (planner.warmstart's corner-speed profile);
    a planner.LegStart (segment times, corner cuts), used as given; or the name of an installed
    start provider (planner.warmstart.start_provider, e.g. "learned": the models package's
    network), which falls back to the hand-made start when it is missing or fails (the report's
    `start` says so). segment_times: (N-1,) seconds per drawn segment, a times-only LegStart.
    Returns a Trajectory with `.report` (planner.PlanReport): total time, stop-and-go time,
    corridor deviation and certified bound, exact peaks against the limits, iterations, solve ms
    (the start provider's time included), the start used, repairs made.
    """
    with memo_scope():   # the start provider's features and the split share the leg's figures
        return _plan_leg(waypoints, limits, corridor, acceptance, stops, start_velocity, start_acceleration, rho,
                         max_iter, tol, samples_per_piece, segment_times, start, conv_tol)


def _plan_leg(waypoints, limits, corridor, acceptance, stops, start_velocity, start_acceleration, rho, max_iter, tol,
              samples_per_piece, segment_times, start, conv_tol):
    t_start = time.perf_counter()
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 0):
        raise ValueError(f"max_iter={max_iter!r} must be a non-negative integer number of L-BFGS iterations (e.g. 100).")
    if conv_tol is not None and not (np.isfinite(conv_tol) and conv_tol >= 0):
        raise ValueError(f"conv_tol={conv_tol!r} must be a small non-negative share (e.g. 1e-4; 0 disables the stop).")
    if not (isinstance(samples_per_piece, (int, np.integer)) and samples_per_piece >= 2):
        raise ValueError(f"samples_per_piece={samples_per_piece!r} must be an integer >= 2 (e.g. 6).")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol={tol!r} must be a small positive number (e.g. 1e-9).")
    limits = LegLimits() if limits is None else limits
    if not isinstance(limits, LegLimits):
        raise ValueError(f"limits is a {type(limits).__name__}; pass a planner.LegLimits(v_horizontal=..., ...).")
    w = as_waypoints3(waypoints)
    n = len(w)
    if not (np.isfinite(corridor) and corridor > 0):
        raise ValueError(f"corridor={corridor!r} must be a positive number of metres (e.g. 2.0).")
    if not (np.isfinite(rho) and rho > 0):
        raise ValueError(f"rho={rho!r} must be a positive weight of flight time against snap (e.g. 1000).")
    r = per_point(acceptance, n, "acceptance", 2.0, allow_zero=True)
    st = np.zeros(n, bool) if stops is None else np.asarray(stops, dtype=bool).reshape(-1)
    if st.shape != (n,):
        raise ValueError(f"stops has {st.size} entries for {n} waypoints; pass one bool per waypoint.")
    v0, a0 = vector3(start_velocity, "start_velocity"), vector3(start_acceleration, "start_acceleration")
    for name, val, lim in (("horizontal speed", np.hypot(*v0[:2]), limits.v_horizontal),
                           ("climb speed", -v0[2], limits.v_up), ("descent speed", v0[2], limits.v_down),
                           ("horizontal acceleration", np.hypot(*a0[:2]), limits.a_horizontal),
                           ("upward acceleration", -a0[2], limits.a_up), ("downward acceleration", a0[2], limits.a_down)):
        if val > lim * 1.0001:
            raise ValueError(f"the start state's {name} {val:.3g} exceeds its limit {lim:g}; "
                             "start the plan from a state within the limits (or raise the limit).")
    if segment_times is not None and start is not None:
        raise ValueError("pass either start= or segment_times= (a times-only start), not both.")
    given, start_name = None, "hand-made"
    if segment_times is not None:
        given, start_name = warmstart.LegStart(segment_times, source="segment times").check(n), "segment times"
    elif isinstance(start, warmstart.LegStart):
        given, start_name = start.check(n), start.source
    elif isinstance(start, str):
        provider = start
        if not (st[1:-1].any()):
            given, start_name = _provided_start(start, w, limits, corridor, r, n)
        else:  # holds: every rest-to-rest sub-leg is a leg of its own to the provider (all its pieces)
            parts = [0] + [i for i in range(1, n - 1) if st[i]] + [n - 1]
            given = [_provided_start(provider, w[i0:i1 + 1], limits, corridor, r[i0:i1 + 1], i1 - i0 + 1)
                     for i0, i1 in zip(parts[:-1], parts[1:])]
            names = sorted({nm for _, nm in given})
            start_name = names[0] if len(names) == 1 else "; ".join(names)
    elif start is not None:
        raise ValueError(f"start is a {type(start).__name__}; pass a planner.LegStart, a start provider's name "
                         "(e.g. 'learned') or None for the hand-made start.")
    r = r.copy()
    if v0.any() or a0.any():
        # room to brake and turn: the start sphere contains the straight-ahead braking manoeuvre
        # (the fallback flies it), with a margin
        start = np.zeros((3, 3))
        start[0], start[1] = v0, a0
        try:
            b, _ = _brake(w[0], start, limits)
            reach = np.linalg.norm(b(np.linspace(0.0, b.total_time, 200)) - w[0], axis=1).max()
            r[0] = max(r[0], reach + 0.25 + b.max_speed * b.total_time / 400.0)
        except ValueError:
            # no zero-jerk brake keeps the limits (cruising at the speed limit, still accelerating:
            # ArduPilot SITL at 1 m/s^3); the S-curve's stopping distance, with a margin, sizes the room
            u = float(np.linalg.norm(v0)) + float(np.linalg.norm(a0)) ** 2 / (2.0 * limits.jerk)
            _, d = _accel_phase(u, limits.a_horizontal, limits.jerk)
            r[0] = max(r[0], 1.2 * float(d) + 0.25)
    cuts = [0] + [i for i in range(1, n - 1) if st[i]] + [n - 1]
    trajs, segs, checks, nit, nev, repairs = [], [], [], 0, 0, []
    for k, (i0, i1) in enumerate(zip(cuts[:-1], cuts[1:])):
        start = np.zeros((3, 3))
        if k == 0:
            start[0], start[1] = v0, a0
        if isinstance(given, list):   # a provider's start per sub-leg (holds)
            sub = None if given[k][0] is None else given[k][0].part(0, i1 - i0, not start.any())
        else:
            sub = None if given is None else given.part(i0, i1, len(cuts) == 2 and not start.any())
        # from a moving start a given start is planned beside the hand-made one and the faster flies:
        # the learned model knows only rest starts, and from 8.9 m/s at ArduCopter's 1 m/s^3 it
        # braked to rest and ran back along the line (SITL; 46 s where the hand-made start took 35)
        both = sub is not None and bool(start[:2].any())
        best = None
        for src in ((sub, None) if sub is not None else (None,)):
            # a given start that the verification cannot accept is planned again from the hand-made one
            ct = conv_tol if conv_tol is not None else (CONV_TOL if src is None else CONV_TOL_GIVEN)
            out = _plan_subleg(w[i0:i1 + 1], r[i0:i1 + 1], start, limits, src, corridor, rho, samples_per_piece,
                               max_iter, tol, ct, k, repairs)
            nit, nev = nit + out[6], nev + out[7]
            if out[5] and (best is None or out[1].total_time < best[1].total_time):
                best, best_src = out, src
            if out[5] and not both:
                break
            if src is not None and not out[5]:
                repairs.append(f"sub-leg {k}: the {start_name} start was not accepted; planned again from the "
                               "hand-made start")
        sl, traj, peaks, bound, dev, ok, it, ev = best if best is not None else out
        if both and best is not None and best_src is None:
            start_name = f"hand-made (faster than the {start_name} one from the moving start)"
        seg = sl.piece_seg
        if not ok:
            repairs.append(f"sub-leg {k}: flown stopping at every waypoint on the drawn lines")
            traj, peaks, seg = _stop_everywhere(sl, limits)
            sl.piece_seg = seg
            bound, dev = corridor_check(traj, _piece_sets(sl), corridor, vmax=speed_bound(peaks))
        segs.append(i0 + seg)
        trajs.append(traj)
        checks.append((bound, dev, peaks))
    full = _concat(trajs)
    out = PlannedTrajectory(full.waypoints, full.durations, full.coefficients, full.start, full.end, full.cost)
    # the whole plan's figures: the sub-legs' verified ones (the plan is their concatenation)
    peaks = {key: max(c[2][key] for c in checks) for key in LIMIT_NAMES}
    out.report = PlanReport(out.total_time, stop_and_go_time(w, limits), corridor, max(c[1] for c in checks),
                            max(c[0] for c in checks), peaks, limits, nit, nev,
                            (time.perf_counter() - t_start) * 1e3, len(trajs), len(out.durations), repairs,
                            np.concatenate(segs), start_name)
    return out


def _provided_start(name, w, limits, corridor, r, n):
    """(LegStart or None, the report's start line) from the provider `name`; any failure falls
    back to the hand-made start, with the reason. One straight line is not asked: its hand-made
    start is the S-curve's own shares, the optimum's shape (on the 2-point mission of
    bench/missions.py a learned start stopped 1.03x stop-and-go, the S-curve's 1.02x)."""
    if n == 2:
        return None, "hand-made (one straight line)"
    try:
        ls = warmstart.start_provider(name)(w, limits, corridor, r)
        return ls.check(n), getattr(ls, "source", name) or name
    except Exception as exc:  # a missing or broken model must not stop a plan: the hand-made start flies
        why = str(exc).split("\n")[0].rstrip(".")
        return None, f"hand-made ({name} start unavailable: {why})"

