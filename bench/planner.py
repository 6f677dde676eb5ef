"""Planner benchmark: one table of solve / gradient / allocation timings with their references.

    OPENBLAS_NUM_THREADS=1 python bench/planner.py [--quick]

References measured in the same run: the dense KKT solve (N <= 100, numpy), and the C++
MINCO binding `spline-trajectory` when installed (pip install -e .[bench]). Costs are
cross-checked against both. E = (J^(1/7) - J_bgd^(1/7)) / J_bgd^(1/7) * 100 at equal T.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# this file is named like the package it measures: keep its own folder off the import path
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
import planner  # noqa: E402
from planner import allocate, cost_and_gradient, min_snap  # noqa: E402

try:
    import spline_trajectory
except ImportError:  # optional external anchor
    spline_trajectory = None


def median_time(fn, min_time=0.3, max_reps=2000):
    """Median wall time of fn() in seconds over repeated calls (at least 5)."""
    times = []
    start = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < min_time and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def curve(n, rng):
    """A smooth random 3D curve (sum of a few sinusoids), collocated at n random points."""
    s = np.sort(rng.uniform(0, 1, n))
    s[0], s[-1] = 0, 1
    f = rng.uniform(0.5, 3, (3, 3))
    ph = rng.uniform(0, 2 * np.pi, (3, 3))
    amp = rng.uniform(5, 30, (3, 3))
    return np.stack([(amp[d] * np.sin(2 * np.pi * f[d] * s[:, None] + ph[d])).sum(1) for d in range(3)], axis=1)


def lbfgs_reference(w, T, info):
    """The previous optimal allocator, kept here as the reference: L-BFGS on the same objective
    (log J over T softmax(z), exact gradient) from the same starts, no Hessian."""
    from scipy.optimize import minimize

    from planner.allocation import _SimplexObjective, _tvp
    obj = _SimplexObjective(w, T, None, None)
    best, its = None, 0
    for t0 in (_tvp(w, T), np.full(len(w) - 1, T / (len(w) - 1))):
        r = minimize(obj, np.log(t0 / T), jac=True, method="L-BFGS-B",
                     options={"maxiter": 400, "ftol": 1e-13, "gtol": 1e-9, "maxcor": 30})
        its += int(r.nit)
        if best is None or r.fun < best.fun:
            best = r
    info["iterations"] = its
    return obj.durations(best.x)


def err(J, Jb):
    return (J ** (1 / 7) - Jb ** (1 / 7)) / Jb ** (1 / 7) * 100


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer sizes and problems (smoke run)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    from test_planner_minsnap import (
        dense_kkt,  # the independent route used by the tests
    )

    print("## min-snap solve, 3D, rest to rest (median over repeated calls)\n")
    print("| N waypoints | ours µs | ours µs/segment | dense KKT µs | spline-trajectory (C++) µs | cost rel. diff vs refs |")
    print("|---:|---:|---:|---:|---:|---:|")
    sizes = [10, 30, 100, 1000] if args.quick else [10, 30, 100, 1000, 10000]
    for n in sizes:
        w = np.cumsum(rng.normal(size=(n, 3)) * 5, axis=0)
        T = rng.uniform(0.5, 2.0, n - 1)
        ours = median_time(lambda: min_snap(w, T))
        J = min_snap(w, T).cost
        diffs = []
        kkt = "—"
        if n <= 100:
            kkt = f"{median_time(lambda: dense_kkt(w, T), max_reps=200) * 1e6:,.0f}"
            diffs.append(abs(dense_kkt(w, T)[0] / J - 1))
        ext = "not installed"
        if spline_trajectory is not None:
            tp = list(np.concatenate([[0.0], np.cumsum(T)]))
            ext = f"{median_time(lambda: spline_trajectory.SepticSpline3D(tp, w)) * 1e6:,.1f}"
            diffs.append(abs(spline_trajectory.SepticSpline3D(tp, w).energy / J - 1))
        print(f"| {n:,} | {ours * 1e6:,.1f} | {ours * 1e6 / (n - 1):.2f} | {kkt} | {ext} | "
              f"{max(diffs) if diffs else float('nan'):.1e} |")

    print("\n## cost + exact gradient, 3D\n")
    print("| N | ours µs | central differences µs (2N solves) |")
    print("|---:|---:|---:|")
    for n in (30, 100):
        w = np.cumsum(rng.normal(size=(n, 3)) * 5, axis=0)
        T = rng.uniform(0.5, 2.0, n - 1)
        cg = median_time(lambda: cost_and_gradient(w, T))
        fd = median_time(lambda: [cost_and_gradient(w, T + 1e-6 * e)[0] for e in np.eye(n - 1) for _ in (0, 1)],
                         min_time=0.2, max_reps=20)
        print(f"| {n} | {cg * 1e6:,.1f} | {fd * 1e6:,.0f} |")

    print("\n## time allocation, 3D, T = TVP total (vmax 5, amax 2.5)\n")
    print("random walk: steps N(0, 5 m) per axis; curve: a smooth random curve collocated at random points "
          "(segment lengths spread over 3 decades, like the handwriting sets)\n")
    print("| problems | N | method | median ms | median iterations | mean E vs bgd % | max E % |")
    print("|---|---:|---|---:|---:|---:|---:|")
    count = 5 if args.quick else 20
    families = {"random walk": lambda n: np.cumsum(rng.normal(size=(n, 3)) * 5, axis=0), "curve": lambda n: curve(n, rng)}
    for (family, make), n in ((f, n) for f in families.items() for n in (30, 40)):
        rows = {m: ([], [], []) for m in ("tvp", "bgd", "optimal", "L-BFGS (reference)")}
        for _ in range(count):
            w, _ = planner.merge_repeated(make(n))
            T = allocate(w, method="tvp").sum()
            res = {}
            for m in rows:
                info = {}
                t0 = time.perf_counter()
                t = lbfgs_reference(w, T, info) if m.startswith("L-BFGS") else allocate(w, T, method=m, info=info)
                rows[m][0].append(time.perf_counter() - t0)
                rows[m][1].append(info.get("iterations", 0))
                res[m] = cost_and_gradient(w, t)[0]
            for m in rows:
                rows[m][2].append(err(res[m], res["bgd"]))
        for m, (ts, its, es) in rows.items():
            print(f"| {family} | {n} | {m} | {np.median(ts) * 1e3:.2f} | {np.median(its):.0f} | {np.mean(es):.3f} | {np.max(es):.3f} |")
    print("\nTargets (issue 2): 30-waypoint solve <= 100 µs; µs/segment flat (±30%) from 100 to 10,000; "
          "optimal at 30 waypoints <= 20 ms with cost <= bgd's (max E <= 0). optimal is trust-region Newton "
          "with the exact Hessian; the L-BFGS row is the same objective without it (the previous allocator).")


if __name__ == "__main__":
    main()
