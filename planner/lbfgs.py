"""A limited-memory BFGS minimiser with simple bounds, small enough to cost nothing per iteration.

planner.timeopt's objective is one compiled call (0.2 ms for 120 pieces); scipy's L-BFGS-B
wraps each iteration in some 0.3 ms of Python (its bounds conversion alone is a Python loop
over every variable), more than the objective itself on short legs. This is the textbook
method (Nocedal & Wright, Numerical Optimization, algorithms 7.4 / 7.5) with

- the two-loop recursion over the last `memory` pairs (s, y); with numba the whole direction
  (projection, recursion, slope) and the pair update are one compiled call each;
- a diagonal initial matrix H0 with one scale per variable block (blocks: the caller's groups,
  e.g. log-times, sphere coordinates, corridor offsets, end jerks): gamma_b = s_b.y_b / y_b.y_b,
  the usual scalar scaling taken per block, so that badly scaled groups of variables do not
  share one step length;
- bounds by projection: a variable at a bound whose gradient points outward is held there
  (its direction component zeroed), a step is projected onto the box;
- a backtracking Armijo line search from the unit step (the first, steepest-descent step moves
  its largest component FIRST_STEP), extended while the step is accepted and
  the slope along it is still strongly negative (the curvature half of the Wolfe conditions);
  a pair with s.y <= 0 is not stored.
Stops: max_iter, a relative decrease below ftol in one iteration (scipy's rule), the projected
gradient's largest component below gtol, or the callback returning True (after an iteration).
"""
from __future__ import annotations

import numpy as np

try:
    import numba as _nb
except ImportError:  # pragma: no cover - numba is a dependency; the loop below runs in Python then
    _nb = None


def _two_loop_py(q, S, Y, rs, order, h0, out):
    """out = H q: the L-BFGS two-loop recursion over pairs order[0] (newest) .. order[-1]."""
    k = order.shape[0]
    alpha = np.empty(k)
    n = q.shape[0]
    for i in range(n):
        out[i] = q[i]
    for t in range(k):
        j = order[t]
        a = 0.0
        for i in range(n):
            a += S[j, i] * out[i]
        a *= rs[j]
        alpha[t] = a
        for i in range(n):
            out[i] -= a * Y[j, i]
    for i in range(n):
        out[i] *= h0[i]
    for t in range(k - 1, -1, -1):
        j = order[t]
        b = 0.0
        for i in range(n):
            b += Y[j, i] * out[i]
        b = alpha[t] - b * rs[j]
        for i in range(n):
            out[i] += b * S[j, i]


_two_loop = _nb.njit(cache=True, nogil=True)(_two_loop_py) if _nb is not None else None


def _direction_py(x, g, lo, hi, S, Y, rs, order, h0, first_step, d):
    """The search direction d (filled) and its slope g.d: the projected gradient (a variable at
    a bound whose gradient points outward is held), H times it by the two-loop recursion over
    the pairs in `order` (none: along -g, its largest component first_step), held components
    zeroed. Returns (largest projected-gradient component, slope); the loop's numpy steps in one
    compiled call (some 20 small array operations per iteration otherwise)."""
    n = x.shape[0]
    pg = np.empty(n)
    gmax = 0.0
    for i in range(n):
        held = (x[i] <= lo[i] and g[i] > 0.0) or (x[i] >= hi[i] and g[i] < 0.0)
        pg[i] = 0.0 if held else g[i]
        if abs(pg[i]) > gmax:
            gmax = abs(pg[i])
    if not gmax > 0.0:
        for i in range(n):
            d[i] = 0.0
        return gmax, 0.0
    if order.shape[0]:
        _two_loop(pg, S, Y, rs, order, h0, d)
        for i in range(n):
            d[i] = 0.0 if pg[i] == 0.0 and g[i] != 0.0 else -d[i]
    else:
        for i in range(n):
            d[i] = -pg[i] * (first_step / gmax)
    slope = 0.0
    for i in range(n):
        slope += g[i] * d[i]
    return gmax, slope


def _store_py(x, xn, g, gn, S, Y, rs, slot, h0, starts):
    """Store the pair s = xn - x, y = gn - g in row `slot` if s.y > 1e-10 y.y (then the per-block
    H0 scales: s_b.y_b / y_b.y_b, the whole pair's where a block's is not positive); returns
    whether it was stored."""
    n = x.shape[0]
    sy = 0.0
    yy = 0.0
    for i in range(n):
        si = xn[i] - x[i]
        yi = gn[i] - g[i]
        sy += si * yi
        yy += yi * yi
    if not sy > 1e-10 * yy:   # not stored: the slot may still hold the oldest pair in use
        return False
    for i in range(n):
        S[slot, i] = xn[i] - x[i]
        Y[slot, i] = gn[i] - g[i]
    rs[slot] = 1.0 / sy
    gamma = sy / yy
    for b in range(starts.shape[0] - 1):
        sb = 0.0
        yb = 0.0
        for i in range(starts[b], starts[b + 1]):
            sb += S[slot, i] * Y[slot, i]
            yb += Y[slot, i] * Y[slot, i]
        h = sb / yb if sb > 0.0 and yb > 0.0 else gamma
        for i in range(starts[b], starts[b + 1]):
            h0[i] = h
    return True


_direction = _nb.njit(cache=True, nogil=True)(_direction_py) if _nb is not None else None
_store = _nb.njit(cache=True, nogil=True)(_store_py) if _nb is not None else None


def _apply(q, S, Y, rs, order, h0):
    out = np.empty_like(q)
    if _two_loop is not None:
        _two_loop(q, S, Y, rs, order, h0, out)
    else:  # pragma: no cover - numpy version of the same recursion
        alpha = np.empty(len(order))
        out[:] = q
        for t, j in enumerate(order):
            alpha[t] = rs[j] * (S[j] @ out)
            out -= alpha[t] * Y[j]
        out *= h0
        for t in range(len(order) - 1, -1, -1):
            j = order[t]
            out += (alpha[t] - rs[j] * (Y[j] @ out)) * S[j]
    return out


C1, C2 = 1e-4, 0.9       # Armijo and curvature constants (Nocedal & Wright's defaults for quasi-Newton)
MAX_BACKTRACK = 30
MAX_EXTEND = 4
# the first step along -g moves its largest component this far (then the unit quasi-Newton step):
# on the planner's variables (log-times, sphere and corridor coordinates) 0.05 saves ~20 % of the
# evaluations against a step of |g| (min(1, |g|_inf) as largest component), which needs extending
FIRST_STEP = 0.05


def minimize(fun, x0, lo=None, hi=None, *, max_iter=100, memory=20, ftol=1e-9, gtol=1e-9, blocks=None,
             callback=None):
    """Minimise fun(x) -> (f, grad) from x0 within lo <= x <= hi (arrays or None).

    blocks: an int array (n,) labelling each variable's block for the per-block H0 scale (None:
    one block, the classical scalar scaling). callback(f) after each iteration; True stops.
    Returns (x, f, iterations, evaluations)."""
    x = np.array(x0, dtype=float)
    n = x.size
    lo = np.full(n, -np.inf) if lo is None else np.asarray(lo, float)
    hi = np.full(n, np.inf) if hi is None else np.asarray(hi, float)
    np.clip(x, lo, hi, out=x)
    blocks = np.zeros(n, np.int64) if blocks is None else np.asarray(blocks, np.int64)
    sels = [np.flatnonzero(blocks == b) for b in np.unique(blocks)]
    # contiguous blocks (the usual layout) as slices: no gather per iteration
    sels = [slice(int(i[0]), int(i[-1]) + 1) if i[-1] - i[0] + 1 == len(i) else i for i in sels]
    bounded = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
    S, Y, rs = np.zeros((memory, n)), np.zeros((memory, n)), np.zeros(memory)
    count, newest = 0, -1
    h0 = np.ones(n)
    # compiled bookkeeping (numba installed, contiguous blocks): direction and pair update in one call each
    fast = _direction is not None and all(isinstance(sel, slice) for sel in sels)
    if fast:
        starts = np.array(sorted([sel.start for sel in sels]) + [n], np.int64)
        d = np.empty(n)
        no_pairs = np.empty(0, np.int64)
    f, g = fun(x)
    nfev = 1
    it = 0
    while it < max_iter:
        if fast:
            if not np.isfinite(f):
                break
            order = (newest - np.arange(count)) % memory if count else no_pairs
            gmax, slope = _direction(x, g, lo, hi, S, Y, rs, order, h0, FIRST_STEP, d)
            if gmax <= gtol:
                break
            if not slope < 0.0:  # not a descent direction (a stale pair): forget the memory
                count = 0
                gmax, slope = _direction(x, g, lo, hi, S, Y, rs, no_pairs, h0, FIRST_STEP, d)
        else:
            if bounded:
                held = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
                pg = np.where(held, 0.0, g)
            else:
                held, pg = None, g
            if not np.isfinite(f) or np.abs(pg).max() <= gtol:
                break
            if count:
                order = (newest - np.arange(count)) % memory
                d = -_apply(pg, S, Y, rs, order, h0)
            else:  # first step (or after a reset): along -g, its largest component FIRST_STEP
                d = -pg * (FIRST_STEP / float(np.abs(pg).max()))
            if held is not None:
                d[held] = 0.0
            slope = float(g @ d)
            if not slope < 0.0:  # not a descent direction (a stale pair): forget the memory
                count = 0
                d = -pg * (FIRST_STEP / float(np.abs(pg).max()))
                slope = float(g @ d)
        # backtracking Armijo from the unit step; extended while the slope stays steep
        step, accepted = 1.0, None
        for _ in range(MAX_BACKTRACK):
            xt = x + step * d
            if bounded:
                np.clip(xt, lo, hi, out=xt)
            ft, gt = fun(xt)
            nfev += 1
            if np.isfinite(ft) and ft <= f + C1 * float(g @ (xt - x)):
                accepted = (xt, ft, gt)
                break
            step *= 0.5 if not np.isfinite(ft) else max(0.1, min(0.5, _quad_step(f, slope, ft, step) / step))
        if accepted is None:
            break  # no decrease along the direction: converged to rounding (or a kink)
        for _ in range(MAX_EXTEND if step == 1.0 else 0):
            if float(accepted[2] @ d) >= C2 * slope:
                break
            xt = x + 2.0 * step * d
            if bounded:
                np.clip(xt, lo, hi, out=xt)
            ft, gt = fun(xt)
            nfev += 1
            if not (np.isfinite(ft) and ft < accepted[1]):
                break
            step *= 2.0
            accepted = (xt, ft, gt)
        xn, fn, gn = accepted
        if fast:
            if _store(x, xn, g, gn, S, Y, rs, (newest + 1) % memory, h0, starts):
                newest = (newest + 1) % memory
                count = min(count + 1, memory)
            s = sy = None
        else:
            s, y = xn - x, gn - g
            sy = float(s @ y)
        if sy is not None and sy > 1e-10 * float(y @ y):
            newest = (newest + 1) % memory
            S[newest], Y[newest], rs[newest] = s, y, 1.0 / sy
            count = min(count + 1, memory)
            gamma = sy / float(y @ y)
            for sel in sels:  # the per-block scale of H0
                yb = y[sel]
                yy = float(yb @ yb)
                sb = float(s[sel] @ yb)
                h0[sel] = sb / yy if sb > 0 and yy > 0 else gamma
        it += 1
        done = (f - fn) <= ftol * max(abs(f), abs(fn), 1.0)
        x, f, g = xn, fn, gn
        if done or (callback is not None and callback(f)):
            break
    return x, f, it, nfev


def _quad_step(f0, slope, ft, step):
    """Minimiser of the quadratic through f(0), f'(0) and f(step) (the backtracking's next step)."""
    den = 2.0 * (ft - f0 - slope * step)
    return -slope * step * step / den if den > 0 else 0.5 * step
