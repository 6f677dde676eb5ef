"""A straight-ahead stop from a moving state: the first piece of a hand-over from a moving start.

One min-snap piece from (p0, v0, a0), with zero jerk at the start, to rest at p0 + v0 T / 2 (the
distance a linear slow-down covers). T climbs a ladder, x `growth` per rung from
max(0.5, 2 |v0| / a_ref), until `peak_ratio(traj) <= 1`; with `bisections` it is then bisected
between the last rung over the limits and the first within them. plan_leg's moving start uses
it (its fallback's first piece, and the room a start sphere needs) and so does the companion's
hand-over to a new plan, each with its own limits: hence the ratio function.
"""
from __future__ import annotations

import numpy as np

from .minsnap import cost_from_coefficients
from .fasteval import coefficients
from .trajectory import Trajectory


def brake_to_rest(p0, v0, a0, peak_ratio, a_ref: float, *, growth: float = 1.25, bisections: int = 0,
                  rungs: int = 40) -> Trajectory:
    """The brake (see the module); peak_ratio(traj) -> the largest peak / limit (<= 1: within).
    Raises ValueError when no rung within `rungs` keeps the limits."""
    p0, v0, a0 = (np.asarray(x, float).reshape(3) for x in (p0, v0, a0))
    start = np.zeros((3, 3))
    start[0], start[1] = v0, a0

    def solve(T):
        p1 = p0 + v0 * T / 2.0
        if np.linalg.norm(p1 - p0) < 1e-3:  # only an acceleration to cancel: stop a few cm ahead
            p1 = p0 + a0 / (np.linalg.norm(a0) + 1e-12) * 0.01
        w, dur = np.array([p0, p1]), np.array([T])
        with np.errstate(all="ignore"):
            a = coefficients(w, dur, start, np.zeros((3, 3)))
            traj = Trajectory(w, dur, a, start.copy(), np.zeros((3, 3)), cost_from_coefficients(a, dur))
        return traj, peak_ratio(traj)

    T, lo, best = max(0.5, 2.0 * float(np.linalg.norm(v0)) / a_ref), None, None
    for _ in range(rungs):
        traj, r = solve(T)
        if r <= 1.0:
            best = (T, traj)
            break
        lo, T = T, T * growth
    if best is None:
        raise ValueError("the vehicle cannot come to rest within the limits from this start state; "
                         "start the plan from a state a little inside the limits.")
    if lo is not None:
        a, b = lo, best[0]
        for _ in range(bisections):
            mid = 0.5 * (a + b)
            traj, r = solve(mid)
            if r <= 1.0:
                b, best = mid, (mid, traj)
            else:
                a = mid
    return best[1]
