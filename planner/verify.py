"""Checks of a planned trajectory that hold at every instant, not only at the optimiser's samples.

Limits are exact: peaks of the polynomials from the roots of their derivatives
(Trajectory.peak_norm for the horizontal norm and jerk, Trajectory.axis_extremes for signed
vertical speed and acceleration).

The corridor is certified with a Lipschitz bound. The allowed set is the union of the capsules
of radius c around the drawn segments near a piece and the acceptance spheres at their ends;
g(p) = min(capsule distance - c, sphere distance - r) is 1-Lipschitz in p, so along the path
g(t) is Lipschitz with constant max|v|. Sampling every h seconds,
    max_t g(t) <= max_samples g + max|v| h / 2,
and the plan is certified when that bound is <= 0.
"""
from __future__ import annotations

from functools import lru_cache

import math

import numpy as np
from scipy.interpolate import PPoly

from .trajectory import Trajectory

_NBVERIFY = []  # [planner._nbverify or None]: the sampling pass compiled when numba is installed


def _compiled_pass():
    if not _NBVERIFY:
        try:
            from . import _nbverify
        except ImportError:  # pragma: no cover - depends on the environment
            _nbverify = None
        _NBVERIFY.append(_nbverify)
    return _NBVERIFY[0]

LIMIT_NAMES = ("v_horizontal", "v_up", "v_down", "a_horizontal", "a_up", "a_down", "jerk")
LIMIT_ORDER = dict(v_horizontal=1, v_up=1, v_down=1, a_horizontal=2, a_up=2, a_down=2, jerk=3)


def limit_peaks(traj: Trajectory, *, prune: bool = True) -> dict[str, float]:
    """Exact peaks: horizontal speed/accel norm, climb/descent speed, upward/downward accel (NED), jerk norm.

    prune: bound first, roots only where needed. Per piece, the polynomial's Bernstein
    coefficients on each half of the piece bound it there (convex hull property), and samples give a value it
    reaches; only the pieces whose bound exceeds the best sampled value of all pieces (the others
    cannot hold the peak) are solved: by branch and bound on the Bernstein coefficients to 1e-13
    of the peak when numba is installed (planner._nbverify), else by the roots of the derivative,
    so the result is the same maximum (prune=False: roots on every piece, Trajectory.peak_norm /
    axis_extremes)."""
    if not prune:
        vz_lo, vz_hi = traj.axis_extremes(1, 2)
        az_lo, az_hi = traj.axis_extremes(2, 2)
        return dict(v_horizontal=traj.peak_norm(1, (0, 1)), v_up=max(0.0, -vz_lo), v_down=max(0.0, vz_hi),
                    a_horizontal=traj.peak_norm(2, (0, 1)), a_up=max(0.0, -az_lo), a_down=max(0.0, az_hi),
                    jerk=traj.peak_norm(3))
    a, T = traj.coefficients, traj.durations
    nbv = _compiled_pass()
    if nbv is not None:   # the same bounds and branch and bound in one compiled call (~10x fewer overheads)
        out = np.empty(len(LIMIT_NAMES))
        nbv._limit_peaks(np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(T, dtype=float),
                         *_peak_matrices(), PEAK_REL, 60, out)
        return dict(zip(LIMIT_NAMES, map(float, out)))
    v, acc = _derivative(a, T, 1), _derivative(a, T, 2)
    vz, az = v[:, :, 2], acc[:, :, 2]
    return dict(v_horizontal=_peak_norm(v[:, :, :2]), v_up=max(0.0, _peak(-vz)),
                v_down=max(0.0, _peak(vz)), a_horizontal=_peak_norm(acc[:, :, :2]),
                a_up=max(0.0, _peak(-az)), a_down=max(0.0, _peak(az)), jerk=_peak_norm(_derivative(a, T, 3)))


_FALL = [np.array([np.prod(np.arange(j + 1, j + k + 1)) for j in range(8 - k)], float) for k in range(4)]


def _derivative(a, T, k):
    """k-th time derivative of each piece as ascending coefficients in s (m, 8 - k, D)."""
    return a[:, k:, :] * _FALL[k][None, :, None] * (T ** -float(k))[:, None, None]


@lru_cache(maxsize=32)
def _bernstein(n):
    """(n+1, n+1): monomial coefficients (ascending, on [0, 1]) -> Bernstein coefficients."""
    from math import comb
    return np.array([[comb(i, j) / comb(n, j) if j <= i else 0.0 for j in range(n + 1)] for i in range(n + 1)])


@lru_cache(maxsize=32)
def _bernstein_halves(n):
    """(n+1, 2 (n+1)): monomial coefficients on [0, 1] -> Bernstein coefficients on [0, 1/2] and
    [1/2, 1] (s = (k + u) / 2): a much tighter bound where a piece stays near its peak (cruise)."""
    from math import comb
    out = []
    for k in (0.0, 0.5):
        M = np.array([[comb(i, j) * k ** (i - j) * 0.5 ** j if j <= i else 0.0 for j in range(n + 1)]
                      for i in range(n + 1)])
        out.append(M @ _bernstein(n).T)
    return np.concatenate(out, axis=1)


_S_GRID = np.linspace(0.0, 1.0, 9)


@lru_cache(maxsize=32)
def _grid_powers(n):
    """(n+1, 9): the powers 0..n of the sample grid _S_GRID (values of c at the samples: c @ this)."""
    return np.ascontiguousarray((_S_GRID[:, None] ** np.arange(n + 1)[None, :]).T)
@lru_cache(maxsize=1)
def _peak_matrices():
    """(Bernstein halves, grid powers, Bernstein^T) per degree 12, 6, 10, 5, 8: the squared
    horizontal speed, vertical speed, squared horizontal acceleration, vertical acceleration and
    squared jerk, as planner._nbverify._limit_peaks takes them."""
    degs = (12, 6, 10, 5, 8)
    return tuple(tuple(np.ascontiguousarray(f(n)) for n in degs)
                 for f in (_bernstein_halves, _grid_powers, lambda n: _bernstein(n).T))


PEAK_REL = 1e-13   # the compiled branch and bound stops within this share of the peak (roots: rounding)


def _peak(c):
    """max over all pieces and s in [0, 1] of the polynomials c (m, n+1) (ascending), exactly."""
    n = c.shape[1] - 1
    ub = (c @ _bernstein_halves(n)).max(1)
    lb = (c @ _grid_powers(n)).max(1)   # includes both ends
    best = float(lb.max())
    cand = np.flatnonzero(ub > best)
    nbv = _compiled_pass()
    if cand.size and nbv is not None:  # branch and bound on the Bernstein coefficients, compiled
        cand = cand[np.argsort(-ub[cand])]
        return float(nbv._max_bernstein(np.ascontiguousarray(c[cand] @ _bernstein(n).T), best, PEAK_REL, 60))
    if cand.size and n >= 2:
        d = c[cand, 1:] * np.arange(1.0, n + 1)                       # the derivatives (ascending)
        lead = np.abs(d[:, -1])
        ok = lead > 1e-9 * np.abs(d).max(1)
        if ok.any():  # roots of the derivatives: eigenvalues of their companion matrices, in one call
            dn = d[ok] / d[ok, -1:]
            comp = np.zeros((dn.shape[0], n - 1, n - 1))
            comp[:, 1:, :-1] = np.eye(n - 2)
            comp[:, :, -1] = -dn[:, :-1]
            ev = np.linalg.eigvals(comp) if n > 2 else -dn[:, :1]
            real = (np.abs(ev.imag) <= 1e-6) & (ev.real >= 0.0) & (ev.real <= 1.0)
            if real.any():
                rows, cols = np.nonzero(real)
                x = ev.real[rows, cols]
                best = max(best, float(np.polynomial.polynomial.polyval(x, c[cand[ok]][rows].T, tensor=False).max()))
        if not ok.all():  # a (near) lower degree derivative: scipy's real-root finder copes with it
            sub = cand[~ok]
            pp = PPoly(np.ascontiguousarray(c[sub, ::-1].T), np.arange(sub.size + 1.0), extrapolate=False)
            r = pp.derivative().roots(discontinuity=False, extrapolate=False)
            r = r[np.isfinite(r)]
            if r.size:
                best = max(best, float(np.nanmax(pp(r))))
    return best


def _peak_norm(c):
    """max |c(s)| (Euclidean norm over the last axis) over all pieces, exactly (via its square)."""
    m, k, D = c.shape
    # the outer products summed over the components (numpy's batched matmul of tiny matrices is slower)
    outer = c[:, :, None, 0] * c[:, None, :, 0]
    for d in range(1, D):
        outer += c[:, :, None, d] * c[:, None, :, d]
    outer = outer.reshape(m, k * k)
    sq = outer @ _anti_diagonals(k)
    return float(np.sqrt(max(0.0, _peak(sq))))


@lru_cache(maxsize=8)
def _anti_diagonals(k):
    """(k*k, 2k-1): sums entry (i, j) of a coefficient outer product into power i + j."""
    M = np.zeros((k * k, 2 * k - 1))
    for i in range(k):
        for j in range(k):
            M[i * k + j, i + j] = 1.0
    return M


def time_factor(peaks: dict[str, float], limits) -> float:
    """The one time factor eta that makes the binding limit exactly active on a rest-to-rest
    path (speed scales 1/eta, acceleration 1/eta^2, jerk 1/eta^3)."""
    return max((peaks[k] / getattr(limits, k)) ** (1.0 / LIMIT_ORDER[k]) for k in LIMIT_NAMES)


def speed_bound(peaks: dict[str, float]) -> float:
    """An upper bound on |v| from the exact horizontal and vertical peaks (a Lipschitz constant)."""
    return float(np.hypot(peaks["v_horizontal"], max(peaks["v_up"], peaks["v_down"])))


def _violations(traj: Trajectory, piece_sets, corridor: float, pieces: np.ndarray, h_m: float, vmax: float):
    """Per sampled point of the given pieces: (piece index, g, capsule distance, sphere margin),
    each piece sampled at both ends and uniformly in between with spacing <= h_m / vmax seconds;
    returns also each piece's Lipschitz slack vmax * spacing / 2."""
    seg_a, seg_b, ball_c, ball_r = piece_sets
    T = traj.durations[pieces]
    n = np.maximum(1, np.ceil(T * vmax / h_m)).astype(int)          # intervals per piece
    idx = np.repeat(pieces, n + 1)
    s = (np.arange(idx.size) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)) / np.repeat(n, n + 1)
    c = traj.coefficients[idx]                                       # (Ns, 8, 3) normalised
    p = c[:, 7]
    for k in range(6, -1, -1):                                       # Horner in s
        p = p * s[:, None] + c[:, k]
    p = p.T                                                          # (3, Ns): component first
    caps = np.full(p.shape[1], np.inf)
    for q in range(seg_a.shape[1]):
        a3, ab = seg_a[idx, q].T, (seg_b[idx, q] - seg_a[idx, q]).T
        ap = p - a3
        t = np.clip((ap * ab).sum(0) / np.maximum((ab * ab).sum(0), 1e-300), 0.0, 1.0)
        dv = ap - t * ab
        caps = np.minimum(caps, np.sqrt((dv * dv).sum(0)))
    balls = np.full(p.shape[1], np.inf)
    for q in range(ball_c.shape[1]):
        bv = p - ball_c[idx, q].T
        balls = np.minimum(balls, np.sqrt((bv * bv).sum(0)) - ball_r[idx, q])
    slack = vmax * (T / n) / 2.0
    return idx, np.minimum(caps - corridor, balls), caps, balls, slack


MAX_SAMPLES = 5e6


def corridor_check(traj: Trajectory, piece_sets, corridor: float, *, vmax: float | None = None,
                   lipschitz_m: float = 0.05, compiled: bool = True):
    """(bound, deviation): bound = certified max over all t of the allowed-set violation g
    (<= 0: inside everywhere); deviation = largest distance from the local drawn segments at
    samples outside every acceptance sphere, plus the Lipschitz slack (metres).

    piece_sets: (seg_a (m, S, 3), seg_b, ball_c (m, B, 3), ball_r (m, B)) per piece. vmax: a
    bound on the speed (default: the exact peak). Two passes: every piece with slack 0.5 m;
    the pieces that this cannot certify with a 0.5 m margin again with slack `lipschitz_m`.
    """
    vmax = traj.max_speed if vmax is None else vmax
    m = len(traj.durations)
    if vmax <= 0:
        return -np.inf, 0.0
    g_max, dev_max = np.full(m, -np.inf), np.zeros(m)
    todo = np.arange(m)
    for h_slack in (max(0.5, lipschitz_m), lipschitz_m):
        gm, dm, sl = np.full(m, -np.inf), np.zeros(m), np.zeros(m)
        nbv = _compiled_pass() if compiled else None
        n_samples = np.maximum(1.0, np.ceil(traj.durations[todo] * vmax / (2.0 * h_slack))).sum() + todo.size
        # a diverged plan (huge speeds or times) is not certifiable: refuse it before sampling it.
        # 5e6 samples at the finest spacing is ~15 h of flight at 10 m/s; past it a check would
        # run for seconds (it ran 2.8 s inside a re-plan in flight)
        if not n_samples < MAX_SAMPLES:
            return math.inf, math.inf
        if nbv is not None:
            gm[todo], dm[todo], sl[todo] = nbv.violations(traj.coefficients, traj.durations, piece_sets,
                                                                corridor, todo, 2.0 * h_slack, vmax)
        else:
            idx, g, caps, balls, slack = _violations(traj, piece_sets, corridor, todo, 2.0 * h_slack, vmax)
            np.maximum.at(gm, idx, g)
            out = balls > 0
            np.maximum.at(dm, idx[out], caps[out])
            sl[todo] = slack
        g_max[todo] = gm[todo] + sl[todo]
        dev_max[todo] = np.where(dm[todo] > 0, dm[todo] + sl[todo], 0.0)
        # certified with room to spare at this resolution: done (deviation 0.5 m above its true value at most)
        todo = todo[(g_max[todo] > -0.5) | (dev_max[todo] > corridor - 0.5)] if h_slack > lipschitz_m else todo[:0]
        if not todo.size:
            break
    return float(g_max.max()), float(dev_max.max())
