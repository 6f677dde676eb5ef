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
    """Limits (positive floats, as used in the optimisation) and each piece's allowed region."""

    v_h: float
    v_up: float
    v_down: float
    a_h: float
    a_up: float
    a_down: float
    jerk: float
    seg_a: np.ndarray      # (m, S, 3): start of the S drawn segments a piece may be near
    seg_b: np.ndarray      # (m, S, 3)
    ball_c: np.ndarray     # (m, 2, 3): acceptance spheres at the ends of the piece's own segment
    ball_r: np.ndarray     # (m, 2)
    corridor: float
    w_kin: float
    w_cor: float
    K: int = 12


def _cubic(g):
    gp = np.maximum(g, 0.0)
    return gp ** 3, 3.0 * gp * gp


def corridor_violation(p: np.ndarray, seg_a, seg_b, ball_c, ball_r, corridor):
    """g(p) = min(distance to any capsule - c, distance to any sphere centre - r), in metres, and
    dg/dp. g is 1-Lipschitz in p (a minimum of distances), which planner.verify relies on.
    p: (m, L, 3); seg_*: (m, S, 3); ball_c: (m, B, 3); ball_r: (m, B)."""
    ab = seg_b - seg_a                                                    # (m, S, 3)
    ab2 = np.maximum((ab * ab).sum(-1), 1e-300)
    ap = p[:, :, None, :] - seg_a[:, None]                                # (m, L, S, 3)
    t = np.clip((ap * ab[:, None]).sum(-1) / ab2[:, None], 0.0, 1.0)
    dv = ap - t[..., None] * ab[:, None]
    dc = np.sqrt((dv * dv).sum(-1)) - corridor                            # (m, L, S)
    bv = p[:, :, None, :] - ball_c[:, None]                               # (m, L, B, 3)
    db = np.sqrt((bv * bv).sum(-1)) - ball_r[:, None]
    allg = np.concatenate([dc, db], axis=2)
    vecs = np.concatenate([dv, bv], axis=2)
    k = np.argmin(allg, axis=2)
    g = np.take_along_axis(allg, k[..., None], 2)[..., 0]
    vec = np.take_along_axis(vecs, k[..., None, None], 2)[:, :, 0]
    nrm = np.sqrt((vec * vec).sum(-1, keepdims=True))
    return g, vec / np.maximum(nrm, 1e-12)


def penalty_terms(a: np.ndarray, T: np.ndarray, spec: PenaltySpec):
    """(P, dP/da (m, 8, 3), dP/dT at fixed a (m,)) for normalised coefficients a (m, 8, 3)."""
    B, wq = basis(spec.K)
    q = np.matmul(B[:, None], a[None])                  # (4, m, L, 3): d^k/ds^k
    Ti = T[:, None, None]
    p, v, ac, jk = q[0], q[1] / Ti, q[2] / Ti ** 2, q[3] / Ti ** 3
    phi = np.zeros(p.shape[:2])
    gp, gv, ga, gj = (np.zeros_like(p) for _ in range(4))
    wk = spec.w_kin

    def add(g, dgd, target, wt):
        f, df = _cubic(g)
        phi[...] += wt * f
        target += (wt * df)[..., None] * dgd

    # speed and acceleration: horizontal norm, then signed vertical
    for x, H, UP, DN, tgt in ((v, spec.v_h, spec.v_up, spec.v_down, gv), (ac, spec.a_h, spec.a_up, spec.a_down, ga)):
        h2 = x[..., 0] ** 2 + x[..., 1] ** 2
        d = np.zeros_like(x)
        d[..., :2] = 2.0 * x[..., :2] / H ** 2
        add(h2 / H ** 2 - 1.0, d, tgt, wk)
        ez = np.zeros_like(x); ez[..., 2] = 1.0
        add(x[..., 2] / DN - 1.0, ez / DN, tgt, wk)
        add(-x[..., 2] / UP - 1.0, -ez / UP, tgt, wk)
    add((jk * jk).sum(-1) / spec.jerk ** 2 - 1.0, 2.0 * jk / spec.jerk ** 2, gj, wk)
    g, dg = corridor_violation(p, spec.seg_a, spec.seg_b, spec.ball_c, spec.ball_r, spec.corridor)
    add(g / spec.corridor, dg / spec.corridor, gp, spec.w_cor)

    dt = T[:, None] * wq[None, :]                        # quadrature weights in seconds
    P = float((phi * dt).sum())
    # back to the normalised coefficients: v = q1 / T, acc = q2 / T^2, jerk = q3 / T^3
    Tm = T[:, None, None]
    G = np.stack([gp * dt[..., None], gv * (dt[..., None] / Tm), ga * (dt[..., None] / Tm ** 2),
                  gj * (dt[..., None] / Tm ** 3)])
    g_a = np.matmul(B.transpose(0, 2, 1)[:, None], G).sum(axis=0)
    chainT = -((gv * v).sum(-1) + 2.0 * (ga * ac).sum(-1) + 3.0 * (gj * jk).sum(-1)) / T[:, None]
    g_T = (phi * wq[None, :]).sum(1) + (chainT * dt).sum(1)
    return P, g_a, g_T
