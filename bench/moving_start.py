"""Re-plans from a moving start (go-to, new upload, resume): flight time and planning time by
start and stopping rule, against the 100-iteration plan from the learned start in the same run.

    OPENBLAS_NUM_THREADS=1 python bench/moving_start.py [--cases 24] [--seed 11] [--go-to]

Cases: random legs of 4-8 waypoints (up to 15 m apart, nearly level), a start velocity of 1-4 m/s
along the first segment and up to 0.5 m/s^2 of acceleration; planner.plan_leg's default limits.
--go-to: the start velocity in any horizontal direction instead (a "go to waypoint" while flying
elsewhere), up to 1.5 m/s^2. Columns: T vs the reference (median, max), planning ms p50, L-BFGS
iterations p50 / max, and the legs whose verification re-solved (corridor or limits) or fell
back to stopping at every waypoint.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]  # bench/planner.py shadows planner
sys.path.insert(0, os.path.dirname(_here))
import numpy as np  # noqa: E402

import planner  # noqa: E402

RULES = [("cap 100, no stop", dict(max_iter=100, conv_tol=0.0)), ("default stop", dict(max_iter=100)),
         ("stop 1e-3", dict(max_iter=100, conv_tol=1e-3)), ("stop 3e-3", dict(max_iter=100, conv_tol=3e-3)),
         ("cap 30, no stop", dict(max_iter=30, conv_tol=0.0))]


def cases(n: int, seed: int, go_to: bool = False):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        m = int(rng.integers(4, 9))
        W = np.cumsum(rng.uniform(-15, 15, (m, 3)) * [1, 1, 0.1], axis=0)
        d = W[1] - W[0]
        d[2] = 0.0
        if np.linalg.norm(d) < 1.0:
            continue
        if go_to:
            phi = rng.uniform(-np.pi, np.pi)
            v0 = np.array([np.cos(phi), np.sin(phi), 0.0]) * rng.uniform(1, 4)
            a0 = rng.uniform(-1.5, 1.5, 3) * [1, 1, 0.1]
        else:
            v0 = d / np.linalg.norm(d) * rng.uniform(1, 4)
            a0 = rng.uniform(-0.5, 0.5, 3) * [1, 1, 0.2]
        out.append((W, v0, a0))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=24)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--go-to", action="store_true", help="start velocities in any direction")
    args = ap.parse_args(argv)
    legs = cases(args.cases, args.seed, args.go_to)
    for start in ("learned", None):   # load the model and the compiled kernels before timing
        planner.plan_leg(legs[0][0], start_velocity=legs[0][1], start_acceleration=legs[0][2], start=start)
    rows = {}
    for name, kw in RULES:
        for start in ("learned", None):
            T, ms, it, fixed = [], [], [], [0, 0]
            for W, v0, a0 in legs:
                t0 = time.perf_counter()
                tr = planner.plan_leg(W, start_velocity=v0, start_acceleration=a0, start=start, **kw)
                ms.append((time.perf_counter() - t0) * 1e3)
                T.append(tr.total_time)
                it.append(tr.report.iterations)
                fixed[0] += any("re-solved" in x for x in tr.report.repairs)
                fixed[1] += any("every waypoint" in x for x in tr.report.repairs)
            rows[(name, start or "hand-made")] = (np.array(T), np.array(ms), np.array(it), fixed)
    ref = rows[(RULES[0][0], "learned")][0]
    kind = "go-to (velocity in any direction)" if args.go_to else "along the first segment"
    print(f"{len(legs)} moving-start legs, {kind}; reference: {RULES[0][0]}, learned start\n")
    print("| rule | start | T vs ref median | max | ms p50 | iterations p50 | max | re-solved | stopped everywhere |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for (name, start), (T, ms, it, fixed) in rows.items():
        r = (T / ref - 1) * 100
        print(f"| {name} | {start} | {np.median(r):+.2f} % | {r.max():+.2f} % | {np.median(ms):.1f} | "
              f"{np.median(it):.0f} | {it.max():.0f} | {fixed[0]} | {fixed[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
