"""planner.verify.corridor_check's sampling pass as one compiled loop (numba), when installed.

The same samples (each piece at s = j / n, n = max(1, ceil(T vmax / h))), the same Horner
evaluation and the same distances as verify._violations, reduced per piece as the caller does:
no per-sample arrays (a long leg has millions of samples at the fine resolution). Also the exact
peaks' last step (verify._peak): the maximum of the candidate pieces' polynomials by branch and
bound on their Bernstein coefficients, where numpy would solve for the derivatives' roots (some
0.2 ms of call overhead per limit on short legs). Importing this module raises ImportError without
numba; verify then keeps its numpy path (tests compare them).
"""
from __future__ import annotations

import numpy as np
import numba as nb


@nb.njit(cache=True, nogil=True)
def _pass(coef, T, pieces, seg_a, seg_b, ball_c, ball_r, corridor, h_m, vmax, gm, dm, slack):
    S = seg_a.shape[1]
    NB = ball_c.shape[1]
    p = np.empty(3)
    ab = np.empty((S, 3))
    inv = np.empty(S)
    for ii in range(pieces.shape[0]):
        i = pieces[ii]
        n = max(1, int(np.ceil(T[i] * vmax / h_m)))
        g_hi = -np.inf
        d_hi = 0.0
        for q in range(S):   # the piece's segments: their directions and inverse squared lengths, once
            for d in range(3):
                ab[q, d] = seg_b[i, q, d] - seg_a[i, q, d]
            inv[q] = 1.0 / max(ab[q, 0] * ab[q, 0] + ab[q, 1] * ab[q, 1] + ab[q, 2] * ab[q, 2], 1e-300)
        for jj in range(n + 1):
            s = jj / n
            for d in range(3):
                acc = coef[i, 7, d]
                for k in range(6, -1, -1):
                    acc = acc * s + coef[i, k, d]
                p[d] = acc
            caps2 = np.inf   # the nearest segment by squared distance: one square root per sample
            for q in range(S):
                apx = p[0] - seg_a[i, q, 0]
                apy = p[1] - seg_a[i, q, 1]
                apz = p[2] - seg_a[i, q, 2]
                abx = ab[q, 0]
                aby = ab[q, 1]
                abz = ab[q, 2]
                t = (apx * abx + apy * aby + apz * abz) * inv[q]
                t = min(max(t, 0.0), 1.0)
                dx = apx - t * abx
                dy = apy - t * aby
                dz = apz - t * abz
                caps2 = min(caps2, dx * dx + dy * dy + dz * dz)
            caps = np.sqrt(caps2)
            # the spheres only matter where this sample could raise the piece's maximum g
            # (g <= caps - corridor) or its deviation (caps above the largest so far)
            need_g = caps - corridor > g_hi
            need_d = caps > d_hi
            if need_g or need_d:
                balls = np.inf
                for q in range(NB):
                    bx = p[0] - ball_c[i, q, 0]
                    by = p[1] - ball_c[i, q, 1]
                    bz = p[2] - ball_c[i, q, 2]
                    balls = min(balls, np.sqrt(bx * bx + by * by + bz * bz) - ball_r[i, q])
                if need_g:
                    g_hi = max(g_hi, min(caps - corridor, balls))
                if need_d and balls > 0.0:
                    d_hi = caps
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
