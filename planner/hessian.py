"""Exact Hessian of the optimal min-snap cost J(T) in the segment durations.

With the segment's Hermite data z = (p, v, a, j at its start, p, v, a, j at its end), the
cost of segment i is z^T M(T_i) z with M_jk = K_jk T^(e_j + e_k - 7), where K is the snap
Gram matrix in Hermite form on s in [0, 1] and e = (0, 1, 2, 3, 0, 1, 2, 3) (u = S(T) z are
the normalised data, u_j = T^e_j z_j). J(T) = min over the interior knot states x of
f(x, T) = sum_i z_i^T M(T_i) z_i. At the minimiser f_x = 0, so by the implicit function
theorem

    d2J/dT2 = f_TT - f_Tx f_xx^-1 f_xT,

where f_TT is diagonal (each duration enters one segment), f_xx is the block-tridiagonal
Hessian in the knot states (the same for every axis: the axes decouple) and f_xT has, per
axis, a column per segment touching only that segment's two knots. One banded Cholesky
solve with m right-hand sides per axis: O(m^2) for the dense m x m result. Symmetric
Jacobi scaling keeps the solve accurate when durations differ by orders of magnitude
(the blocks carry T^-7). Tested against central differences of the exact gradient.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.linalg import solveh_banded

from .minsnap import _HERMITE, _Q

_K = _HERMITE.T @ _Q @ _HERMITE           # cost of normalised Hermite data u: u^T K u
_U_OF_A = np.linalg.inv(_HERMITE)          # normalised coefficients -> Hermite data
_E = np.array([0, 1, 2, 3, 0, 1, 2, 3], float)
_EXP = _E[:, None] + _E[None, :] - 7.0     # power of T in M_jk
_KT = _EXP * _K                            # for dM/dT
_KTT = _EXP * (_EXP - 1.0) * _K            # for d2M/dT2
_FREE = np.array([1, 2, 3, 5, 6, 7])       # v, a, j at both ends: the unknowns of a segment


def hessian_from_coefficients(a: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(m, m) Hessian of J in the durations, from the solution's normalised coefficients (m, 8, D)."""
    m, _, D = a.shape
    u = _U_OF_A @ a                                       # (m, 8, D) normalised Hermite data
    # f_TT: sum over axes of T^-9 u^T (E (E-1) K) u
    H = np.diag(((_KTT @ u) * u).sum(axis=(1, 2)) * T ** -9.0)
    if m == 1:
        return H
    n = 3 * (m - 1)
    band_idx, band_src, f_row, f_col, f_src = _layout(m)
    # f_xx in the unscaled knot states: 2 K_jk T^(e_j + e_k - 7) per segment, on its unknowns
    Tp = T[:, None] ** _E[None, :]                                                        # (m, 8): T^e_j
    blocks = 2.0 * _K[None] * Tp[:, :, None] * Tp[:, None, :] * T[:, None, None] ** -7.0   # (m, 8, 8)
    band = np.bincount(band_idx, blocks[:, _FREE][:, :, _FREE].ravel()[band_src], minlength=6 * n).reshape(6, n)
    # f_xT per axis: 2 T^-8 T^e_j ((E K) u)_j on the segment's unknowns
    Fs = 2.0 * T[:, None, None] ** -8.0 * Tp[:, :, None] * (_KT @ u)   # (m, 8, D)
    F = np.zeros((n, m, D))
    F[f_row, f_col] = Fs[:, _FREE].reshape(-1, D)[f_src]
    s = 1.0 / np.sqrt(band[5])
    band = band * s[None, :]
    for k in range(max(0, 6 - n), 6):  # symmetric Jacobi scaling: row k holds entries (c - 5 + k, c)
        band[k, 5 - k:] *= s[: n - 5 + k]
    F *= s[:, None, None]
    X = solveh_banded(band, F.reshape(n, m * D), check_finite=False).reshape(n, m, D)
    # sum over knot states r and axes d of F[r, i, d] X[r, j, d]
    return H - F.transpose(1, 0, 2).reshape(m, n * D) @ X.transpose(0, 2, 1).reshape(n * D, m)


@lru_cache(maxsize=64)
def _layout(m: int):
    """Index maps for m segments: segment blocks (6x6 on v, a, j at both ends) into the upper
    band storage of f_xx (5 super-diagonals), and segment rows into f_xT's (n, m) columns."""
    n = 3 * (m - 1)
    i = np.arange(m)
    glob = np.empty((m, 6), int)
    glob[:, :3] = 3 * (i[:, None] - 1) + np.arange(3)        # the segment's start knot i
    glob[:, 3:] = 3 * i[:, None] + np.arange(3)              # its end knot i + 1
    glob[0, :3] = -1                                         # knot 0 and knot m are fixed ends
    glob[-1, 3:] = -1
    r, c = np.broadcast_arrays(glob[:, :, None], glob[:, None, :])   # (m, 6, 6) row / column of each entry
    ok = ((r >= 0) & (c >= 0) & (r <= c)).ravel()
    band_idx = ((5 + r - c) * n + c).ravel()[ok]
    band_src = np.flatnonzero(ok)
    okf = (glob >= 0).ravel()
    f_row = glob.ravel()[okf]
    f_col = np.repeat(i, 6)[okf]
    return band_idx, band_src, f_row, f_col, np.flatnonzero(okf)
