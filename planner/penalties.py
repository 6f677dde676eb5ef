"""Constraint penalties integrated along each piece, with their partials in the coefficients.

As in GCOPTER (Wang et al. 2022), every constraint g(t) <= 0 (normalised so that g = 0 at the
limit) contributes w * int max(0, g)^3 dt, approximated per piece by the trapezoid rule on
K + 1 equally spaced instants. The cube keeps the penalty C^2, so L-BFGS sees a smooth
objective. Constraints (NED, z down):
  horizontal speed |v_xy| <= v_h, climb -v_z <= v_up, descent v_z <= v_down,
  horizontal accel |a_xy| <= a_h, upward -a_z <= a_up, downward a_z <= a_down, jerk |j| <= j_max,
  corridor: the point lies in the union of the capsules of radius c around the drawn segments
  near the piece, or in the acceptance spheres at their ends (the corner may be cut there).
The samples only drive the optimisation; planner.verify checks the result exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import factorial

import numpy as np

ORDER = 8


@lru_cache(maxsize=16)
def basis(K: int):
    """(4, K+1, 8): d^k/ds^k s^n at s = j/K, and the trapezoid weights (K+1,) summing to 1."""
    s = np.linspace(0.0, 1.0, K + 1)
    B = np.zeros((4, K + 1, ORDER))
    for k in range(4):
        for n in range(k, ORDER):
            B[k, :, n] = factorial(n) / factorial(n - k) * s ** (n - k)
    w = np.full(K + 1, 1.0 / K)
    w[0] = w[-1] = 0.5 / K
    return B, w


@dataclass(frozen=True)
class PenaltySpec:
    """Limits (positive floats, as used in the optimisation) and each piece's allowed region.

    In the optimisation a piece may use its own drawn segment's capsule and the two acceptance
    spheres at that segment's ends: a subset of what planner.verify allows (which adds the
    neighbouring segments' capsules), so what is optimised is conservative and cheaper."""

    v_h: float
    v_up: float
    v_down: float
    a_h: float
    a_up: float
    a_down: float
    jerk: float
    seg_a: np.ndarray      # (m, 3): start of each piece's drawn segment
    seg_b: np.ndarray      # (m, 3): its end
    ball_r: np.ndarray     # (m, 2): acceptance radii at seg_a and seg_b
    corridor: float
    w_kin: float
    w_cor: float
    K: int = 12

    @property
    def unit(self):
        d = self.seg_b - self.seg_a
        L = np.sqrt((d * d).sum(-1))
        return d / L[:, None], L


def _derivatives(a: np.ndarray, K: int) -> np.ndarray:
    """d^k/ds^k (k = 0..3) of every piece at the K + 1 samples, (4, 3, m, K+1): one GEMM."""
    B, _ = basis(K)
    m = a.shape[0]
    q = (B.reshape(-1, 8) @ a.transpose(1, 0, 2).reshape(8, -1)).reshape(4, K + 1, m, 3)
    return np.ascontiguousarray(q.transpose(0, 3, 2, 1))


def penalty_terms(a: np.ndarray, T: np.ndarray, spec: PenaltySpec):
    """(P, dP/da (m, 8, 3), dP/dT at fixed a (m,)) for normalised coefficients a (m, 8, 3).

    Arrays are laid out component first, (derivative, axis, piece, sample), so that every norm
    is a few elementwise operations on (m, K+1) arrays rather than reductions over an axis of 3;
    the maps from and to the coefficients are one matrix product each."""
    B, wq = basis(spec.K)
    m, L = a.shape[0], spec.K + 1
    x = _derivatives(a, spec.K)                                    # then p, v, acc, jerk in real time
    iT = (1.0 / T)[:, None]
    x[1] *= iT
    x[2] *= iT ** 2
    x[3] *= iT ** 3
    G = np.zeros_like(x)                                           # dphi/d(p, v, acc, jerk)
    phi = np.zeros((m, L))
    wk = spec.w_kin

    def cubic(g, w):
        gp = np.maximum(g, 0.0)
        phi[...] += w * gp ** 3
        return 3.0 * w * gp * gp

    for k, H, UP, DN in ((1, spec.v_h, spec.v_up, spec.v_down), (2, spec.a_h, spec.a_up, spec.a_down)):
        X = x[k]
        d = cubic((X[0] * X[0] + X[1] * X[1]) * (1.0 / H ** 2) - 1.0, wk) * (2.0 / H ** 2)
        G[k, 0] += d * X[0]
        G[k, 1] += d * X[1]
        G[k, 2] += cubic(X[2] * (1.0 / DN) - 1.0, wk) * (1.0 / DN) - cubic(X[2] * (-1.0 / UP) - 1.0, wk) * (1.0 / UP)
    X = x[3]
    G[3] += cubic((X[0] * X[0] + X[1] * X[1] + X[2] * X[2]) * (1.0 / spec.jerk ** 2) - 1.0, wk) \
        * (2.0 / spec.jerk ** 2) * X

    # corridor: g = min(capsule distance - c, distance to either sphere centre - r), in units of
    # c; the gradient only where g > 0 (few samples once the path is inside)
    U, Ls = spec.unit
    ap = x[0] - spec.seg_a.T[:, :, None]                             # (3, m, L)
    t = np.clip(ap[0] * U[:, 0, None] + ap[1] * U[:, 1, None] + ap[2] * U[:, 2, None], 0.0, Ls[:, None])
    dv = ap - t * U.T[:, :, None]
    bv = x[0] - spec.seg_b.T[:, :, None]
    nd, na, nb = (np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) for v in (dv, ap, bv))
    gc, ga_, gb = nd - spec.corridor, na - spec.ball_r[:, :1], nb - spec.ball_r[:, 1:]
    g = np.minimum(gc, np.minimum(ga_, gb))
    act = np.nonzero(g > 0.0)
    if act[0].size:
        ga, gs = g[act] / spec.corridor, 3.0 * spec.w_cor * (g[act] / spec.corridor) ** 2 / spec.corridor
        phi[act] += spec.w_cor * ga ** 3
        which = np.where(gc[act] == g[act], 0, np.where(ga_[act] == g[act], 1, 2))
        vec = np.where(which == 0, dv[:, act[0], act[1]] / np.maximum(nd[act], 1e-12),
                       np.where(which == 1, ap[:, act[0], act[1]] / np.maximum(na[act], 1e-12),
                                bv[:, act[0], act[1]] / np.maximum(nb[act], 1e-12)))
        G[0][:, act[0], act[1]] += gs * vec

    dt = T[:, None] * wq[None, :]                        # quadrature weights in seconds
    P = float((phi * dt).sum())
    # back to the normalised coefficients: v = q1 / T, acc = q2 / T^2, jerk = q3 / T^3
    chainT = -((G[1] * x[1]).sum(0) + 2.0 * (G[2] * x[2]).sum(0) + 3.0 * (G[3] * x[3]).sum(0)) * iT
    g_T = (phi * wq[None, :]).sum(1) + (chainT * dt).sum(1)
    G[0] *= dt
    G[1] *= dt * iT
    G[2] *= dt * iT ** 2
    G[3] *= dt * iT ** 3
    Gf = G.transpose(0, 3, 2, 1).reshape(4 * L, m * 3)              # rows (k, sample), columns (piece, axis)
    g_a = (B.reshape(-1, 8).T @ Gf).reshape(8, m, 3).transpose(1, 0, 2)
    return P, g_a, g_T


def sampled_peaks(a: np.ndarray, T: np.ndarray, K: int = 6) -> dict[str, float]:
    """Peaks at the quadrature samples (not exact: for the initial time scaling only)."""
    q = _derivatives(a, K)
    iT = (1.0 / T)[:, None]
    v, ac, jk = q[1] * iT, q[2] * iT ** 2, q[3] * iT ** 3
    return dict(v_horizontal=float(np.sqrt(v[0] ** 2 + v[1] ** 2).max()), v_up=float(max(0.0, -v[2].min())),
                v_down=float(max(0.0, v[2].max())), a_horizontal=float(np.sqrt(ac[0] ** 2 + ac[1] ** 2).max()),
                a_up=float(max(0.0, -ac[2].min())), a_down=float(max(0.0, ac[2].max())),
                jerk=float(np.sqrt((jk * jk).sum(0)).max()))


def piece_factors(a: np.ndarray, T: np.ndarray, limits, K: int = 6) -> np.ndarray:
    """Per piece, the time factor (as planner.verify.time_factor) from its sampled peaks."""
    q = _derivatives(a, K)
    iT = (1.0 / T)[:, None]
    v, ac, jk = q[1] * iT, q[2] * iT ** 2, q[3] * iT ** 3
    f = np.sqrt(v[0] ** 2 + v[1] ** 2).max(1) / limits.v_horizontal
    f = np.maximum(f, np.maximum((-v[2]).max(1) / limits.v_up, v[2].max(1) / limits.v_down))
    f2 = np.maximum(np.sqrt(ac[0] ** 2 + ac[1] ** 2).max(1) / limits.a_horizontal,
                    np.maximum((-ac[2]).max(1) / limits.a_up, ac[2].max(1) / limits.a_down))
    f3 = np.sqrt((jk * jk).sum(0)).max(1) / limits.jerk
    return np.maximum(f, np.maximum(np.sqrt(np.maximum(f2, 0.0)), np.cbrt(np.maximum(f3, 0.0))))
