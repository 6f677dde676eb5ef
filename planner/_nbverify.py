"""planner.verify.corridor_check's sampling pass as one compiled loop (numba), when installed.

The same samples (each piece at s = j / n, n = max(1, ceil(T vmax / h))), the same Horner
evaluation and the same distances as verify._violations, reduced per piece as the caller does:
no per-sample arrays (a long leg has millions of samples at the fine resolution). Also the exact
peaks (verify.limit_peaks): the same Bernstein bounds and grid values per piece, then the maximum
of the candidate pieces' polynomials by branch and bound on their Bernstein coefficients, where
numpy would solve for the derivatives' roots; all seven limits in one call (the numpy route
cost some 0.1 ms of call overhead per limit on short legs). Importing this module raises
ImportError without numba; verify then keeps its numpy path (tests compare it with the roots).
"""
from __future__ import annotations

import numpy as np
import numba as nb


@nb.njit(cache=True, nogil=True)
def _pass(coef, T, pieces, seg_a, seg_b, ball_c, ball_r, corridor, h_m, vmax, gm, dm, slack):
    S = seg_a.shape[1]
    NB = ball_c.shape[1]
    nmax = 1
    for ii in range(pieces.shape[0]):
        nmax = max(nmax, int(np.ceil(T[pieces[ii]] * vmax / h_m)))
    # a piece's samples stage by stage over arrays (positions, then each segment, then each
    # sphere): loops without branches or carried values, which the compiler vectorises
    px = np.empty(nmax + 1)
    py = np.empty(nmax + 1)
    pz = np.empty(nmax + 1)
    caps2 = np.empty(nmax + 1)
    balls = np.empty(nmax + 1)
    for ii in range(pieces.shape[0]):
        i = pieces[ii]
        n = max(1, int(np.ceil(T[i] * vmax / h_m)))
        for d, out in ((0, px), (1, py), (2, pz)):
            c0, c1, c2, c3 = coef[i, 0, d], coef[i, 1, d], coef[i, 2, d], coef[i, 3, d]
            c4, c5, c6, c7 = coef[i, 4, d], coef[i, 5, d], coef[i, 6, d], coef[i, 7, d]
            for jj in range(n + 1):
                s = jj / n
                out[jj] = ((((((c7 * s + c6) * s + c5) * s + c4) * s + c3) * s + c2) * s + c1) * s + c0
        for jj in range(n + 1):
            caps2[jj] = np.inf
            balls[jj] = np.inf
        for q in range(S):
            ax, ay, az = seg_a[i, q, 0], seg_a[i, q, 1], seg_a[i, q, 2]
            abx, aby, abz = seg_b[i, q, 0] - ax, seg_b[i, q, 1] - ay, seg_b[i, q, 2] - az
            ab2 = max(abx * abx + aby * aby + abz * abz, 1e-300)
            for jj in range(n + 1):
                apx = px[jj] - ax
                apy = py[jj] - ay
                apz = pz[jj] - az
                t = min(max((apx * abx + apy * aby + apz * abz) / ab2, 0.0), 1.0)
                dx = apx - t * abx
                dy = apy - t * aby
                dz = apz - t * abz
                caps2[jj] = min(caps2[jj], dx * dx + dy * dy + dz * dz)
        for q in range(NB):
            cx, cy, cz, r = ball_c[i, q, 0], ball_c[i, q, 1], ball_c[i, q, 2], ball_r[i, q]
            for jj in range(n + 1):
                bx = px[jj] - cx
                by = py[jj] - cy
                bz = pz[jj] - cz
                balls[jj] = min(balls[jj], np.sqrt(bx * bx + by * by + bz * bz) - r)
        g_hi = -np.inf
        d_hi = 0.0
        for jj in range(n + 1):
            caps = np.sqrt(caps2[jj])
            g_hi = max(g_hi, min(caps - corridor, balls[jj]))
            if balls[jj] > 0.0:
                d_hi = max(d_hi, caps)
        gm[ii] = g_hi
        dm[ii] = d_hi
        slack[ii] = vmax * (T[i] / n) / 2.0


def violations(coef, T, piece_sets, corridor, pieces, h_m, vmax):
    """Per given piece: (max sampled g, max capsule distance at samples outside the spheres (0 if
    none), Lipschitz slack), as corridor_check reduces verify._violations' samples."""
    seg_a, seg_b, ball_c, ball_r = (np.ascontiguousarray(x, dtype=float) for x in piece_sets)
    k = len(pieces)
    gm, dm, slack = np.empty(k), np.empty(k), np.empty(k)
    _pass(np.ascontiguousarray(coef, dtype=float), np.ascontiguousarray(T, dtype=float),
          np.ascontiguousarray(pieces, dtype=np.int64), seg_a, seg_b, ball_c, ball_r, float(corridor), float(h_m),
          float(vmax), gm, dm, slack)
    return gm, dm, slack


MAX_VISITS = 4000   # intervals per polynomial before the bound of the rest is taken (never met in the benches)


@nb.njit(cache=True, nogil=True)
def _max_bernstein(Bc, best, rel, max_depth):
    """max over the rows of Bc (k, n+1) (Bernstein coefficients on [0, 1]) of the polynomials, at
    least `best` (a value some polynomial attains): branch and bound by de Casteljau halving.
    An interval whose coefficients (a bound of it, convex hull) cannot beat the best value found by
    more than rel |best| is dropped; values are taken at interval ends (exact). Returns the best
    value found, within rel |best| (and the depth limit) below the true maximum; after MAX_VISITS
    intervals of one polynomial the bound of those left (an upper bound: conservative)."""
    k, n1 = Bc.shape
    n = n1 - 1
    stack = np.empty((max_depth + 2, n1))
    depth = np.empty(max_depth + 2, np.int64)
    tmp = np.empty(n1)
    left = np.empty(n1)
    for row in range(k):
        top = 0
        for i in range(n1):
            stack[0, i] = Bc[row, i]
        depth[0] = 0
        top = 1
        visits = 0
        while top > 0:
            visits += 1
            if visits > MAX_VISITS:  # a flat stretch at the peak: the bound of what is left
                for t in range(top):
                    for i in range(n1):
                        if stack[t, i] > best:
                            best = stack[t, i]
                break
            top -= 1
            b = stack[top]
            d = depth[top]
            ub = b[0]
            for i in range(1, n1):
                if b[i] > ub:
                    ub = b[i]
            if b[0] > best:
                best = b[0]
            if b[n] > best:
                best = b[n]
            if ub <= best + rel * abs(best) or d >= max_depth:
                continue
            for i in range(n1):
                tmp[i] = b[i]
            left[0] = tmp[0]
            right_n = tmp[n]
            for r in range(1, n1):
                for i in range(n1 - r):
                    tmp[i] = 0.5 * (tmp[i] + tmp[i + 1])
                left[r] = tmp[0]
                # the right half's coefficient n - r is tmp[n - r] now
                stack[top, n - r] = tmp[n - r]
            stack[top, n] = right_n
            depth[top] = d + 1
            top += 1
            for i in range(n1):
                stack[top, i] = left[i]
            depth[top] = d + 1
            top += 1
    return best


@nb.njit(cache=True, nogil=True)
def _poly_max(c, BH, G, BF, rel, max_depth):
    """verify._peak compiled: the max over the rows of c (m, n+1) (ascending in s on [0, 1]);
    BH, G, BF: verify._bernstein_halves(n), _grid_powers(n), _bernstein(n).T."""
    m, n1 = c.shape
    ub = np.empty(m)
    best = -np.inf
    for i in range(m):
        u = -np.inf
        for j in range(BH.shape[1]):
            acc = 0.0
            for k in range(n1):
                acc += c[i, k] * BH[k, j]
            u = max(u, acc)
        ub[i] = u
        for j in range(G.shape[1]):
            acc = 0.0
            for k in range(n1):
                acc += c[i, k] * G[k, j]
            best = max(best, acc)
    cand = np.flatnonzero(ub > best)
    if cand.size == 0:
        return best
    cand = cand[np.argsort(-ub[cand])]
    Bc = np.zeros((cand.size, n1))
    for r in range(cand.size):
        i = cand[r]
        for j in range(n1):
            acc = 0.0
            for k in range(n1):
                acc += c[i, k] * BF[k, j]
            Bc[r, j] = acc
    return _max_bernstein(Bc, best, rel, max_depth)


@nb.njit(cache=True, nogil=True)
def _limit_peaks(a, T, BH, G, BF, rel, max_depth, out):
    """verify.limit_peaks in one compiled pass over the normalised coefficients a (m, 8, 3):
    out = the seven peaks in verify.LIMIT_NAMES order. BH, G, BF: tuples of the matrices of
    _poly_max for the degrees 12, 6, 10, 5, 8 (horizontal speed squared, vertical speed,
    horizontal acceleration squared, vertical acceleration, jerk squared)."""
    m = T.shape[0]
    # the k-th derivative's coefficients in s: a[j + k] (j + k)! / j! / T^k
    d = np.zeros((4, m, 8, 3))
    for k in range(1, 4):
        for i in range(m):
            s = T[i] ** -float(k)
            for j in range(8 - k):
                f = 1.0
                for q in range(j + 1, j + k + 1):
                    f *= q
                for c in range(3):
                    d[k, i, j, c] = a[i, j + k, c] * f * s
    # speed, then acceleration: |xy|^2 (degree 12, 10) and z both ways (degree 6, 5)
    for k in range(1, 3):
        slot, mat = 3 * (k - 1), 2 * (k - 1)
        n = 8 - k                                          # coefficients of the derivative
        sqk = np.zeros((m, 2 * n - 1))
        zk = np.empty((m, n))
        for i in range(m):
            for i1 in range(n):
                zk[i, i1] = d[k, i, i1, 2]
                for i2 in range(n):
                    sqk[i, i1 + i2] += d[k, i, i1, 0] * d[k, i, i2, 0] + d[k, i, i1, 1] * d[k, i, i2, 1]
        out[slot] = np.sqrt(max(0.0, _poly_max(sqk, BH[mat], G[mat], BF[mat], rel, max_depth)))
        out[slot + 2] = max(0.0, _poly_max(zk, BH[mat + 1], G[mat + 1], BF[mat + 1], rel, max_depth))
        zk *= -1.0
        out[slot + 1] = max(0.0, _poly_max(zk, BH[mat + 1], G[mat + 1], BF[mat + 1], rel, max_depth))
    # jerk: |j|^2 (degree 8)
    sj = np.zeros((m, 9))
    for i in range(m):
        for i1 in range(5):
            for i2 in range(5):
                sj[i, i1 + i2] += (d[3, i, i1, 0] * d[3, i, i2, 0] + d[3, i, i1, 1] * d[3, i, i2, 1]
                                   + d[3, i, i1, 2] * d[3, i, i2, 2])
    out[6] = np.sqrt(max(0.0, _poly_max(sj, BH[4], G[4], BF[4], rel, max_depth)))
