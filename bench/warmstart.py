"""Does the learned warm start make planner.plan_leg converge sooner? (issue 13, item 4)

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python bench/warmstart.py [--sets 12] [--json out/warmstart.json]

Held-out legs: handwriting curves of the test writers (never trained on) and generated missions
(surveys, corridor scans, random 3D routes; another seed than the training data) at 10, 30 and
100 waypoints, PX4 default limits, corridor 2 m, acceptance 2 m. For each leg plan_leg runs with
max_iter in GRID from three starts, in the same process and run:

  cold      plan_leg's default (each segment's S-curve time),
  constant  the S-curve times times one ratio (the mean training label: what any model must beat),
  learned   models.warmstart.segment_times (the network).

The reference is the cold start's 100-iteration total time. k* is the smallest max_iter of GRID
whose total_time is within 0.5 % of it (misses count as "> 100"); ms is plan_leg's solve time at
k* (plus the model's inference for learned). The seed paper's fixed-total-time evaluation (E vs
BGD) is models.evaluate, unchanged.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import planner  # noqa: E402
from models import warmstart  # noqa: E402
from models.curves import load_curves, split_writers  # noqa: E402
from models.mission_shapes import mission  # noqa: E402
from models.timeopt_data import ACCEPTANCE, CORRIDOR, handwriting_leg  # noqa: E402
from models.timeopt_features import scurve_segment_times  # noqa: E402

GRID = (5, 10, 15, 20, 30, 50, 100)
TOL = 0.005
SIZES = (10, 30, 100)


def held_out_legs(n_sets: int, sizes=SIZES, seed: int = 777):
    curves = load_curves()
    pool = curves.of_writers(split_writers(curves, 0)["test"])   # the training build's test writers
    rng = np.random.default_rng(seed)
    legs = []
    for n in sizes:
        made = 0
        while made < n_sets:
            r = handwriting_leg(curves, pool, rng, n)
            if r is not None:
                legs.append(("handwriting", n, r[0])); made += 1
        for k in range(n_sets):
            _, w = mission(rng, n, ("survey", "corridor", "route")[k % 3])
            legs.append(("missions", n, w))
    return legs


def run_grid(w, lim, seg_times):
    out = []
    for k in GRID:
        t0 = time.perf_counter()
        tr = planner.plan_leg(w, limits=lim, corridor=CORRIDOR, acceptance=ACCEPTANCE, max_iter=k,
                              segment_times=seg_times)
        ms = (time.perf_counter() - t0) * 1e3
        out.append((tr.report.total_time, ms, tr.report.iterations, tr.report.within_limits))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=int, default=12, help="legs per source and size")
    ap.add_argument("--models", nargs="+", default=[warmstart.DEFAULT_MODEL],
                    help="warm-start model names under models/weights/timeopt/, or .pt paths")
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    ap.add_argument("--json", default=None, help="also write the per-leg results here")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    lim = planner.LegLimits()
    nets = {}
    for m in a.models:
        ws = warmstart.load(weights=m) if m.endswith(".pt") else warmstart.load(m)
        nets[ws.meta["name"] if not m.endswith(".pt") else Path(m).stem] = ws
    first = next(iter(nets.values()))
    c = float(first.meta["metrics"]["val_constant_ratio_baseline"]["log_ratio"])
    sizes = tuple(a.sizes)
    legs = held_out_legs(a.sets, sizes)
    starts = ["cold", "constant"] + list(nets)
    rows = []
    from tqdm import tqdm
    for src, n, w in tqdm(legs, desc="legs", file=sys.stderr):
        ts = scurve_segment_times(w, lim)
        seg = {"cold": None, "constant": ts * np.exp(c)}
        inf_ms = {"cold": 0.0, "constant": 0.0}
        for name, ws in nets.items():
            ws.segment_times(w, lim)  # warm-up (first call of a size)
            t0 = time.perf_counter()
            seg[name] = ws.segment_times(w, lim, CORRIDOR, ACCEPTANCE)
            inf_ms[name] = (time.perf_counter() - t0) * 1e3
        res = {k: run_grid(w, lim, seg[k]) for k in starts}
        start_total = {k: float((ts if seg[k] is None else seg[k]).sum()) for k in starts}
        rows.append(dict(source=src, n=n, n_real=len(w), inference_ms=inf_ms, start_total=start_total, grid=res))
    ref_i, i10 = GRID.index(100), GRID.index(10)
    table = []
    for src in ("handwriting", "missions"):
        for n in sizes:
            grp = [r for r in rows if r["source"] == src and r["n"] == n]
            for start in starts:
                ks, mss, t100, t10, ok, est = [], [], [], [], [], []
                for r in grp:
                    ref = r["grid"]["cold"][ref_i][0]
                    g = r["grid"][start]
                    hit = next((i for i, x in enumerate(g) if x[0] <= ref * (1 + TOL)), None)
                    ks.append(GRID[hit] if hit is not None else np.inf)
                    mss.append(g[hit][1] + r["inference_ms"][start] if hit is not None else np.inf)
                    t100.append(100 * (g[ref_i][0] / ref - 1))
                    t10.append(100 * (g[i10][0] / ref - 1))
                    ok.append(all(x[3] for x in g))
                    est.append(100 * abs(r["start_total"][start] / ref - 1))
                ks, mss = np.array(ks), np.array(mss)
                table.append(dict(source=src, n=n, start=start, sets=len(grp), reached=float(np.isfinite(ks).mean()),
                                  k_med=float(np.median(ks)), k_mean=float(np.mean(np.minimum(ks, 150))),
                                  ms_med=float(np.median(mss)), t100=float(np.mean(t100)), t10=float(np.mean(t10)),
                                  within=float(np.mean(ok)), est=float(np.mean(est)),
                                  inf_ms=float(np.median([r["inference_ms"][start] for r in grp]))))
    fmt = lambda v, d=1: ">100" if not np.isfinite(v) else f"{v:.{d}f}"
    print(f"\nplan_leg warm starts, PX4 default limits, corridor {CORRIDOR:g} m; reference = cold start at "
          f"max_iter 100; k* = smallest max_iter in {list(GRID)} within {100 * TOL:g} % of it "
          f"(mean k* counts a miss as 150); ms at k* includes the model's inference\n")
    print("| legs | n wp | start | sets | reached | median k* | mean k* | median ms at k* | T@10 vs ref % "
          "| T@100 vs ref % | start's sum vs ref, mean abs % | infer ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for t in table:
        inf = f"{t['inf_ms']:.2f}" if t["start"] in nets else "—"
        print(f"| {t['source']} | {t['n']} | {t['start']} | {t['sets']} | {100 * t['reached']:.0f}% | "
              f"{fmt(t['k_med'], 0)} | {t['k_mean']:.1f} | {fmt(t['ms_med'])} | {t['t10']:+.2f} | {t['t100']:+.2f} | "
              f"{t['est']:.1f} | {inf} |")
    if not all(t["within"] == 1.0 for t in table):
        print("\nnote: some plans were not within the limits:",
              [(t["source"], t["n"], t["start"]) for t in table if t["within"] < 1])
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(grid=GRID, tol=TOL, table=table, legs=rows), indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
