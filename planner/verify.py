"""Checks of a planned trajectory that hold at every instant, not only at the optimiser's samples.

Limits are exact: peaks of the polynomials from the roots of their derivatives
(Trajectory.peak_norm for the horizontal norm and jerk, Trajectory.axis_extremes for signed
vertical speed and acceleration).

The corridor is certified with a Lipschitz bound. The allowed set is the union of the capsules
of radius c around the drawn segments near a piece and the acceptance spheres at their ends;
g(p) = min(capsule distance - c, sphere distance - r) is 1-Lipschitz in p, so along the path
g(t) is Lipschitz with constant max|v|. Sampling every h seconds,
    max_t g(t) <= max_samples g + max|v| h / 2,
and the plan is certified when that bound is <= 0.
"""
from __future__ import annotations

import numpy as np

from .trajectory import Trajectory

LIMIT_NAMES = ("v_horizontal", "v_up", "v_down", "a_horizontal", "a_up", "a_down", "jerk")
LIMIT_ORDER = dict(v_horizontal=1, v_up=1, v_down=1, a_horizontal=2, a_up=2, a_down=2, jerk=3)


def limit_peaks(traj: Trajectory) -> dict[str, float]:
    """Exact peaks: horizontal speed/accel norm, climb/descent speed, upward/downward accel (NED), jerk norm."""
    vz_lo, vz_hi = traj.axis_extremes(1, 2)
    az_lo, az_hi = traj.axis_extremes(2, 2)
    return dict(v_horizontal=traj.peak_norm(1, (0, 1)), v_up=max(0.0, -vz_lo), v_down=max(0.0, vz_hi),
                a_horizontal=traj.peak_norm(2, (0, 1)), a_up=max(0.0, -az_lo), a_down=max(0.0, az_hi),
                jerk=traj.peak_norm(3))


def time_factor(peaks: dict[str, float], limits) -> float:
    """The one time factor eta that makes the binding limit exactly active on a rest-to-rest
    path (speed scales 1/eta, acceleration 1/eta^2, jerk 1/eta^3)."""
    return max((peaks[k] / getattr(limits, k)) ** (1.0 / LIMIT_ORDER[k]) for k in LIMIT_NAMES)


def speed_bound(peaks: dict[str, float]) -> float:
    """An upper bound on |v| from the exact horizontal and vertical peaks (a Lipschitz constant)."""
    return float(np.hypot(peaks["v_horizontal"], max(peaks["v_up"], peaks["v_down"])))


def corridor_check(traj: Trajectory, piece_sets, corridor: float, *, vmax: float | None = None,
                   lipschitz_m: float = 0.05):
    """(bound, deviation): bound = certified max over all t of the allowed-set violation g
    (<= 0: inside everywhere); deviation = largest distance from the local drawn segments at
    samples outside every acceptance sphere, plus the same Lipschitz slack (metres).

    piece_sets: (seg_a (m, S, 3), seg_b, ball_c (m, B, 3), ball_r (m, B)) per piece. vmax: a
    bound on the speed (default: the exact peak). Each piece is sampled at both ends and
    uniformly in between, so that vmax h / 2 <= lipschitz_m.
    """
    seg_a, seg_b, ball_c, ball_r = piece_sets
    vmax = traj.max_speed if vmax is None else vmax
    T = traj.durations
    n = np.maximum(1, np.ceil(T * vmax / (2.0 * lipschitz_m))).astype(int)   # intervals per piece
    slack = float(vmax * np.max(T / n) / 2.0)
    idx = np.repeat(np.arange(len(T)), n + 1)
    s = (np.arange(idx.size) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)) / np.repeat(n, n + 1)
    c = traj.coefficients[idx]                                     # (Ns, 8, 3) normalised
    p = c[:, 7]
    for k in range(6, -1, -1):                                     # Horner in s
        p = p * s[:, None] + c[:, k]
    p = p.T                                                        # (3, Ns): component first

    def dist_to_segments(A, Bp):
        best = np.full(p.shape[1], np.inf)
        for q in range(A.shape[1]):
            a3, ab = A[idx, q].T, (Bp[idx, q] - A[idx, q]).T
            ap = p - a3
            t = np.clip((ap * ab).sum(0) / np.maximum((ab * ab).sum(0), 1e-300), 0.0, 1.0)
            dv = ap - t * ab
            best = np.minimum(best, np.sqrt((dv * dv).sum(0)))
        return best

    caps = dist_to_segments(seg_a, seg_b)
    balls = np.full(p.shape[1], np.inf)
    for q in range(ball_c.shape[1]):
        bv = p - ball_c[idx, q].T
        balls = np.minimum(balls, np.sqrt((bv * bv).sum(0)) - ball_r[idx, q])
    g = np.minimum(caps - corridor, balls)
    outside = balls > 0
    dev = float(caps[outside].max()) + slack if outside.any() else 0.0
    return float(g.max()) + slack, dev
