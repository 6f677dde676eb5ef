"""Evaluate the learned models, per target (the one pipeline's evaluation step).

    python -m models.evaluate --data data/alloc.npz --out out/models-eval [--efficiency runs/eff]
    python -m models.evaluate --target timeopt --data data/timeopt.npz --out out/timeopt-eval

Target timeopt: every warm-start model under models/weights/timeopt/ (or --weights) on the
validation legs of a timeopt dataset, by source: RMSE of the piece log time ratios, of the
waypoints' and intermediate points' offsets, mean |leg time error|; table.md + results.json.
How much the start saves the planner (curves of T over iterations, held-out writers and
missions) is bench/warmstart.py.

Target fractions:

For the test parts at 30 and 40 waypoints (40 is longer than any training set) every method
gets the same total time T (TVP's, vmax 5, amax 2.5) and is scored by
E = (J^(1/7) - J_bgd^(1/7)) / J_bgd^(1/7) * 100 (negative: better than BGD). Writes
table.md (mean, sd, share with E < 0, latency), results.json and PNGs: error histograms,
sample efficiency, mean encoder-decoder attention of the seed transformer, latency per method.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import planner

from .allocator import WEIGHTS_DIR, LearnedAllocator, _default_name
from .dataset import Dataset
from .nets import PerSizeMLP, SeedTransformer, build_model
from .train import predict
from .training_data import load_split

J7 = 1.0 / 7.0


def errors_of(ds: Dataset, rows, fractions) -> np.ndarray:
    out = np.empty(len(rows))
    for j, i in enumerate(rows):
        w = ds.waypoints(i)
        J = planner.cost_and_gradient(w, fractions[j][: len(w) - 1] * ds["total_time"][i])[0]
        out[j] = (J ** J7 - ds["J_bgd"][i] ** J7) / ds["J_bgd"][i] ** J7 * 100
    return out


def stored_error(ds: Dataset, rows, key: str) -> np.ndarray:
    J, Jb = ds[key][rows], ds["J_bgd"][rows]
    return (J ** J7 - Jb ** J7) / Jb ** J7 * 100


def time_per_set(fn, sets, repeat: int = 1) -> np.ndarray:
    """Wall time of fn(w, T) per set (seconds), single thread, after one warm-up call."""
    fn(*sets[0])
    out = []
    for w, T in sets:
        best = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn(w, T)
            best = min(best, time.perf_counter() - t0)
        out.append(best)
    return np.array(out)


def shipped_models(weights_dir: Path) -> dict[str, LearnedAllocator]:
    return {p.stem: LearnedAllocator(p) for p in sorted(weights_dir.glob("*.pt"))}


def refine_fn(alloc: LearnedAllocator, iters: int):
    def f(w, T):
        t0 = alloc(w, T)
        return planner.allocate(w, T, method="optimal", initial=t0, max_iter=iters)
    return f


def evaluate(args) -> dict:
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = Dataset(args.data)
    models = shipped_models(Path(args.weights))
    default = args.default or _default_name()
    results = {}
    for part in ("test30", "test40"):
        split = load_split(ds, part)
        rows = np.arange(len(split))[: args.limit]
        idx = split.idx[rows]
        sets = [(ds.waypoints(i), float(ds["total_time"][i])) for i in idx]
        lat_rows = rows[: args.latency_sets]
        lat_sets = sets[: args.latency_sets]
        R = {}
        tvp = np.zeros((len(rows), split.mask.shape[1]))
        for j, (w, T) in enumerate(sets):
            tvp[j, : len(w) - 1] = planner.allocate(w, T, method="tvp") / T
        R["TVP"] = dict(E=errors_of(ds, idx, tvp), sec=time_per_set(lambda w, T: planner.allocate(w, T, method="tvp"), lat_sets))
        R["BGD (reference)"] = dict(E=np.zeros(len(rows)), sec=time_per_set(lambda w, T: planner.allocate(w, T, method="bgd"), lat_sets))
        # the labels as stored (the optimal allocator of the build, with its timing then) and the
        # optimal allocator as it is now (trust-region Newton), run here
        R["optimal (labels)"] = dict(E=stored_error(ds, idx, "J_opt"), sec=ds["sec_opt"][idx])
        opt = np.zeros((len(rows), split.mask.shape[1]))
        sec = np.zeros(len(rows))
        for j, (w, T) in enumerate(sets):
            t0 = time.perf_counter()
            opt[j, : len(w) - 1] = planner.allocate(w, T, method="optimal") / T
            sec[j] = time.perf_counter() - t0
        R["optimal"] = dict(E=errors_of(ds, idx, opt), sec=sec)
        for name, alloc in models.items():
            if isinstance(alloc.model, PerSizeMLP) and part != "test30":
                continue  # one network per size 3..30: nothing to run at 40 waypoints
            frac = predict(alloc.model, split, rows)
            R[f"{name}"] = dict(E=errors_of(ds, idx, frac),
                               sec=time_per_set(alloc, lat_sets, repeat=1 if alloc.kind == SeedTransformer.kind else 3))
        alloc = models[default]
        for iters in args.refine_iters:
            fn = refine_fn(alloc, iters)
            frac = np.zeros((len(rows), split.mask.shape[1]))
            for j, (w, T) in enumerate(sets):
                frac[j, : len(w) - 1] = fn(w, T) / T
            R[f"{default}+refine ({iters} it)"] = dict(E=errors_of(ds, idx, frac), sec=time_per_set(fn, lat_sets))
        results[part] = R
        print(f"{part}: done ({len(rows)} sets)", file=sys.stderr)
    table = markdown_table(results, models, len(ds.indices("train")))
    (out / "table.md").write_text(table)
    summary = {part: {k: dict(mean_E=float(v["E"].mean()), sd_E=float(v["E"].std()), frac_below_0=float((v["E"] < 0).mean()),
                              p50_ms=float(np.median(v["sec"]) * 1e3), p99_ms=float(np.percentile(v["sec"], 99) * 1e3),
                              n=int(len(v["E"]))) for k, v in R.items()} for part, R in results.items()}
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    plot_histograms(results, out)
    plot_latency(results, out)
    for name, a in models.items():
        if a.kind == SeedTransformer.kind:
            plot_attention(a.model, load_split(ds, "test30"), out, name)
    if args.efficiency:
        plot_efficiency(Path(args.efficiency), ds, out, summary)
    print(table)
    return summary


def markdown_table(results, models, n_train) -> str:
    lines = ["| method | 30 wp: mean E % | sd | E < 0 | p50 ms | 40 wp: mean E % | sd | E < 0 | p50 ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    names = list(dict.fromkeys(list(results["test30"]) + list(results["test40"])))
    for k in names:
        cells = [k]
        for part in ("test30", "test40"):
            v = results[part].get(k)
            if v is None:
                cells += ["—"] * 4
            else:
                cells += [f"{v['E'].mean():.2f}", f"{v['E'].std():.2f}", f"{(v['E'] < 0).mean() * 100:.1f}%",
                          f"{np.median(v['sec']) * 1e3:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    n30 = len(next(iter(results["test30"].values()))["E"])
    n40 = len(next(iter(results["test40"].values()))["E"])
    lines.append("")
    lines.append(f"E = (J^(1/7) - J_bgd^(1/7)) / J_bgd^(1/7) x 100 at TVP's total time (vmax 5, amax 2.5); test writers only, "
                 f"{n30} sets at 30 and {n40} at 40 waypoints; models trained on {n_train} sets (3..30 waypoints). "
                 "Latency: one set at a time, one CPU thread, p50 wall time. Models: "
                 + "; ".join(f"{n} = {a.kind}, {a.meta['architecture']['parameters']:,} params, "
                             f"{a.meta['training']['seconds'] / 60:.1f} min training" for n, a in models.items()))
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_histograms(results, out: Path):
    """Top: every method on a wide range (TVP is far off); bottom: the learned ones, zoomed."""
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    for col, part in enumerate(("test30", "test40")):
        for row, (lo, hi, keep) in enumerate([(-25, 300, lambda k: True),
                                              (-25, 40, lambda k: k not in ("TVP", "BGD (reference)"))]):
            ax = axes[row, col]
            for k, v in results[part].items():
                if k.startswith("BGD") or not keep(k):
                    continue
                ax.hist(np.clip(v["E"], lo, hi), bins=np.linspace(lo, hi, 80), histtype="step",
                        label=f"{k} ({v['E'].mean():.1f}%)")
            ax.axvline(0, color="k", lw=0.5)
            ax.set(title=f"cost error vs BGD, {part[4:]} waypoints", xlabel=f"E % (clipped to [{lo}, {hi}])",
                   ylabel="sets")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "error_histograms.png", dpi=110)
    plt.close(fig)


def plot_latency(results, out: Path):
    plt = _plt()
    R = results["test30"]
    names = list(R)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.barh(names, [np.median(R[k]["sec"]) * 1e3 for k in names],
            xerr=[[0] * len(names), [(np.percentile(R[k]["sec"], 99) - np.median(R[k]["sec"])) * 1e3 for k in names]])
    ax.set_xscale("log")
    ax.set(xlabel="ms per 30-waypoint set (p50, whisker to p99), 1 CPU thread", title="allocation latency")
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=110)
    plt.close(fig)


def plot_attention(model: SeedTransformer, split, out: Path, name: str = "seed"):
    """Mean encoder-decoder attention (decoder step x encoder token) per decoder layer, 30 waypoints,
    teacher-forced on the optimal fractions; attention.png for the model named seed, else attention_<name>.png."""
    plt = _plt()
    maps = []
    hooks = []
    for layer in model.core.decoder.layers:
        def pre(mod, a, kw):
            kw = dict(kw); kw["need_weights"] = True; kw["average_attn_weights"] = True
            return a, kw
        def post(mod, a, kw, res):
            maps.append(res[1].detach().mean(0))
        hooks.append(layer.multihead_attn.register_forward_pre_hook(pre, with_kwargs=True))
        hooks.append(layer.multihead_attn.register_forward_hook(post, with_kwargs=True))
    model.eval()
    with torch.no_grad():
        x, mask, y = split.batch(np.arange(len(split)))
        model(x, mask, y)
    for h in hooks:
        h.remove()
    fig, axes = plt.subplots(1, len(maps), figsize=(4 * len(maps), 3.8))
    for k, (ax, a) in enumerate(zip(np.atleast_1d(axes), maps)):
        im = ax.imshow(a.numpy(), cmap="viridis")
        ax.set(title=f"decoder layer {k + 1}", xlabel="encoder token (segment)", ylabel="decoder step")
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"seed transformer ({name}): mean encoder-decoder attention, 30 waypoints")
    fig.tight_layout()
    fig.savefig(out / ("attention.png" if name == "seed" else f"attention_{name}.png"), dpi=110)
    plt.close(fig)


def plot_efficiency(eff_dir: Path, ds: Dataset, out: Path, summary: dict):
    """Mean E at 30 waypoints of models trained on 10/30/100% of the training sets (runs <kind>_<pct>/best.pt)."""
    plt = _plt()
    split = load_split(ds, "test30")
    curves = {}
    for run in sorted(eff_dir.glob("*_*")):
        ck_path = run / "best.pt"
        if not ck_path.is_file():
            continue
        kind, pct = run.name.rsplit("_", 1)
        ck = torch.load(ck_path, weights_only=False)
        m = build_model(ck["model"], ck["config"])
        m.load_state_dict(ck["state_dict"])
        frac = predict(m, split)
        curves.setdefault(kind, []).append((float(pct), float(errors_of(ds, split.idx, frac).mean())))
    fig, ax = plt.subplots(figsize=(6, 4))
    for kind, pts in curves.items():
        pts.sort()
        ax.plot([p for p, _ in pts], [e for _, e in pts], "o-", label=kind)
    for name, v in summary["test30"].items():  # models trained only on all the data: reference lines
        if name not in curves and not name.startswith(("BGD", "optimal")) and "refine" not in name:
            ax.axhline(v["mean_E"], ls=":", lw=1, color="grey")
            ax.annotate(name if name == "TVP" else f"{name} (100%)", (10, v["mean_E"]), fontsize=7, color="grey")
    ax.axhline(0, color="k", lw=0.5)
    ax.set(xscale="log", yscale="symlog", xlabel="% of the training sets", ylabel="mean E % at 30 waypoints (symlog)",
           title="sample efficiency")
    ax.set_xticks([10, 30, 100], ["10", "30", "100"])
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "sample_efficiency.png", dpi=110)
    plt.close(fig)
    summary["sample_efficiency"] = curves
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    pcts = sorted({p for v in curves.values() for p, _ in v})
    lines = ["| model | " + " | ".join(f"{p:g}% data" for p in pcts) + " |", "|---" * (len(pcts) + 1) + "|"]
    (out / "sample_efficiency.md").write_text("\n".join(lines + [f"| {k} | " + " | ".join(f"{e:.2f}" for _, e in sorted(v)) + " |"
                                                              for k, v in curves.items()]) + "\n")


def evaluate_timeopt(args) -> dict:
    from .dataset import TimeoptDataset
    from .training_data import TimeoptSplit, timeopt_metrics
    from .warmstart import TIMEOPT_WEIGHTS_DIR, WarmStart
    torch.set_num_threads(1)
    ds = TimeoptDataset(args.data)
    rows = ds.rows("val")
    folder = Path(args.weights) if args.weights != str(WEIGHTS_DIR) else TIMEOPT_WEIGHTS_DIR
    models = {p.stem: WarmStart(p) for p in sorted(folder.glob("*.pt"))}
    models = {k: m for k, m in models.items() if m.pieces}
    groups = {"all": rows} | {s: rows[ds.a["source"][rows] == k] for k, s in enumerate(ds.sources)}
    results = {name: {g: timeopt_metrics(m.model, TimeoptSplit(ds, r)) for g, r in groups.items() if len(r)}
               for name, m in models.items()}
    lines = ["| model | legs | piece log-time RMSE | waypoint offset RMSE (radii) | intermediate offset RMSE "
             "(corridors) | leg time error % |", "|---|---|---|---|---|---|"]
    for name, res in results.items():
        for g, m in res.items():
            lines.append(f"| {name} | {g} ({len(groups[g])}) | {m['piece_rmse_log']:.3f} | {m['waypoint_offset_rmse']:.3f} "
                         f"| {m['intermediate_offset_rmse']:.3f} | {m['total_abs_err_percent']:.2f} |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print("\n".join(lines))
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="fractions", choices=["fractions", "timeopt"])
    ap.add_argument("--data", default=None, help="dataset (default data/alloc.npz / data/timeopt.npz)")
    ap.add_argument("--out", required=True, help="report directory")
    ap.add_argument("--weights", default=str(WEIGHTS_DIR), help="folder of exported models (every .pt is evaluated)")
    ap.add_argument("--default", default=None, help="model refined for learned+refine (default: the shipped default)")
    ap.add_argument("--refine-iters", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--efficiency", default=None, help="folder of runs named <kind>_<percent> for the sample-efficiency plot")
    ap.add_argument("--limit", type=int, default=None, help="evaluate only the first K sets of each part")
    ap.add_argument("--latency-sets", type=int, default=100)
    args = ap.parse_args(argv)
    args.data = args.data or ("data/timeopt.npz" if args.target == "timeopt" else "data/alloc.npz")
    try:
        evaluate_timeopt(args) if args.target == "timeopt" else evaluate(args)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
