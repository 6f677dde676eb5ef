"""Where a FlightPlan is when: dense samples of its path, and when it passes given points.

Everything here reads a plan only through its legs' trajectories, start times and holds
(PlannedLeg.trajectory / t_start / hold_s), so it does not depend on how the planner splits
a route into segments: a point is "passed" at the trajectory's closest approach to it, found
on the samples. Used for the mission's actions (companion.flight.actions) and the geofence
check (companion.flight.fence).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SAMPLE_DT = 0.02   # s: one streamer tick at 50 Hz; 0.2 m of path at 10 m/s


@dataclass
class PlanSamples:
    t: np.ndarray          # (n,) plan time, increasing
    position: np.ndarray   # (n, 3) NED
    leg: np.ndarray        # (n,) index into plan.legs


def sample_plan(plan, dt: float = SAMPLE_DT, t_from: float = 0.0) -> PlanSamples:
    """The plan's positions every `dt` seconds from `t_from`, each leg's end and its hold's end included."""
    ts, ps, ls = [], [], []
    for i, pl in enumerate(plan.legs):
        traj = pl.trajectory
        t0, T = float(pl.t_start), float(traj.total_time)
        end = t0 + T + float(pl.hold_s)
        if end < t_from:
            continue
        tau = np.arange(max(0.0, t_from - t0), T, dt)
        tau = np.append(tau, T)
        pos = np.asarray(traj(tau), float).reshape(len(tau), -1)
        t = t0 + tau
        if pl.hold_s > 0:
            t = np.append(t, end)
            pos = np.vstack([pos, pos[-1]])
        ts.append(t)
        ps.append(pos)
        ls.append(np.full(len(t), i))
    if not ts:
        last = plan.legs[-1]
        p = np.asarray(last.trajectory.waypoints[-1], float).reshape(1, -1)
        return PlanSamples(np.array([plan.total_time]), p, np.array([len(plan.legs) - 1]))
    return PlanSamples(np.concatenate(ts), np.vstack(ps), np.concatenate(ls))


def pass_times(samples: PlanSamples, points: list, radii: list[float], ids: list | None = None) -> list[tuple[float, float]]:
    """(time, closest distance) at which the path passes each point, in order.

    points[k] None: the start (time of the first sample). The search for a point starts
    where the previous one was passed, so a loop that comes back to the same place is
    matched lap by lap: the pass is the first time the path comes within the point's
    radius, at its closest in that visit (the end of the visit if it holds there, as AUTO
    moves on once a hold is over); a point never come within reach of is passed at its
    overall closest after the previous one, and the search for the next point does not move
    on (one skipped point must not push every later action to the end). ids[k] tells points apart: a point with a new
    id at the same place as the previous point (a loop's next lap) is looked for after the
    present visit.
    """
    t, p = samples.t, samples.position
    out: list[tuple[float, float]] = []
    cursor, prev_id = 0, None
    for k, (q, r) in enumerate(zip(points, radii)):
        pid = ids[k] if ids is not None else k
        if q is None:
            out.append((float(t[0]), 0.0))
            prev_id = pid
            continue
        d = np.linalg.norm(p[cursor:] - np.asarray(q, float), axis=1)
        reach = max(float(r), 0.5)
        inside = d <= reach
        start = 0
        same_place = k > 0 and points[k - 1] is not None and np.linalg.norm(np.asarray(points[k - 1]) - q) < 0.1
        if pid != prev_id and same_place and len(inside) and inside[0]:
            leave = np.flatnonzero(~inside)   # still on the previous point's visit: wait for the next visit
            start = int(leave[0]) if len(leave) else len(inside)
        hits = np.flatnonzero(inside[start:])
        if len(hits):
            a = start + int(hits[0])
            after = np.flatnonzero(~inside[a:])
            b = a + (int(after[0]) if len(after) else len(inside) - a)
            seg = d[a:b]
            j = a + int(np.flatnonzero(seg <= seg.min() + 1e-9)[-1])
        else:   # never within reach (a point the plan skips): its closest, without moving the search on
            j = start + int(np.argmin(d[start:])) if start < len(d) else len(d) - 1
            out.append((float(t[cursor + j]), float(d[j])))
            prev_id = pid
            continue
        out.append((float(t[cursor + j]), float(d[j])))
        cursor += j
        prev_id = pid
    return out
