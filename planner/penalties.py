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


@lru_cache(maxsize=16)
def _basis_flat(K: int):
    """basis(K) as one contiguous (4 (K+1), 8) matrix and its transpose."""
    B, _ = basis(K)
    Bf = np.ascontiguousarray(B.reshape(-1, ORDER))
    return Bf, np.ascontiguousarray(Bf.T)


def penalty_terms(a: np.ndarray, T: np.ndarray, spec: PenaltySpec):
    """(P, dP/da (m, 8, 3), dP/dT at fixed a (m,)) for normalised coefficients a (m, 8, 3).

    Arrays are laid out (derivative, sample, axis, piece), so that every norm is a few
    elementwise operations on contiguous (K+1, m) rows rather than reductions over an axis of 3,
    and the maps from and to the coefficients are one matrix product each with no transposes of
    the sample arrays; the seven kinematic constraints are stacked and cubed at once."""
    m = a.shape[0]
    P, g_a, g_T = penalty_terms_flat(a.transpose(1, 2, 0).reshape(ORDER, 3 * m), T, spec)
    return P, g_a.reshape(ORDER, 3, m).transpose(2, 0, 1), g_T


def penalty_terms_flat(A: np.ndarray, T: np.ndarray, spec: PenaltySpec):
    """penalty_terms for coefficients laid out (8, 3 m): A[k, d m + i] = a[i, k, d]; the
    partial in the coefficients comes back in the same layout."""
    _, wq = basis(spec.K)
    Bf, BfT = _basis_flat(spec.K)
    m, L = T.shape[0], spec.K + 1
    X = (Bf @ A).reshape(4, L, 3, m)
    iT = 1.0 / T
    iT2 = iT * iT
    iT3 = iT2 * iT
    p = X[0]
    v = X[1] * iT                                                  # (L, 3, m) in real time
    ac = X[2] * iT2
    jk = X[3] * iT3
    H, DN, UP = spec.v_h, spec.v_down, spec.v_up
    AH, ADN, AUP, JL = spec.a_h, spec.a_down, spec.a_up, spec.jerk
    g = np.empty((7, L, m))
    vx, vy, vz = v[:, 0], v[:, 1], v[:, 2]
    ax, ay, az = ac[:, 0], ac[:, 1], ac[:, 2]
    np.multiply(vx * vx + vy * vy, 1.0 / H ** 2, out=g[0])
    np.multiply(vz, 1.0 / DN, out=g[1])
    np.multiply(vz, -1.0 / UP, out=g[2])
    np.multiply(ax * ax + ay * ay, 1.0 / AH ** 2, out=g[3])
    np.multiply(az, 1.0 / ADN, out=g[4])
    np.multiply(az, -1.0 / AUP, out=g[5])
    np.multiply((jk * jk).sum(1), 1.0 / JL ** 2, out=g[6])
    g -= 1.0
    np.maximum(g, 0.0, out=g)
    wk = spec.w_kin
    gg = g * g
    phi = (gg * g).sum(0) * wk                                     # (L, m)
    dt = wq[:, None] * T                                           # quadrature weights in seconds
    Gf = np.zeros((4, L, 3, m))                                    # dP/d(p, v, acc, jerk), then in s
    gg *= 3.0 * wk
    if gg.any():
        dh = gg[0] * (2.0 / H ** 2)
        Gf[1, :, 0] = dh * vx
        Gf[1, :, 1] = dh * vy
        Gf[1, :, 2] = gg[1] * (1.0 / DN) - gg[2] * (1.0 / UP)
        dh = gg[3] * (2.0 / AH ** 2)
        Gf[2, :, 0] = dh * ax
        Gf[2, :, 1] = dh * ay
        Gf[2, :, 2] = gg[4] * (1.0 / ADN) - gg[5] * (1.0 / AUP)
        np.multiply((gg[6] * (2.0 / JL ** 2))[:, None], jk, out=Gf[3])
        chainT = ((Gf[1] * v).sum(1) + 2.0 * (Gf[2] * ac).sum(1) + 3.0 * (Gf[3] * jk).sum(1)) * iT
        g_T = -(chainT * dt).sum(0)
    else:
        g_T = np.zeros(m)

    # corridor: g = min(capsule distance - c, distance to either sphere centre - r), in units of
    # c; the gradient only where g > 0 (few samples once the path is inside)
    U, Ls, sa, sb, ra, rb = _geometry(spec)
    ap = p - sa                                                    # (L, 3, m)
    t = (ap * U).sum(1)
    np.clip(t, 0.0, Ls, out=t)
    dv = ap - t[:, None] * U
    bv = p - sb
    nd = np.sqrt((dv * dv).sum(1))
    na = np.sqrt((ap * ap).sum(1))
    nb = np.sqrt((bv * bv).sum(1))
    gc = nd - spec.corridor
    ga_ = na - ra
    gb = nb - rb
    gm = np.minimum(gc, np.minimum(ga_, gb))
    act = np.flatnonzero(gm > 0.0)
    if act.size:
        li, pi = np.divmod(act, m)
        gmv = gm.ravel()[act]
        ga = gmv / spec.corridor
        gs = 3.0 * spec.w_cor * ga * ga / spec.corridor
        phi.ravel()[act] += spec.w_cor * ga ** 3
        which = np.where(gc.ravel()[act] == gmv, 0, np.where(ga_.ravel()[act] == gmv, 1, 2))
        w0, w1 = (which == 0)[:, None], (which == 1)[:, None]
        vec = np.where(w0, dv[li, :, pi] / np.maximum(nd.ravel()[act], 1e-12)[:, None],
                       np.where(w1, ap[li, :, pi] / np.maximum(na.ravel()[act], 1e-12)[:, None],
                                bv[li, :, pi] / np.maximum(nb.ravel()[act], 1e-12)[:, None]))
        Gf[0, li, :, pi] = gs[:, None] * vec

    P = float((phi * dt).sum())
    g_T += (phi * wq[:, None]).sum(0)
    # back to the normalised coefficients: v = q1 / T, acc = q2 / T^2, jerk = q3 / T^3
    Gf[0] *= dt[:, None]
    Gf[1] *= (dt * iT)[:, None]
    Gf[2] *= (dt * iT2)[:, None]
    Gf[3] *= (dt * iT3)[:, None]
    return P, BfT @ Gf.reshape(4 * L, 3 * m), g_T


def _geometry(spec: PenaltySpec):
    """Per-piece segment geometry in the (axis, piece) layout, computed once per spec."""
    geo = spec.__dict__.get("_geo")
    if geo is None:
        U, Ls = spec.unit
        geo = (np.ascontiguousarray(U.T), Ls, np.ascontiguousarray(spec.seg_a.T), np.ascontiguousarray(spec.seg_b.T),
               np.ascontiguousarray(spec.ball_r[:, 0]), np.ascontiguousarray(spec.ball_r[:, 1]))
        object.__setattr__(spec, "_geo", geo)
    return geo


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
    """Per piece, the time factor (as planner.verify.time_factor) from its sampled peaks
    (planner.fasteval.piece_factors: the same numbers in one compiled pass)."""
    q = _derivatives(a, K)
    iT = (1.0 / T)[:, None]
    v, ac, jk = q[1] * iT, q[2] * iT ** 2, q[3] * iT ** 3
    f = np.sqrt(v[0] ** 2 + v[1] ** 2).max(1) / limits.v_horizontal
    f = np.maximum(f, np.maximum((-v[2]).max(1) / limits.v_up, v[2].max(1) / limits.v_down))
    f2 = np.maximum(np.sqrt(ac[0] ** 2 + ac[1] ** 2).max(1) / limits.a_horizontal,
                    np.maximum((-ac[2]).max(1) / limits.a_up, ac[2].max(1) / limits.a_down))
    f3 = np.sqrt((jk * jk).sum(0)).max(1) / limits.jerk
    return np.maximum(f, np.maximum(np.sqrt(np.maximum(f2, 0.0)), np.cbrt(np.maximum(f3, 0.0))))
