"""Minimum-snap piecewise polynomials through waypoints, for fixed segment durations.

Each segment i is a 7th-order polynomial in normalised time s = (t - t_i) / T_i,
q_i(s) = sum_k a_ik s^k, so coefficients stay O(|waypoints|) whatever the durations.
For fixed durations the minimiser of J = sum_i int |d^4 p/dt^4|^2 dt is characterised by
(Burke et al. 2021; Wang et al. 2021, "MINCO"): position at every waypoint, continuity of
derivatives 1..6 at interior waypoints (the optimality conditions), and velocity,
acceleration and jerk prescribed at both ends (rest to rest by default).

We solve it in Hermite form. A degree-7 segment is fixed by position, velocity,
acceleration and jerk at its two ends, so the unknowns are (v, a, j) at the m-1 interior
waypoints and the remaining conditions are continuity of derivatives 4, 5 and 6 there.
Each condition couples a knot with its two neighbours: a block-tridiagonal system with
3x3 blocks (5 sub- and super-diagonals), solved by LAPACK's banded gbsv for all axes at
once, in O(m) time and memory. Rows are scaled by tau^k and unknowns by tau^c with tau the
local time scale, so the matrix stays well conditioned for very uneven durations.

The gradient of the optimal cost in the durations is exact and needs no extra solve: the
problem is an autonomous optimal-control problem, so on every segment the Ostrogradsky
Hamiltonian H_i = sum_axes (-2 p' p^(7) + 2 p'' p^(6) - 2 p''' p^(5) + (p^(4))^2) is constant,
and by the envelope theorem dJ/dT_i = -H_i (moving a knot later changes the cost by the jump
of H there; the jumps telescope to the segment's own H). Tests check it against finite
differences and the scaling law sum_i T_i dJ/dT_i = -7 J.
"""
from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np
from scipy.linalg.lapack import dgbsv

ORDER = 8  # coefficients per segment (degree 7)
KL = KU = 5  # band widths of the 3x3 block-tridiagonal system

# falling factorials F[k, j] = j! / (j - k)!  (k-th derivative of s^j at s = 1)
_F = np.array([[factorial(j) // factorial(j - k) if j >= k else 0 for j in range(ORDER)] for k in range(ORDER)], float)
_FACT = np.array([factorial(k) for k in range(ORDER)], float)
# Hermite map: a = H @ [q(0), q'(0), q''(0), q'''(0), q(1), q'(1), q''(1), q'''(1)]
_HERMITE = np.linalg.inv(np.vstack([np.diag(_FACT)[:4], _F[:4]]))
# derivatives 4..6 of a segment at s=0 (A0) and s=1 (A1) as functions of its Hermite data
_A0 = (np.diag(_FACT)[4:7]) @ _HERMITE
_A1 = _F[4:7] @ _HERMITE
# snap Gram matrix on s in [0, 1]: int q''''(s)^2 ds = a^T Q a
_Q = np.zeros((ORDER, ORDER))
for _j in range(4, ORDER):
    for _k in range(4, ORDER):
        _Q[_j, _k] = _F[4, _j] * _F[4, _k] / (_j + _k - 7)

def _log_linear_terms():
    """Every matrix entry and position coefficient of knot i is const * exp(g . lw), with
    lw = log(T_{i-2}, T_{i-1}, T_i, T_{i+1}) (ends padded by repetition). Returns (G, A, S):
    exponents g (4, n_terms), constants A (n_terms,), and S (n_terms, 36) summing terms into
    the 27 block entries (k, neighbour, c) and 9 position coefficients (k, neighbour)."""
    # logs of the knot's quantities as rows over lw
    lTa, lTb = np.array([0, 1, 0, 0.]), np.array([0, 0, 1, 0.])
    ltau, lprev, lnext = (lTa + lTb) / 2, np.array([.5, .5, 0, 0]), np.array([0, 0, .5, .5])
    G, A, S = [], [], []
    def term(const, expo, target):
        G.append(expo); A.append(const); col = np.zeros(36); col[target] = 1; S.append(col)
    for kk, k in enumerate(range(4, 7)):
        for cc, c in enumerate(range(1, 4)):
            term(_A1[kk, c], k * (ltau - lTa) + c * (lTa - lprev), kk * 9 + 0 * 3 + cc)
            term(_A1[kk, 4 + c], k * (ltau - lTa) + c * (lTa - ltau), kk * 9 + 1 * 3 + cc)
            term(-_A0[kk, c], k * (ltau - lTb) + c * (lTb - ltau), kk * 9 + 1 * 3 + cc)
            term(-_A0[kk, 4 + c], k * (ltau - lTb) + c * (lTb - lnext), kk * 9 + 2 * 3 + cc)
        # positions of the knot's neighbours, moved to the right-hand side (hence the signs)
        term(-_A1[kk, 0], k * (ltau - lTa), 27 + kk * 3 + 0)
        term(-_A1[kk, 4], k * (ltau - lTa), 27 + kk * 3 + 1)
        term(_A0[kk, 0], k * (ltau - lTb), 27 + kk * 3 + 1)
        term(_A0[kk, 4], k * (ltau - lTb), 27 + kk * 3 + 2)
    return np.array(G).T.copy(), np.array(A), np.array(S)


_G, _A, _S = _log_linear_terms()
_AS = _A[:, None] * _S
_CPOW = np.arange(1, 4, dtype=float)


@lru_cache(maxsize=64)
def _indices(m: int, batch: int = 1):
    """Flat band-storage positions of the 27 entries of each interior knot's three block rows
    (for `batch` independent problems side by side: a block-diagonal band matrix keeps the
    same band width), and the windows of 4 consecutive indices used to gather inputs."""
    n = 3 * (m - 1)
    i = np.arange(m - 1)[:, None, None, None]          # knot 1..m-1 -> 0..m-2
    kk = np.arange(3)[None, :, None, None]            # equation within the knot
    blk = np.arange(3)[None, None, :, None] - 1        # neighbour block -1, 0, +1
    cc = np.arange(3)[None, None, None, :]             # unknown within the block
    row = 3 * i + kk
    col = 3 * (i + blk) + cc
    row, col = np.broadcast_arrays(row, col)
    valid = ((col >= 0) & (col < n)).ravel()
    offset = (n * np.arange(batch))[:, None]
    # flat index into the (16, batch * n) band array and into the (batch, m-1, 3, 3, 3) blocks
    dst = ((KL + KU + row - col).ravel()[valid] * (batch * n) + col.ravel()[valid] + offset).ravel()
    src = (np.flatnonzero(valid) + 27 * (m - 1) * np.arange(batch)[:, None]).ravel()
    win = np.arange(m - 1)[:, None] + np.arange(4)[None, :]
    return dst, src, win


def solve_coefficients(w: np.ndarray, T: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Normalised coefficients a, shape (m, 8, D), of the min-snap solution (inputs pre-validated).

    `start`/`end` are (3, D): velocity, acceleration, jerk at the ends.
    """
    return solve_coefficients_batch(w, T[None, :], start, end)[0]


def solve_coefficients_batch(w: np.ndarray, T: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Coefficients (B, m, 8, D) for B duration vectors T (B, m) over the same waypoints, in one
    banded solve (many candidate allocations of one set at once)."""
    B, m = T.shape
    D = w.shape[1]
    lT = np.log(T)
    # knot states x (B, m+1, 3, D): v, a, j; the ends are given
    x = np.empty((B, m + 1, 3, D))
    x[:, 0] = start
    x[:, m] = end
    if m > 1:
        n = 3 * (m - 1)
        lp = np.empty((B, m + 2))
        lp[:, 1:-1] = lT
        lp[:, 0], lp[:, -1] = lT[:, 0], lT[:, -1]
        dst, src, win = _indices(m, B)
        vals = np.exp(lp[:, win] @ _G) @ _AS                          # (B, m-1, 36)
        blocks = vals[..., :27].reshape(B, m - 1, 3, 9)               # rows k, cols (neighbour, c)
        rhs = vals[..., 27:].reshape(B, m - 1, 3, 3) @ w[win[:, :3]]
        # the known end states moved across (their unknown scale tau = T_0, T_{m-1})
        rhs[:, 0] -= blocks[:, 0, :, 0:3] @ (start * np.exp(_CPOW[:, None] * lT[:, None, :1]))
        rhs[:, -1] -= blocks[:, -1, :, 6:9] @ (end * np.exp(_CPOW[:, None] * lT[:, None, -1:]))
        ab = np.zeros((2 * KL + KU + 1, B * n))
        ab.ravel()[dst] = blocks.ravel()[src]
        _, _, xs, info = dgbsv(KL, KU, ab, rhs.reshape(B * n, D), overwrite_ab=True, overwrite_b=True)
        if info != 0:  # cannot happen for positive durations; a guard, not a code path
            raise ArithmeticError(f"the min-snap system is singular (LAPACK info {info}); check the durations.")
        ltau = 0.5 * (lT[:, :-1] + lT[:, 1:])
        x[:, 1:m] = xs.reshape(B, m - 1, 3, D) * np.exp(-_CPOW * ltau[..., None])[..., None]
    # Hermite data per segment in normalised time, then coefficients
    Tp = np.exp(_CPOW * lT[..., None])[..., None]
    u = np.concatenate([np.broadcast_to(w[:-1, None, :], (B, m, 1, D)), x[:, :-1] * Tp,
                        np.broadcast_to(w[1:, None, :], (B, m, 1, D)), x[:, 1:] * Tp], axis=2)
    return _HERMITE @ u


def cost_from_coefficients(a: np.ndarray, T: np.ndarray):
    """J = sum_i T_i^-7 a_i^T Q a_i over all axes; a float, or (B,) for batched input."""
    per_seg = (a * (_Q @ a)).sum(axis=(-2, -1))
    J = (per_seg * T ** -7.0).sum(axis=-1)
    return float(J) if np.ndim(J) == 0 else J


def gradient_from_coefficients(a: np.ndarray, T: np.ndarray) -> np.ndarray:
    """dJ/dT_i = -H_i, H evaluated at the segment start (see module docstring)."""
    a1, a2, a3, a4, a5, a6, a7 = (a[..., k, :] for k in range(1, 8))
    h = (-2 * _FACT[1] * _FACT[7] * a1 * a7 + 2 * _FACT[2] * _FACT[6] * a2 * a6
         - 2 * _FACT[3] * _FACT[5] * a3 * a5 + (_FACT[4] * a4) ** 2).sum(axis=-1)
    return -h * T ** -8.0


def raw_coefficients(a: np.ndarray, T: np.ndarray) -> np.ndarray:
    """PPoly coefficient array (8, m, D), highest power first, in t - t_i."""
    c = a / (T[:, None, None] ** np.arange(ORDER)[None, :, None])
    return np.transpose(c[:, ::-1, :], (1, 0, 2))
