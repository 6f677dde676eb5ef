"""Gradient of any function of the min-snap coefficients in the waypoints and the durations.

The min-snap solution (planner.minsnap) is a = H S(T) z, where z_i = (p, v, a, j at the start
of segment i, the same at its end) and the free part x (v, a, j at interior knots) minimises
f(x; p, T) = sum_i z_i^T M(T_i) z_i, M_jk = K_jk T^(e_j + e_k - 7) (planner.hessian). For a
function W(a, T) the implicit-function theorem (f_x = 0 at the solution) gives

    dW/dtheta = dW/dtheta|_x - lambda^T f_x,theta,    f_xx lambda = dW/dx,

with theta the positions p and durations T: one banded Cholesky solve (the same f_xx as the
Hessian, axes decoupled) per evaluation, O(m). This is the adjoint of the banded system in
MINCO (Wang et al. 2022), written for our Hermite unknowns. For W = J it reduces to the
envelope theorem (dW/dx = 0). Checked against finite differences in tests.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solveh_banded

from .hessian import _E, _FREE, _K, _KT, _U_OF_A, _layout
from .minsnap import _HERMITE, _Q

_KFF = _K[np.ix_(_FREE, _FREE)]


def snap_cost_terms(a: np.ndarray, T: np.ndarray):
    """J = sum_i T_i^-7 a_i^T Q a_i with its partials in a (m, 8, D) and in T (a fixed)."""
    Qa = _Q @ a
    per = (a * Qa).sum(axis=(1, 2))
    Tm7 = T ** -7.0
    return float((per * Tm7).sum()), 2.0 * Qa * Tm7[:, None, None], -7.0 * per * T ** -8.0


def chain(a: np.ndarray, T: np.ndarray, g_a: np.ndarray, g_T: np.ndarray):
    """Total derivatives (dW/dp (m+1, D), dW/dT (m,), dW/dstart (3, D), dW/dend (3, D)) of
    W(a(p, T, start, end), T), start/end being (v, a, j) at the two ends.

    a: the min-snap normalised coefficients (m, 8, D) for positions p and durations T;
    g_a: dW/da (m, 8, D); g_T: dW/dT at fixed a (m,).
    """
    m, _, D = a.shape
    T2 = T * T
    one = np.ones_like(T)
    Tp = np.stack([one, T, T2, T2 * T] * 2, axis=1)                  # (m, 8): T^e_j
    dTp = np.stack([0 * T, one, 2 * T, 3 * T2] * 2, axis=1)          # d T^e_j / dT
    u = _U_OF_A @ a                                                  # normalised Hermite data
    z = u / Tp[:, :, None]
    g_u = _HERMITE.T @ g_a                                           # dW/du
    g_z = g_u * Tp[:, :, None]                                       # dW/dz at fixed T
    dT = g_T + np.einsum("ijd,ij,ijd->i", g_u, dTp, z)
    dp = np.zeros((m + 1, D))
    dp[:-1] += g_z[:, 0]
    dp[1:] += g_z[:, 4]
    if m == 1:
        return dp, dT, g_z[0, 1:4], g_z[-1, 5:8]
    n = 3 * (m - 1)
    band_idx, band_src, _, _, _ = _layout(m)
    Tf = Tp[:, _FREE] * (T ** -3.5)[:, None]                        # only the free rows/columns
    blocks = (2.0 * _KFF)[None] * Tf[:, :, None] * Tf[:, None, :]
    band = np.bincount(band_idx, blocks.ravel()[band_src], minlength=6 * n).reshape(6, n)
    gx = np.zeros((m - 1, 3, D))                                     # dW/dx: both segments at a knot
    gx += g_z[:-1, 5:8]
    gx += g_z[1:, 1:4]
    s = 1.0 / np.sqrt(band[5])                                       # Jacobi scaling (blocks carry T^-7)
    band = band * s[None, :]
    for k in range(max(0, 6 - n), 6):
        band[k, 5 - k:] *= s[: n - 5 + k]
    lam = solveh_banded(band, gx.reshape(n, D) * s[:, None], check_finite=False) * s[:, None]
    Lam = np.zeros((m, 8, D))                                        # lambda in each segment's z layout
    Lam[1:, 1:4] = lam.reshape(m - 1, 3, D)
    Lam[:-1, 5:8] = lam.reshape(m - 1, 3, D)
    # f_x,T_i = 2 dM_i/dT z_i (on segment i's rows); f_x,p = 2 M_i[:, position columns]
    iT7 = 1.0 / (T2 * T2 * T2 * T)
    dT -= 2.0 * iT7 / T * np.einsum("ijd,ij,ijd->i", Lam, Tp, _KT @ u)
    ML = (2.0 * iT7)[:, None, None] * Tp[:, :, None] * (_K @ (Tp[:, :, None] * Lam))
    dp[:-1] -= ML[:, 0]
    dp[1:] -= ML[:, 4]
    # the boundary states enter f exactly like the positions (fixed columns of M)
    return dp, dT, g_z[0, 1:4] - ML[0, 1:4], g_z[-1, 5:8] - ML[-1, 5:8]
