"""The time fit of a plan from a moving start (a re-plan in flight: go-to, new upload, resume).

    OPENBLAS_NUM_THREADS=1 python bench/handover_fit.py [--cases 200] [--seed 7]

planner.timeopt._fit_limits scales a sub-leg's piece times until its binding limit is active
(the vehicle's velocity and acceleration at the start kept), ending in the band
0.995 < eta <= 1 of the time factor. It runs a secant on log eta against log total inside the
bracket it has seen. The reference, timed in the same run on the same cases: bisection in log
total on the same evaluation to the same band (what a plain root-bracketing method costs).
Each evaluation is one banded solve and one exact peak search, so the solves are the cost.
Cases: random sub-legs of 3-11 waypoints, a start velocity of up to 3 m/s horizontal and an
acceleration of up to 1 m/s^2, piece times from 2-8 m/s on the drawn lines; PX4's default
mission limits.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]  # bench/planner.py shadows planner
sys.path.insert(0, os.path.dirname(_here))
import numpy as np  # noqa: E402

import planner.timeopt as T  # noqa: E402
from planner import LegLimits  # noqa: E402
from planner.verify import limit_peaks, time_factor  # noqa: E402

BAND = T.FIT_BAND                # the planner's band, for the reference too


def cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        m = int(rng.integers(3, 12))
        W = np.cumsum(rng.uniform(-15, 15, (m, 3)) * [1, 1, 0.2], axis=0)
        st = np.zeros((3, 3))
        st[0] = rng.uniform(-3, 3, 3) * [1, 1, 0.2]
        st[1] = rng.uniform(-1, 1, 3) * [1, 1, 0.3]
        dur = np.linalg.norm(np.diff(W, axis=0), axis=1) / rng.uniform(2, 8)
        try:
            out.append(T._trajectory(W, dur, st))
        except (ArithmeticError, ValueError):
            continue
    return out


def bisection(traj, lim):
    """Reference: bisection in log total between a stretch of 1/4 and 4 to the same band."""
    solves = 0

    def at(total):
        nonlocal solves
        solves += 1
        st, en = traj.start.copy(), traj.end.copy()
        st[2] *= total ** -3.0
        en[2] *= total ** -3.0
        out = T._trajectory(traj.waypoints, traj.durations * total, st, en)
        pk = limit_peaks(out)
        return out, pk, time_factor(pk, lim)

    lo, hi = math.log(0.25), math.log(4.0)
    best = None
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        out, pk, eta = at(math.exp(mid))
        if eta > BAND[1]:
            lo = mid
        else:
            hi, best = mid, (out, pk)
            if eta > BAND[0]:
                break
        if hi - lo < 1e-9:
            break
    return (best if best is not None else (out, pk)), solves


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    lim = LegLimits()
    trajs = cases(args.cases, args.seed)
    real = T.limit_peaks
    rows = {}
    for name in ("secant (planner)", "bisection (reference)"):
        solves, ms, totals, feasible = [], [], [], []
        for tr in trajs:
            count = [0]

            def counted(x, count=count):
                count[0] += 1
                return real(x)
            t0 = time.perf_counter()
            if name.startswith("secant"):
                T.limit_peaks = counted
                try:
                    out, pk = T._fit_limits(tr, lim)
                finally:
                    T.limit_peaks = real
                n = count[0]
            else:
                (out, pk), n = bisection(tr, lim)
            ms.append((time.perf_counter() - t0) * 1e3)
            solves.append(n)
            totals.append(out.total_time)
            feasible.append(time_factor(pk, lim) <= BAND[1] + 1e-9)
        rows[name] = (np.array(solves), np.array(ms), np.array(totals), np.array(feasible))
    ref_tot = rows["bisection (reference)"][2]
    both = rows["bisection (reference)"][3] & rows["secant (planner)"][3]   # T compared where both fit
    print(f"{len(trajs)} moving-start sub-legs, PX4 default limits, one thread")
    print(f"{'method':24s} {'solves mean':>11s} {'p50':>5s} {'max':>5s} {'ms mean':>8s} {'ms p50':>7s} "
          f"{'feasible':>9s} {'T / reference where both fit (min, median, max)':>48s}")
    for name, (s, ms, tot, feas) in rows.items():
        r = tot[both] / ref_tot[both]
        print(f"{name:24s} {s.mean():11.1f} {np.median(s):5.0f} {s.max():5d} {ms.mean():8.2f} {np.median(ms):7.2f} "
              f"{feas.sum():5d}/{len(trajs):<3d} {r.min():25.4f} {np.median(r):10.4f} {r.max():10.4f}")
    print("(the rest start in a state that no stretch up to 4x brings within the limits: the caller repairs them)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
