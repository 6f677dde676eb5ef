"""The optimiser's objective in one pass, laid out for speed: coefficients (8, axis, piece).

planner.timeopt evaluates rho * sum T + J + P and its gradient some hundred times per plan.
Written with the public building blocks (planner.minsnap's Hermite solve, planner.adjoint.chain,
planner.penalties.penalty_terms) each evaluation pays for two different banded factorisations
and for many small batched matrix products over (piece, 8, axis) arrays. Here:

- the forward solve uses the same system as the adjoint, f_xx x = -f_x(0) with
  f(x) = sum_i z_i^T M(T_i) z_i (planner.adjoint, planner.hessian): the interior knot states
  minimise the snap cost, so one Jacobi-scaled banded Cholesky factorisation (LAPACK dpbtrf)
  serves the coefficients and the adjoint (dpbtrs twice);
- every array is (8 or derivative, axis, piece), so the maps between Hermite data, coefficients
  and penalty samples are single matrix products (8 x 8 or 4 (K+1) x 8 by 8 x 3 m);
- index maps are built once per number of pieces.
The result equals the public path to rounding (tests/test_planner_timeopt.py checks it).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dpbtrf, dpbtrs

from .hessian import _FREE, _K, _KT, _layout
from .minsnap import _HERMITE, _Q
from . import penalties
from .penalties import basis, penalty_terms_flat

_KERNEL = []  # [module or None], resolved on first use: importing numba is not free


def compiled_kernel():
    """planner._nbkernel (the compiled loop) when numba is installed, else None (the numpy
    path below is the same maths). Imported on first use, not with the package."""
    if not _KERNEL:
        try:
            from . import _nbkernel
        except ImportError:  # pragma: no cover - depends on the environment
            _nbkernel = None
        _KERNEL.append(_nbkernel)
    return _KERNEL[0]


def coefficients(p, T, start, end):
    """Normalised min-snap coefficients (m, 8, 3) through the points p (m+1, 3) with durations T:
    the compiled kernel's solve when numba is installed, else planner.minsnap's (the same numbers)."""
    kernel = compiled_kernel()
    if kernel is not None and p.shape[1] == 3:
        try:
            return kernel.coefficients(p, T, start, end)
        except ArithmeticError:  # durations that over- or underflow: the general band solve says what it can
            pass
    from .minsnap import solve_coefficients
    return solve_coefficients(p, T, start, end)


def piece_factors(a, T, limits, K: int = 6):
    """planner.penalties.piece_factors (each piece's time factor from its sampled peaks) in one
    compiled pass when numba is installed, else that numpy version."""
    kernel = compiled_kernel()
    if kernel is None or a.shape[-1] != 3:
        return penalties.piece_factors(a, T, limits, K)
    lim = np.array([limits.v_horizontal, limits.v_up, limits.v_down, limits.a_horizontal, limits.a_up,
                    limits.a_down, limits.jerk], float)
    return kernel.piece_factors(a, T, lim, basis(K)[0])


_KFF = np.ascontiguousarray(_K[np.ix_(_FREE, _FREE)])
_KF0 = np.ascontiguousarray(_K[_FREE, 0])
_KF4 = np.ascontiguousarray(_K[_FREE, 4])
_KFS = np.ascontiguousarray(_K[np.ix_(_FREE, [1, 2, 3])])
_KFE = np.ascontiguousarray(_K[np.ix_(_FREE, [5, 6, 7])])
_HT = np.ascontiguousarray(_HERMITE.T)
_HM = np.ascontiguousarray(_HERMITE)
_QC = np.ascontiguousarray(_Q)
_KC = np.ascontiguousarray(_K)
_KTC = np.ascontiguousarray(_KT)
_E = np.array([0, 1, 2, 3, 0, 1, 2, 3])


class Evaluator:
    """F = rho sum T + J + P (P from planner.penalties with `spec`) and dF/d(p, T, start, end)."""

    def __init__(self, m: int, spec, rho: float, compiled: bool | None = None):
        self.m, self.spec, self.rho = m, spec, rho
        kernel = compiled_kernel() if compiled is None or compiled else None
        self._kernel = kernel
        self.compiled = kernel is not None
        if self.compiled:
            B, wq = basis(spec.K)
            self._B, self._wq = np.ascontiguousarray(B), np.ascontiguousarray(wq)
            self._lim = np.array([spec.v_h, spec.v_up, spec.v_down, spec.a_h, spec.a_up, spec.a_down, spec.jerk])
        if m > 1:
            self.n = 3 * (m - 1)
            self.band_idx, self.band_src = _layout(m)[:2]

    def gradient(self, p, T, start, end):
        """(F, dp (m+1, 3), dT (m,), dstart (3, 3), dend (3, 3)): the compiled loop if available."""
        if self.compiled:
            return self._kernel.evaluate(p, T, start, end, self.spec, self._lim, self._B, self._wq, self.rho)
        return self(p, T, start, end)[:5]

    def solve(self, p, T, start, end):
        """Hermite data U (8, 3, m) of the min-snap solution and the Cholesky factor (or None)."""
        m = self.m
        T2 = T * T
        Tp = np.empty((8, m))
        Tp[0] = Tp[4] = 1.0
        Tp[1] = Tp[5] = T
        Tp[2] = Tp[6] = T2
        Tp[3] = Tp[7] = T2 * T
        U = np.empty((8, 3, m))
        U[0] = p[:-1].T
        U[4] = p[1:].T
        if m == 1:
            U[1:4, :, 0] = start * Tp[1:4, :1]
            U[5:8, :, 0] = end * Tp[5:8, :1]
            return U, Tp, None, None
        n = self.n
        iT7 = T ** -7.0
        Tf = Tp[_FREE] * np.sqrt(iT7)                                # (6, m)
        blocks = 2.0 * _KFF[None] * (Tf.T[:, :, None] * Tf.T[:, None, :])
        band = np.bincount(self.band_idx, blocks.ravel()[self.band_src], minlength=6 * n).reshape(6, n)
        s = 1.0 / np.sqrt(band[5])
        band *= s[None, :]
        for k in range(max(0, 6 - n), 6):
            band[k, 5 - k:] *= s[: n - 5 + k]
        c, info = dpbtrf(band, lower=0, overwrite_ab=1)
        if info != 0:
            raise ArithmeticError(f"the min-snap system is not positive definite (LAPACK info {info})")
        # right-hand side -f_x at x = 0, per segment on its free rows (6, 3, m)
        w = -2.0 * (Tp[_FREE] * iT7)                                   # (6, m)
        r = w[:, None, :] * (_KF0[:, None, None] * U[0][None] + _KF4[:, None, None] * U[4][None])
        r[:, :, 0] += w[:, :1] * (_KFS @ (start * Tp[1:4, :1]))
        r[:, :, -1] += w[:, -1:] * (_KFE @ (end * Tp[5:8, -1:]))
        rhs = r[3:, :, :-1] + r[:3, :, 1:]                             # (3, 3 axes, m-1) per knot
        b = (rhs.transpose(2, 0, 1).reshape(n, 3)) * s[:, None]
        x, info = dpbtrs(c, b, lower=0)
        X = (x * s[:, None]).reshape(m - 1, 3, 3).transpose(1, 2, 0)   # (state, axis, knot 1..m-1)
        U[1:4, :, 0] = start * Tp[1:4, :1]
        U[1:4, :, 1:] = X * Tp[1:4, None, 1:]
        U[5:8, :, :-1] = X * Tp[5:8, None, :-1]
        U[5:8, :, -1] = end * Tp[5:8, -1:]
        return U, Tp, c, s

    def __call__(self, p, T, start, end):
        """(F, dp (m+1, 3), dT (m,), dstart (3, 3), dend (3, 3), A (8, 3 m) coefficients)."""
        m = self.m
        U, Tp, c, s = self.solve(p, T, start, end)
        U2 = U.reshape(8, 3 * m)
        A = _HM @ U2
        iT7 = T ** -7.0
        QA = _QC @ A
        per = (A * QA).reshape(8, 3, m).sum((0, 1))
        J = float(per @ iT7)
        P, gPa, gPT = penalty_terms_flat(A, T, self.spec)
        F = self.rho * T.sum() + J + P
        g_a = (QA.reshape(8, 3, m) * (2.0 * iT7)).reshape(8, 3 * m) + gPa
        g_T = gPT + self.rho - 7.0 * per * iT7 / T
        # chain rule through the solve (planner.adjoint.chain in this layout)
        g_u = (_HT @ g_a).reshape(8, 3, m)
        Z = U / Tp[:, None, :]
        T2 = T * T
        dTp = np.empty((8, m))
        dTp[0] = dTp[4] = 0.0
        dTp[1] = dTp[5] = 1.0
        dTp[2] = dTp[6] = 2.0 * T
        dTp[3] = dTp[7] = 3.0 * T2
        dT = g_T + ((g_u * Z).sum(1) * dTp).sum(0)
        g_z = g_u * Tp[:, None, :]
        dp = np.zeros((m + 1, 3))
        dp[:-1] += g_z[0].T
        dp[1:] += g_z[4].T
        if m == 1:
            return F, dp, dT, g_z[1:4, :, 0].copy(), g_z[5:8, :, 0].copy(), A
        n = self.n
        gx = g_z[5:8, :, :-1] + g_z[1:4, :, 1:]                       # (3, 3 axes, m-1)
        b = gx.transpose(2, 0, 1).reshape(n, 3) * s[:, None]
        lam, info = dpbtrs(c, b, lower=0)
        lam = (lam * s[:, None]).reshape(m - 1, 3, 3).transpose(1, 2, 0)
        Lam = np.zeros((8, 3, m))
        Lam[1:4, :, 1:] = lam
        Lam[5:8, :, :-1] = lam
        TL = (Lam * Tp[:, None, :]).reshape(8, 3 * m)
        KTu = (_KTC @ U2).reshape(8, 3, m)
        dT -= 2.0 * iT7 / T * (TL.reshape(8, 3, m) * KTu).sum((0, 1))
        ML = (2.0 * iT7) * Tp[:, None, :] * (_KC @ TL).reshape(8, 3, m)
        dp[:-1] -= ML[0].T
        dp[1:] -= ML[4].T
        return F, dp, dT, g_z[1:4, :, 0] - ML[1:4, :, 0], g_z[5:8, :, -1] - ML[5:8, :, -1], A
