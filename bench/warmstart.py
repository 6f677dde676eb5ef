"""Convergence curves of planner.plan_leg from the hand-made (cold) and the learned starts (issue 16).

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python bench/warmstart.py [--sets 8] [--models timeopt_conv timeopt_seed]
        [--json out/warmstart.json]

Held-out legs: handwriting curves of the test writers (never trained on) and generated missions
(surveys, corridor scans, random 3D routes; another seed than the training data) at 10, 30 and
100 waypoints, PX4 default limits, corridor 2 m, acceptance 2 m. Per leg and start, in the same
process and run (starts interleaved):

  curve     plan_leg with max_iter k in K and no convergence stop: flight time T and objective
            rho T + J (rho 1000) after k iterations, against the cold start's k = 100 (the
            reference). k = 0 is the start itself, verified and repaired (no iterations);
  k*        the smallest k in K within 0.5 % of the reference (a miss counts as > 100), and
            the wall time of that run (the learned start's inference included);
  default   plan_leg as the companion calls it (its convergence stop: CONV_TOL from the hand-made
            start, CONV_TOL_GIVEN from the learned one; cap 100): its
            iterations, T against the reference and against the same start's k = 100, ms;
  tol       the same for each candidate convergence tolerance (what CONV_TOL and CONV_TOL_GIVEN
            were chosen from, per start: the largest that keeps every row's mean T within 0.3 % of
            the cold 100-iteration T,
            today's flown result; T against the same start's k = 100 is shown beside it).

Starts: cold (plan_leg's hand-made corner-speed start) and each model in --models
(models.warmstart.full_start: every piece's time and end point; a times-only model gives segment
times). The seed paper's fixed-total-time evaluation (E vs BGD) is bench/models.py, unchanged.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import fields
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
from planner.memo import scope as memo_scope  # noqa: E402
from planner.timeopt import CONV_TOL, CONV_TOL_GIVEN  # noqa: E402
from models import warmstart  # noqa: E402
from models.curves import load_curves, split_writers  # noqa: E402
from models.dataset import ACCEPTANCE, CORRIDOR, handwriting_leg  # noqa: E402
from models.mission_shapes import mission  # noqa: E402

K = (0, 5, 10, 15, 20, 30, 50, 100)
TOLS = (3e-3, 1e-3, 3e-4, 1e-4)
TOL = 0.005        # k*: within 0.5 % of the cold 100-iteration flight time
KEEP = 0.003       # a convergence tolerance must keep T within 0.3 % of the same start's k = 100
SIZES = (10, 30, 100)
RHO = 1000.0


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


def _run(w, lim, start, k, conv_tol, infer_ms, plan_leg=None):
    t0 = time.perf_counter()
    with memo_scope():   # the model's features and plan_leg's split share the leg's figures, as with start="learned"
        st = start() if callable(start) else start
        tr = (plan_leg or planner.plan_leg)(w, limits=lim, corridor=CORRIDOR, acceptance=ACCEPTANCE, max_iter=k,
                                            conv_tol=conv_tol, start=st)
    ms = (time.perf_counter() - t0) * 1e3
    rep = tr.report
    ok = rep.within_limits and rep.corridor_bound <= 0.0
    return dict(T=rep.total_time, obj=RHO * rep.total_time + float(tr.cost), ms=ms, it=rep.iterations, ok=ok,
                start=rep.start, fallback=any("every waypoint" in x for x in rep.repairs))


def leg_results(w, lim, starts, refs=None):
    out = {}
    for name, make in starts.items():
        make_start = (lambda: None) if make is None else (lambda m=make: m(w, lim))
        if make is not None:
            make_start()  # warm-up: the first call of a size pays torch's allocations
        out[name] = dict(curve=[_run(w, lim, make_start, k, 0.0, 0) for k in K],
                         default=_run(w, lim, make_start, 100, None, 0),   # plan_leg's own stop
                         tols=[_run(w, lim, make_start, 100, t, 0) for t in TOLS])
    for name, (ref, start) in (refs or {}).items():   # another revision's planner, its own CONV_TOL
        rl = ref.LegLimits(**{f.name: getattr(lim, f.name) for f in fields(lim)})
        out[name] = dict(curve=[_run(w, rl, start, k, 0.0, 0, ref.plan_leg) for k in K],
                         default=_run(w, rl, start, 100, ref.timeopt.CONV_TOL, 0, ref.plan_leg),
                         tols=[_run(w, rl, start, 100, t, 0, ref.plan_leg) for t in TOLS])
    return out


def summarise(rows, starts, sizes):
    ref_k = K.index(100)
    table = []
    for src in ("handwriting", "missions"):
        for n in sizes:
            grp = [r for r in rows if r["source"] == src and r["n"] == n]
            for s in starts:
                ref = np.array([r["res"]["cold"]["curve"][ref_k]["T"] for r in grp])
                refo = np.array([r["res"]["cold"]["curve"][ref_k]["obj"] for r in grp])
                cur = [r["res"][s]["curve"] for r in grp]
                T = np.array([[c[i]["T"] for i in range(len(K))] for c in cur])
                O = np.array([[c[i]["obj"] for i in range(len(K))] for c in cur])
                hit = [next((i for i in range(len(K)) if T[j, i] <= ref[j] * (1 + TOL)), None) for j in range(len(grp))]
                kstar = np.array([K[h] if h is not None else np.inf for h in hit])
                ms = np.array([cur[j][h]["ms"] if h is not None else np.inf for j, h in enumerate(hit)])
                d = [r["res"][s]["default"] for r in grp]
                own100 = T[:, ref_k]
                tol_dev = [[100 * (r["res"][s]["tols"][t]["T"] / own100[j] - 1) for j, r in enumerate(grp)]
                           for t in range(len(TOLS))]
                tol_it = [[r["res"][s]["tols"][t]["it"] for r in grp] for t in range(len(TOLS))]
                tol_ref = [[100 * (r["res"][s]["tols"][t]["T"] / ref[j] - 1) for j, r in enumerate(grp)]
                           for t in range(len(TOLS))]
                table.append(dict(
                    source=src, n=n, start=s, sets=len(grp),
                    T_vs_ref=[float(np.mean(100 * (T[:, i] / ref - 1))) for i in range(len(K))],
                    obj_vs_ref=[float(np.mean(100 * (O[:, i] / refo - 1))) for i in range(len(K))],
                    k_med=float(np.median(kstar)), reached=float(np.isfinite(kstar).mean()), ms_med=float(np.median(ms)),
                    k0_ms=float(np.median([c[0]["ms"] for c in cur])),
                    ok=float(np.mean([all(x["ok"] for x in c) for c in cur])),
                    fallbacks=int(sum(x["fallback"] for c in cur for x in c)),
                    default_it=float(np.median([x["it"] for x in d])), default_ms=float(np.median([x["ms"] for x in d])),
                    default_T=float(np.mean([100 * (x["T"] / ref[j] - 1) for j, x in enumerate(d)])),
                    default_own=float(np.max([100 * (x["T"] / own100[j] - 1) for j, x in enumerate(d)])),
                    tol_mean=[float(np.mean(x)) for x in tol_dev], tol_max=[float(np.max(x)) for x in tol_dev],
                    tol_it=[float(np.median(x)) for x in tol_it], tol_ref=[float(np.mean(x)) for x in tol_ref],
                    starts_used=sorted({x["start"] for c in cur for x in c})))
    return table


def print_tables(table, starts):
    print(f"\n### Curves: mean flight time T after k iterations vs the cold start's k = 100, % "
          f"(held-out legs, PX4 limits, corridor {CORRIDOR:g} m; no convergence stop)\n")
    print("| legs | n wp | start | " + " | ".join(f"k={k}" for k in K) + " | median k* | reached | median ms at k* "
          "| k=0 ms |")
    print("|---|---|---|" + "---|" * (len(K) + 4))
    for t in table:
        ks = ">100" if not np.isfinite(t["k_med"]) else f"{t['k_med']:.0f}"
        ms = ">cap" if not np.isfinite(t["ms_med"]) else f"{t['ms_med']:.1f}"
        print(f"| {t['source']} | {t['n']} | {t['start']} | " + " | ".join(f"{v:+.2f}" for v in t["T_vs_ref"])
              + f" | {ks} | {100 * t['reached']:.0f}% | {ms} | {t['k0_ms']:.1f} |")
    print(f"\n### Objective rho T + J after k iterations vs the cold start's k = 100, % (rho {RHO:g})\n")
    print("| legs | n wp | start | " + " | ".join(f"k={k}" for k in K) + " |")
    print("|---|---|---|" + "---|" * len(K))
    for t in table:
        print(f"| {t['source']} | {t['n']} | {t['start']} | " + " | ".join(f"{v:+.2f}" for v in t["obj_vs_ref"]) + " |")
    print(f"\n### As flown: convergence stop over {planner.timeopt.CONV_WINDOW} iterations (conv_tol {CONV_TOL:g} "
          f"from the hand-made start, {CONV_TOL_GIVEN:g} from a learned one), cap 100\n")
    print("| legs | n wp | start | median iterations | median ms | T vs cold k=100 % (mean) "
          "| T vs own k=100 % (max) | all within limits and corridor | stop-everywhere fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|")
    for t in table:
        print(f"| {t['source']} | {t['n']} | {t['start']} | {t['default_it']:.0f} | {t['default_ms']:.1f} | "
              f"{t['default_T']:+.2f} | {t['default_own']:+.2f} | {100 * t['ok']:.0f}% | {t['fallbacks']} |")
    print(f"\n### Choosing the tolerance: T vs the cold start's k = 100 (mean %), vs the same start's k = 100 "
          "(mean / max %), median iterations\n")
    print("| legs | n wp | start | " + " | ".join(f"tol {x:g}" for x in TOLS) + " |")
    print("|---|---|---|" + "---|" * len(TOLS))
    for t in table:
        print(f"| {t['source']} | {t['n']} | {t['start']} | " + " | ".join(
            f"{d:+.2f} ; {a:+.2f} / {b:+.2f} ; {c:.0f} it"
            for d, a, b, c in zip(t["tol_ref"], t["tol_mean"], t["tol_max"], t["tol_it"])) + " |")
    for start, shipped in ((starts[0], f"CONV_TOL = {CONV_TOL:g}"), (starts[1], f"CONV_TOL_GIVEN = {CONV_TOL_GIVEN:g}")):
        worst = {x: max(t["tol_ref"][i] for t in table if t["start"] == start) for i, x in enumerate(TOLS)}
        ok = [x for x in TOLS if worst[x] <= 100 * KEEP]
        print(f"\nlargest tolerance whose every {start} row keeps the mean flight time within "
              f"{100 * KEEP:g} % of the cold start's 100-iteration one: {max(ok) if ok else 'none'} (shipped {shipped})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=int, default=8, help="legs per source and size")
    ap.add_argument("--models", nargs="+", default=[warmstart.DEFAULT_MODEL],
                    help="warm-start model names under models/weights/timeopt/, or .pt paths")
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    ap.add_argument("--json", default=None, help="also write the per-leg results here")
    ap.add_argument("--ref", default="", help="git revision whose planner also runs, cold and from the learned "
                    "start (rows 'REV cold', 'REV learned'; the models are this tree's), against the same reference")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    lim = planner.LegLimits()
    starts = {"cold": None}
    for m in a.models:
        ws = warmstart.load(weights=m) if m.endswith(".pt") else warmstart.load(m)
        name = Path(m).stem if m.endswith(".pt") else m
        starts[name] = lambda w, lim, ws=ws: ws.full_start(w, lim, CORRIDOR, ACCEPTANCE)
    refs = {}
    if a.ref:
        from missions import reference_planner
        ref = reference_planner(a.ref)
        refs = {f"{a.ref} cold": (ref, None), f"{a.ref} learned": (ref, "learned")}
    sizes = tuple(a.sizes)
    legs = held_out_legs(a.sets, sizes)
    rows = []
    from tqdm import tqdm
    for src, n, w in tqdm(legs, desc="legs", file=sys.stderr):
        rows.append(dict(source=src, n=n, n_real=len(w), res=leg_results(w, lim, starts, refs)))
    table = summarise(rows, list(starts) + list(refs), sizes)
    print_tables(table, list(starts))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(dict(K=K, tols=TOLS, table=table, legs=rows), indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
