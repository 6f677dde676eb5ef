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

from .penalties import corridor_violation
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


def corridor_check(traj: Trajectory, piece_sets, corridor: float, *, lipschitz_m: float = 0.02):
    """(bound, deviation): bound = certified max of g over all t (<= 0: inside everywhere);
    deviation = largest distance from the local drawn segments at samples outside every acceptance
    sphere, plus the same Lipschitz slack (metres).

    piece_sets: (seg_a (m, S, 3), seg_b, ball_c (m, B, 3), ball_r (m, B)) per piece.
    The spacing h is chosen so that max|v| h / 2 <= lipschitz_m.
    """
    seg_a, seg_b, ball_c, ball_r = piece_sets
    vmax = traj.max_speed
    T = float(traj.breaks[-1])  # not durations.sum(): PPoly is NaN past its last break
    h = 2.0 * lipschitz_m / vmax if vmax > 0 else T
    n = int(np.ceil(T / h)) + 1
    t = np.unique(np.concatenate([np.linspace(0.0, T, n), traj.breaks]))
    slack = vmax * (T / (n - 1) if n > 1 else 0.0) / 2.0
    # a break belongs to both pieces: checking it against the later one is enough (it is also
    # the earlier piece's end, whose sets it shares through its end sphere)
    idx = np.clip(np.searchsorted(traj.breaks, t, side="right") - 1, 0, len(traj.durations) - 1)
    p = traj.ppoly(np.clip(t, 0.0, T))[:, None, :]
    g, _ = corridor_violation(p, seg_a[idx], seg_b[idx], ball_c[idx], ball_r[idx], corridor)
    g = g[:, 0]
    # distance to the capsules alone, where outside every sphere
    g_caps, _ = corridor_violation(p, seg_a[idx], seg_b[idx], ball_c[idx][:, :0], ball_r[idx][:, :0], 0.0)
    outside = (np.linalg.norm(p[:, 0, None, :] - ball_c[idx], axis=-1) > ball_r[idx]).all(axis=1)
    dev = float(g_caps[:, 0][outside].max()) + slack if outside.any() else 0.0
    return float(g.max()) + slack, dev
