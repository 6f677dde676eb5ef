"""Latency of the learned allocators on one CPU thread, 30 (and 40) waypoints: p50 / p99.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/models.py [--sets 200]

Times one call of planner.allocate(method=...) per set (features, network, normalisation),
with BGD, optimal and TVP beside them for scale. Prints a table.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

# this file is named like the package it measures (and bench/planner.py like the other): keep
# its own folder off the import path
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]
import numpy as np  # noqa: E402
import torch  # noqa: E402

import planner  # noqa: E402
from models.allocator import WEIGHTS_DIR, load  # noqa: E402


def routes(n_sets: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_sets):
        w = np.cumsum(rng.normal(size=(n, 3)) * [8, 8, 2], axis=0)
        out.append((w, float(planner.tvp_durations(w).sum())))
    return out


def measure(fn, sets):
    fn(*sets[0])
    t = []
    for w, T in sets:
        t0 = time.perf_counter()
        fn(w, T)
        t.append(time.perf_counter() - t0)
    t = np.array(t) * 1e3
    return np.median(t), np.percentile(t, 99)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", type=int, default=200)
    a = ap.parse_args()
    torch.set_num_threads(1)
    names = sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt"))
    print(f"{'method':34s} {'N':>3s} {'p50 ms':>8s} {'p99 ms':>8s}")
    for n in (30, 40):
        sets = routes(a.sets, n)
        rows = [("tvp", lambda w, T: planner.allocate(w, T, method="tvp"), sets)]
        for name in names:
            if name == "mlp" and n > 30:
                continue
            few = sets[:50] if name.startswith("seed") else sets  # autoregressive: slower, fewer sets
            rows.append((f"learned ({name})", lambda w, T, m=name: load(model=m)(w, T), few))
        rows.append(("learned+refine (default)", lambda w, T: planner.allocate(w, T, method="learned+refine"), sets[:50]))
        rows.append(("bgd", lambda w, T: planner.allocate(w, T, method="bgd"), sets[:20]))
        rows.append(("optimal", lambda w, T: planner.allocate(w, T, method="optimal"), sets[:10]))
        for label, fn, s in rows:
            p50, p99 = measure(fn, s)
            print(f"{label:34s} {n:3d} {p50:8.3f} {p99:8.3f}")


if __name__ == "__main__":
    main()
