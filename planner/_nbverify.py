"""planner.verify.corridor_check's sampling pass as one compiled loop (numba), when installed.

The same samples (each piece at s = j / n, n = max(1, ceil(T vmax / h))), the same Horner
evaluation and the same distances as verify._violations, reduced per piece as the caller does:
no per-sample arrays (a long leg has millions of samples at the fine resolution). Importing this
module raises ImportError without numba; verify then keeps its numpy path (tests compare them).
"""
from __future__ import annotations

import numpy as np
import numba as nb


@nb.njit(cache=True)
def _pass(coef, T, pieces, seg_a, seg_b, ball_c, ball_r, corridor, h_m, vmax, gm, dm, slack):
    S = seg_a.shape[1]
    NB = ball_c.shape[1]
    p = np.empty(3)
    for ii in range(pieces.shape[0]):
        i = pieces[ii]
        n = max(1, int(np.ceil(T[i] * vmax / h_m)))
        g_hi = -np.inf
        d_hi = 0.0
        for jj in range(n + 1):
            s = jj / n
            for d in range(3):
                acc = coef[i, 7, d]
                for k in range(6, -1, -1):
                    acc = acc * s + coef[i, k, d]
                p[d] = acc
            caps = np.inf
            for q in range(S):
                apx = p[0] - seg_a[i, q, 0]
                apy = p[1] - seg_a[i, q, 1]
                apz = p[2] - seg_a[i, q, 2]
                abx = seg_b[i, q, 0] - seg_a[i, q, 0]
                aby = seg_b[i, q, 1] - seg_a[i, q, 1]
                abz = seg_b[i, q, 2] - seg_a[i, q, 2]
                t = (apx * abx + apy * aby + apz * abz) / max(abx * abx + aby * aby + abz * abz, 1e-300)
                t = min(max(t, 0.0), 1.0)
                dx = apx - t * abx
                dy = apy - t * aby
                dz = apz - t * abz
                caps = min(caps, np.sqrt(dx * dx + dy * dy + dz * dz))
            balls = np.inf
            for q in range(NB):
                bx = p[0] - ball_c[i, q, 0]
                by = p[1] - ball_c[i, q, 1]
                bz = p[2] - ball_c[i, q, 2]
                balls = min(balls, np.sqrt(bx * bx + by * by + bz * bz) - ball_r[i, q])
            g_hi = max(g_hi, min(caps - corridor, balls))
            if balls > 0.0:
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
