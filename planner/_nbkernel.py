"""planner.fasteval's objective as one compiled loop (numba), when numba is installed.

The same arithmetic as fasteval.Evaluator (Hermite data, Jacobi-scaled banded Cholesky of
f_xx shared by the solve and the adjoint, trapezoid penalties), written piece by piece so that
one evaluation is a single call with no temporaries: the per-call overhead of some hundred
numpy operations is what dominates the time of short legs. Importing this module raises
ImportError without numba; fasteval then keeps its numpy path (tests compare the two).
"""
from __future__ import annotations

import numpy as np
import numba as nb

from .hessian import _FREE, _K, _KT
from .minsnap import _HERMITE, _Q

# fused multiply-add, reciprocals and signed zeros may be relaxed; NaN and infinity semantics are
# kept (a diverged trial step must still come out non-finite and be rejected)
_FM = {"contract", "arcp", "nsz"}
_KFF = np.ascontiguousarray(_K[np.ix_(_FREE, _FREE)])
_HM = np.ascontiguousarray(_HERMITE)
_QC = np.ascontiguousarray(_Q)
_KC = np.ascontiguousarray(_K)
_KTC = np.ascontiguousarray(_KT)


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _hermite(p, T, start, end, KFF, KC, Tp, iT7, U, Lb, sc):
    """The min-snap solution's Hermite data U (m, 8, 3) through the points p with durations T,
    and the Jacobi-scaled Cholesky factor (Lb, sc) of f_xx (reused by the adjoint). Fills the
    given arrays (Tp (m, 8): powers of T, iT7: T^-7); False if f_xx is not positive definite."""
    m = T.shape[0]
    n = 3 * (m - 1)
    for i in range(m):
        t = T[i]
        Tp[i, 0] = 1.0
        Tp[i, 1] = t
        Tp[i, 2] = t * t
        Tp[i, 3] = t * t * t
        for j in range(4):
            Tp[i, 4 + j] = Tp[i, j]
        iT7[i] = 1.0 / (Tp[i, 3] * Tp[i, 3] * t)
    for i in range(m):
        for d in range(3):
            U[i, 0, d] = p[i, d]
            U[i, 4, d] = p[i + 1, d]
    for c in range(3):
        for d in range(3):
            U[0, 1 + c, d] = start[c, d] * Tp[0, 1 + c]
            U[m - 1, 5 + c, d] = end[c, d] * Tp[m - 1, 5 + c]
    if m > 1:
        # f_xx in lower band storage, from each segment's 6 x 6 block on its free states
        for i in range(m):
            h = np.sqrt(iT7[i])
            for a in range(6):
                ga = 3 * (i - 1) + a if a < 3 else 3 * i + a - 3
                if ga < 0 or ga >= n:
                    continue
                ta = Tp[i, 1 + a % 3] * h
                for b in range(6):
                    gb = 3 * (i - 1) + b if b < 3 else 3 * i + b - 3
                    if gb < 0 or gb > ga:
                        continue
                    tb = Tp[i, 1 + b % 3] * h
                    Lb[ga, ga - gb] += 2.0 * KFF[a, b] * ta * tb
        for r in range(n):
            sc[r] = 1.0 / np.sqrt(Lb[r, 0])
        for r in range(n):
            for k in range(6):
                if r - k >= 0:
                    Lb[r, k] *= sc[r] * sc[r - k]
        # banded Cholesky, in place: Lb becomes the factor's lower band
        for r in range(n):
            for k in range(5, -1, -1):
                c = r - k
                if c < 0:
                    continue
                acc = Lb[r, k]
                for q in range(max(0, r - 5), c):
                    acc -= Lb[r, r - q] * Lb[c, c - q]
                if k == 0:
                    if acc <= 0.0:
                        return False
                    Lb[r, 0] = np.sqrt(acc)
                else:
                    Lb[r, k] = acc / Lb[c, 0]
        # right-hand side -f_x(0): positions and the fixed end states
        rhs = np.zeros((n, 3))
        for i in range(m):
            for a in range(6):
                ga = 3 * (i - 1) + a if a < 3 else 3 * i + a - 3
                if ga < 0 or ga >= n:
                    continue
                w = -2.0 * Tp[i, 1 + a % 3] * iT7[i]
                fa = 1 + a if a < 3 else 2 + a
                for d in range(3):
                    acc = KC[fa, 0] * U[i, 0, d] + KC[fa, 4] * U[i, 4, d]
                    if i == 0:
                        for c in range(3):
                            acc += KC[fa, 1 + c] * U[0, 1 + c, d]
                    if i == m - 1:
                        for c in range(3):
                            acc += KC[fa, 5 + c] * U[m - 1, 5 + c, d]
                    rhs[ga, d] += w * acc
        _solve(Lb, sc, rhs, n)
        for k in range(m - 1):
            for c in range(3):
                for d in range(3):
                    x = rhs[3 * k + c, d]
                    U[k + 1, 1 + c, d] = x * Tp[k + 1, 1 + c]
                    U[k, 5 + c, d] = x * Tp[k, 5 + c]
    return True


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _evaluate(p, T, start, end, lim, seg_a, seg_b, ball_r, corridor, w_kin, w_cor, B, wq, rho,
              KFF, KC, KTC, HM, QC, dp, dT, ds, de):
    m = T.shape[0]
    L = wq.shape[0]
    n = 3 * (m - 1)
    Tp = np.empty((m, 8))
    iT7 = np.empty(m)
    U = np.zeros((m, 8, 3))
    Lb = np.zeros((max(n, 1), 6))       # lower band of the scaled f_xx: Lb[r, k] = A[r, r - k]
    sc = np.ones(max(n, 1))
    if not _hermite(p, T, start, end, KFF, KC, Tp, iT7, U, Lb, sc):
        return np.nan
    # coefficients, snap cost and its partials
    A = np.zeros((m, 8, 3))
    ga_ = np.zeros((m, 8, 3))
    gT = np.empty(m)
    J = 0.0
    W8 = np.empty((8, 3))
    for i in range(m):
        _mm(HM, U[i], A[i])
        _mm(QC, A[i], W8)
        per = 0.0
        for j in range(8):
            for d in range(3):
                per += A[i, j, d] * W8[j, d]
                ga_[i, j, d] = 2.0 * W8[j, d] * iT7[i]
        J += per * iT7[i]
        gT[i] = rho - 7.0 * per * iT7[i] / T[i]
    # penalties (planner.penalties.penalty_terms), sample by sample
    vh, vup, vdn, ah, aup, adn, jl = lim[0], lim[1], lim[2], lim[3], lim[4], lim[5], lim[6]
    P = 0.0
    q = np.empty((4, 3))
    G = np.empty((4, 3))
    scale = np.empty(4)
    Bl = np.zeros((L, 4, 8))
    for l in range(L):
        for k in range(4):
            for j in range(8):
                Bl[l, k, j] = B[k, l, j]
    # every sample's derivatives of a piece in one product with the coefficient index outermost:
    # 4 L x 3 independent sums (vectorised), not 4 L x 3 chains of up to 8 dependent terms
    R = 4 * L
    BT = np.zeros((8, R))
    for l in range(L):
        for k in range(4):
            for j in range(8):
                BT[j, 4 * l + k] = B[k, l, j]
    QS = np.empty((3, R))
    for i in range(m):
        t = T[i]
        iT = 1.0 / t
        ux = seg_b[i, 0] - seg_a[i, 0]
        uy = seg_b[i, 1] - seg_a[i, 1]
        uz = seg_b[i, 2] - seg_a[i, 2]
        Ls = np.sqrt(ux * ux + uy * uy + uz * uz)
        ux /= Ls
        uy /= Ls
        uz /= Ls
        scale[0] = 1.0
        scale[1] = iT
        scale[2] = iT * iT
        scale[3] = iT * iT * iT
        for d in range(3):
            for r in range(R):
                QS[d, r] = 0.0
        for j in range(8):
            for d in range(3):
                x = A[i, j, d]
                for r in range(R):
                    QS[d, r] += BT[j, r] * x
        for l in range(L):
            for k in range(4):
                sk = scale[k]
                q[k, 0] = QS[0, 4 * l + k] * sk
                q[k, 1] = QS[1, 4 * l + k] * sk
                q[k, 2] = QS[2, 4 * l + k] * sk
                G[k, 0] = 0.0
                G[k, 1] = 0.0
                G[k, 2] = 0.0
            phi = 0.0
            # speed and acceleration: horizontal norm, descent (z down) and climb
            phi += _kin(q, G, 1, vh, vdn, vup, w_kin)
            phi += _kin(q, G, 2, ah, adn, aup, w_kin)
            g = (q[3, 0] * q[3, 0] + q[3, 1] * q[3, 1] + q[3, 2] * q[3, 2]) / (jl * jl) - 1.0
            if g > 0.0:
                phi += w_kin * g * g * g
                f = 3.0 * w_kin * g * g * 2.0 / (jl * jl)
                for d in range(3):
                    G[3, d] += f * q[3, d]
            # corridor: own segment's capsule or the spheres at its ends
            apx = q[0, 0] - seg_a[i, 0]
            apy = q[0, 1] - seg_a[i, 1]
            apz = q[0, 2] - seg_a[i, 2]
            tt = apx * ux + apy * uy + apz * uz
            tt = min(max(tt, 0.0), Ls)
            dvx = apx - tt * ux
            dvy = apy - tt * uy
            dvz = apz - tt * uz
            nd2 = dvx * dvx + dvy * dvy + dvz * dvz
            if nd2 > corridor * corridor:
                nd = np.sqrt(nd2)
                gc = nd - corridor
                na = np.sqrt(apx * apx + apy * apy + apz * apz)
                g1 = na - ball_r[i, 0]
                if g1 > 0.0:
                    bvx = q[0, 0] - seg_b[i, 0]
                    bvy = q[0, 1] - seg_b[i, 1]
                    bvz = q[0, 2] - seg_b[i, 2]
                    nb_ = np.sqrt(bvx * bvx + bvy * bvy + bvz * bvz)
                    g2 = nb_ - ball_r[i, 1]
                    if g2 > 0.0:
                        gm = min(gc, min(g1, g2))
                        gg = gm / corridor
                        phi += w_cor * gg * gg * gg
                        gs = 3.0 * w_cor * gg * gg / corridor
                        if gc == gm:
                            nn = max(nd, 1e-12)
                            vx, vy, vz = dvx / nn, dvy / nn, dvz / nn
                        elif g1 == gm:
                            nn = max(na, 1e-12)
                            vx, vy, vz = apx / nn, apy / nn, apz / nn
                        else:
                            nn = max(nb_, 1e-12)
                            vx, vy, vz = bvx / nn, bvy / nn, bvz / nn
                        G[0, 0] += gs * vx
                        G[0, 1] += gs * vy
                        G[0, 2] += gs * vz
            dt = wq[l] * t
            P += phi * dt
            ch = 0.0
            for d in range(3):
                ch += G[1, d] * q[1, d] + 2.0 * G[2, d] * q[2, d] + 3.0 * G[3, d] * q[3, d]
            gT[i] += phi * wq[l] - ch * iT * dt
            for k in range(4):
                f = dt * scale[k]
                h0 = G[k, 0] * f
                h1 = G[k, 1] * f
                h2 = G[k, 2] * f
                if h0 != 0.0 or h1 != 0.0 or h2 != 0.0:
                    for j in range(k, 8):
                        bj = Bl[l, k, j]
                        ga_[i, j, 0] += bj * h0
                        ga_[i, j, 1] += bj * h1
                        ga_[i, j, 2] += bj * h2
    F = rho * T.sum() + J + P
    # chain rule through the solve (planner.adjoint.chain)
    gz = np.empty((m, 8, 3))
    for i in range(m):
        dTi = 0.0
        _mmt(HM, ga_[i], W8)                       # dW/du
        for j in range(8):
            e = j % 4
            for d in range(3):
                gz[i, j, d] = W8[j, d] * Tp[i, j]
                dTi += W8[j, d] * e * U[i, j, d]   # d T^e / dT * z with z = u / T^e: e u / T
        dT[i] = gT[i] + dTi / T[i]
    for r in range(m + 1):
        for d in range(3):
            dp[r, d] = 0.0
    for i in range(m):
        for d in range(3):
            dp[i, d] += gz[i, 0, d]
            dp[i + 1, d] += gz[i, 4, d]
    Lam = np.zeros((m, 8, 3))
    if m > 1:
        lam = np.empty((n, 3))
        for k in range(m - 1):
            for c in range(3):
                for d in range(3):
                    lam[3 * k + c, d] = gz[k, 5 + c, d] + gz[k + 1, 1 + c, d]
        _solve(Lb, sc, lam, n)
        for k in range(m - 1):
            for c in range(3):
                for d in range(3):
                    Lam[k + 1, 1 + c, d] = lam[3 * k + c, d]
                    Lam[k, 5 + c, d] = lam[3 * k + c, d]
    TL = np.empty((8, 3))
    KTU = np.empty((8, 3))
    KML = np.empty((8, 3))
    for i in range(m):
        acc_t = 0.0
        for j in range(8):
            for d in range(3):
                TL[j, d] = Lam[i, j, d] * Tp[i, j]
        _mm(KTC, U[i], KTU)
        _mm(KC, TL, KML)
        for j in range(8):
            for d in range(3):
                acc_t += TL[j, d] * KTU[j, d]
                ml = 2.0 * iT7[i] * Tp[i, j] * KML[j, d]
                if j == 0:
                    dp[i, d] -= ml
                elif j == 4:
                    dp[i + 1, d] -= ml
                elif i == 0 and j < 4:
                    ds[j - 1, d] = gz[0, j, d] - ml
                if i == m - 1 and j > 4:
                    de[j - 5, d] = gz[m - 1, j, d] - ml
        dT[i] -= 2.0 * iT7[i] / T[i] * acc_t
    return F


@nb.njit(cache=True, nogil=True, inline="always", fastmath=_FM)
def _mm(M, X, out):
    """out (8, 3) = M (8, 8) @ X (8, 3), k outermost: 24 independent sums, not 24 chains of 8."""
    for j in range(8):
        for d in range(3):
            out[j, d] = 0.0
    for k in range(8):
        x0 = X[k, 0]
        x1 = X[k, 1]
        x2 = X[k, 2]
        for j in range(8):
            h = M[j, k]
            out[j, 0] += h * x0
            out[j, 1] += h * x1
            out[j, 2] += h * x2


@nb.njit(cache=True, nogil=True, inline="always", fastmath=_FM)
def _mmt(M, X, out):
    """out (8, 3) = M.T @ X (8, 3)."""
    for j in range(8):
        for d in range(3):
            out[j, d] = 0.0
    for k in range(8):
        x0 = X[k, 0]
        x1 = X[k, 1]
        x2 = X[k, 2]
        for j in range(8):
            h = M[k, j]
            out[j, 0] += h * x0
            out[j, 1] += h * x1
            out[j, 2] += h * x2


@nb.njit(cache=True, nogil=True, inline="always", fastmath=_FM)
def _kin(q, G, k, H, DN, UP, w_kin):
    """Horizontal norm, descent and climb penalties of derivative k at one sample; adds to G."""
    phi = 0.0
    g = (q[k, 0] * q[k, 0] + q[k, 1] * q[k, 1]) / (H * H) - 1.0
    if g > 0.0:
        phi += w_kin * g * g * g
        f = 3.0 * w_kin * g * g * 2.0 / (H * H)
        G[k, 0] += f * q[k, 0]
        G[k, 1] += f * q[k, 1]
    g = q[k, 2] / DN - 1.0
    if g > 0.0:
        phi += w_kin * g * g * g
        G[k, 2] += 3.0 * w_kin * g * g / DN
    g = -q[k, 2] / UP - 1.0
    if g > 0.0:
        phi += w_kin * g * g * g
        G[k, 2] -= 3.0 * w_kin * g * g / UP
    return phi


@nb.njit(cache=True, nogil=True)
def _solve(Lb, sc, b, n):
    """Solve (S A S) y = S b, x = S y in place, with Lb the Cholesky factor's lower band; the
    three right-hand sides advance together (independent chains: the substitutions are latency
    bound)."""
    for r in range(n):
        b0 = b[r, 0] * sc[r]
        b1 = b[r, 1] * sc[r]
        b2 = b[r, 2] * sc[r]
        for k in range(1, min(r, 5) + 1):
            l = Lb[r, k]
            b0 -= l * b[r - k, 0]
            b1 -= l * b[r - k, 1]
            b2 -= l * b[r - k, 2]
        inv = 1.0 / Lb[r, 0]
        b[r, 0] = b0 * inv
        b[r, 1] = b1 * inv
        b[r, 2] = b2 * inv
    for r in range(n - 1, -1, -1):
        b0 = b[r, 0]
        b1 = b[r, 1]
        b2 = b[r, 2]
        for k in range(1, min(n - 1 - r, 5) + 1):
            l = Lb[r + k, k]
            b0 -= l * b[r + k, 0]
            b1 -= l * b[r + k, 1]
            b2 -= l * b[r + k, 2]
        inv = 1.0 / Lb[r, 0]
        b[r, 0] = b0 * inv
        b[r, 1] = b1 * inv
        b[r, 2] = b2 * inv
    for r in range(n):
        b[r, 0] *= sc[r]
        b[r, 1] *= sc[r]
        b[r, 2] *= sc[r]


def evaluate(p, T, start, end, spec, lim, B, wq, rho):
    """(F, dp, dT, dstart, dend): fasteval.Evaluator.__call__ without the coefficients."""
    m = T.shape[0]
    dp = np.empty((m + 1, 3))
    dT = np.empty(m)
    ds = np.empty((3, 3))
    de = np.empty((3, 3))
    F = _evaluate(np.ascontiguousarray(p), np.ascontiguousarray(T), np.ascontiguousarray(start),
                  np.ascontiguousarray(end), lim, spec.seg_a, spec.seg_b, spec.ball_r, spec.corridor, spec.w_kin,
                  spec.w_cor, B, wq, rho, _KFF, _KC, _KTC, _HM, _QC, dp, dT, ds, de)
    return F, dp, dT, ds, de


@nb.njit(cache=True, nogil=True)
def _unpack(x, T0, Q0, wp_idx, wp_c, r2, in_idx, in_c, c, jl, start0, T, Q, start, end, n1):
    """timeopt._Objective.unpack into preallocated arrays (see there)."""
    m = T0.shape[0]
    nw = wp_idx.shape[0]
    for i in range(m):
        T[i] = T0[i] * np.exp(x[i])
    # element loops, not Q[:, :] = Q0: numba's broadcasting slice assignment compiles its shape-error
    # message (string formatting), ~6 s of every fresh compile
    for i in range(Q0.shape[0]):
        for d in range(Q0.shape[1]):
            Q[i, d] = Q0[i, d]
    for w in range(nw):
        o = m + 3 * w
        s = 1.0 + x[o] * x[o] + x[o + 1] * x[o + 1] + x[o + 2] * x[o + 2]
        n1[w] = s
        for d in range(3):
            Q[wp_idx[w], d] = wp_c[w, d] + r2[w] / s * x[o + d]
    o0 = m + 3 * nw
    for k in range(in_idx.shape[0]):
        for d in range(3):
            Q[in_idx[k], d] = in_c[k, d] + c * x[o0 + 3 * k + d]
    nx = x.shape[0]
    for i in range(start0.shape[0]):
        for d in range(start0.shape[1]):
            start[i, d] = start0[i, d]
            end[i, d] = 0.0
    for d in range(3):
        start[2, d] = jl * x[nx - 6 + d]
        end[2, d] = jl * x[nx - 3 + d]


@nb.njit(cache=True, nogil=True)
def _pack(x, T, n1, wp_idx, r2, in_idx, c, jl, dQ, dT, ds, de, scale, g):
    """timeopt._Objective's gradient in the packed variables, divided by scale."""
    m = T.shape[0]
    nw = wp_idx.shape[0]
    for i in range(m):
        g[i] = dT[i] * T[i] / scale
    for w in range(nw):
        o = m + 3 * w
        q = wp_idx[w]
        xv = x[o] * dQ[q, 0] + x[o + 1] * dQ[q, 1] + x[o + 2] * dQ[q, 2]
        a = r2[w] / n1[w]
        b = 2.0 * r2[w] / (n1[w] * n1[w]) * xv
        for d in range(3):
            g[o + d] = (a * dQ[q, d] - b * x[o + d]) / scale
    o0 = m + 3 * nw
    for k in range(in_idx.shape[0]):
        for d in range(3):
            g[o0 + 3 * k + d] = c * dQ[in_idx[k], d] / scale
    nx = x.shape[0]
    for d in range(3):
        g[nx - 6 + d] = jl * ds[2, d] / scale
        g[nx - 3 + d] = jl * de[2, d] / scale


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _coefficients(p, T, start, end, KFF, KC, HM, A):
    m = T.shape[0]
    n = 3 * (m - 1)
    Tp = np.empty((m, 8))
    iT7 = np.empty(m)
    U = np.zeros((m, 8, 3))
    if not _hermite(p, T, start, end, KFF, KC, Tp, iT7, U, np.zeros((max(n, 1), 6)), np.ones(max(n, 1))):
        return False
    for i in range(m):
        _mm(HM, U[i], A[i])
    return True


def coefficients(p, T, start, end):
    """Normalised coefficients (m, 8, 3) of the min-snap solution: planner.minsnap.solve_coefficients
    by the kernel's solve (the same numbers to rounding, some 10x faster on long legs)."""
    A = np.empty((T.shape[0], 8, 3))
    try:
        ok = _coefficients(np.ascontiguousarray(p, dtype=float), np.ascontiguousarray(T, dtype=float),
                           np.ascontiguousarray(start, dtype=float), np.ascontiguousarray(end, dtype=float),
                           _KFF, _KC, _HM, A)
    except ZeroDivisionError:  # a duration that under- or overflowed (T^-7 = 0 or infinite)
        ok = False
    if not ok:
        raise ArithmeticError("the min-snap system is not positive definite; check the durations.")
    return A


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _piece_factors(a, T, B, lim, out):
    m = T.shape[0]
    L = B.shape[1]
    vh, vup, vdn, ah, aup, adn, jl = lim[0], lim[1], lim[2], lim[3], lim[4], lim[5], lim[6]
    for i in range(m):
        # the sampled maxima of the normalised derivatives (squared norms, signed z); 1 / T^k and
        # the square roots are applied once per piece: they are monotone, so the maxima are the same
        h1 = h2 = j3 = 0.0
        up1 = dn1 = up2 = dn2 = -np.inf
        for l in range(L):
            x1 = y1 = z1 = x2 = y2 = z2 = x3 = y3 = z3 = 0.0
            for j in range(1, 8):
                b1 = B[1, l, j]
                x1 += b1 * a[i, j, 0]
                y1 += b1 * a[i, j, 1]
                z1 += b1 * a[i, j, 2]
            for j in range(2, 8):
                b2 = B[2, l, j]
                x2 += b2 * a[i, j, 0]
                y2 += b2 * a[i, j, 1]
                z2 += b2 * a[i, j, 2]
            for j in range(3, 8):
                b3 = B[3, l, j]
                x3 += b3 * a[i, j, 0]
                y3 += b3 * a[i, j, 1]
                z3 += b3 * a[i, j, 2]
            h1 = max(h1, x1 * x1 + y1 * y1)
            up1 = max(up1, -z1)
            dn1 = max(dn1, z1)
            h2 = max(h2, x2 * x2 + y2 * y2)
            up2 = max(up2, -z2)
            dn2 = max(dn2, z2)
            j3 = max(j3, x3 * x3 + y3 * y3 + z3 * z3)
        iT = 1.0 / T[i]
        iT2 = iT * iT
        f1 = max(np.sqrt(h1) * iT / vh, up1 * iT / vup, dn1 * iT / vdn)
        f2 = max(np.sqrt(h2) * iT2 / ah, up2 * iT2 / aup, dn2 * iT2 / adn)
        f3 = np.sqrt(j3) * iT2 * iT / jl
        out[i] = max(f1, np.sqrt(max(f2, 0.0)), np.cbrt(max(f3, 0.0)))


def piece_factors(a, T, lim, B):
    """penalties.piece_factors in one compiled pass (lim: the seven limits in PenaltySpec order;
    B: penalties.basis(K)[0])."""
    out = np.empty(T.shape[0])
    _piece_factors(np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(T, dtype=float), B, lim, out)
    return out
