"""Train a learned allocator on a built dataset, within a wall-clock budget.

    python -m models.train --data data/alloc.npz --model conv_encoder --minutes 12 --run runs/conv \
        --export models/weights/conv_encoder

Checkpoints go to <run>/last.pt every --checkpoint-every seconds and at the end; running the
same command again resumes from it (the budget counts the time already spent), --fresh starts
over. The checkpoint with the best validation cost error E is kept as <run>/best.pt and is
what --export writes (weights .pt + metadata .json next to it). Progress is a tqdm bar over
the budget with the running loss and the latest validation E.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

import planner

from .dataset import LABEL_STARTS, Dataset
from .nets import PerSizeMLP, build_model, n_parameters
from .training_data import Split, cost_error, load_split
from .weightfiles import TIMEOPT_TASK

WEIGHTS_VERSION = 1


def cumulative_l1(p, q, mask):
    """The seed paper's loss: L1 distance between the cumulative fractions (the knot times / T)."""
    d = (torch.cumsum(p, 1) - torch.cumsum(q, 1)).abs() * mask
    return d.sum() / mask.sum()


def log_fraction_mse(p, q, mask):
    """Squared error of log-fractions: relative errors in each segment's time, which is what the
    cost is sensitive to (J is smooth in log t), so a short segment's error counts as much as a long one's."""
    d = (torch.log(p.clamp_min(1e-8)) - torch.log(q.clamp_min(1e-8))) * mask
    return (d * d).sum() / mask.sum()


class _LogCost(torch.autograd.Function):
    """log J of the min-snap trajectory flown with fractions p (rows of one batch), with planner's
    exact gradient: d log J / d p = g / J. Lets a model be trained on the cost itself."""

    @staticmethod
    def forward(ctx, p, waypoints):
        out = torch.zeros(p.shape[0], dtype=torch.float64)
        grad = torch.zeros(p.shape, dtype=torch.float64)
        pn = p.detach().double().numpy()
        for b, w in enumerate(waypoints):
            m = len(w) - 1
            J, g = planner.cost_and_gradient(w, np.maximum(pn[b, :m], 1e-9))
            out[b] = np.log(J)
            grad[b, :m] = torch.from_numpy(g / J)
        ctx.save_for_backward(grad)
        return out

    @staticmethod
    def backward(ctx, up):
        (grad,) = ctx.saved_tensors
        return (up[:, None] * grad).to(torch.float32), None


def cost_gap(p, waypoints, log_j_opt):
    """Mean of (log J(p) - log J_opt) / 7: about E relative to the optimum, as a fraction."""
    return ((_LogCost.apply(p, waypoints) - log_j_opt) / 7.0).mean().float()


LOSSES = {
    "cum_l1": cumulative_l1,
    "cum_l1+logmse": lambda p, q, m: cumulative_l1(p, q, m) + 0.1 * log_fraction_mse(p, q, m),
}
COST_LOSS = "cum_l1+logmse+cost"  # LOSSES' second entry plus cost_gap, needs the waypoints


def predict(model, split: Split, rows=None, batch: int = 256) -> np.ndarray:
    """Fractions (len(rows), N_MAX-1) for the given rows, in batches of one length (MLPs need that)."""
    rows = np.arange(len(split)) if rows is None else np.asarray(rows)
    out = np.zeros((len(rows), split.mask.shape[1]), np.float32)
    model.eval()
    with torch.inference_mode():
        order = np.argsort(split.n_seg[rows], kind="stable")
        for m in np.unique(split.n_seg[rows]):
            sel = order[split.n_seg[rows][order] == m]
            for a in range(0, len(sel), batch):
                s = sel[a:a + batch]
                x, mask, _ = split.batch(rows[s])
                out[s, :m] = model(x, mask).numpy()[:, :m]
    return out


def validation_error(model, ds: Dataset, split: Split, rows) -> float:
    frac = predict(model, split, rows)
    return float(np.mean([cost_error(ds, split.idx[r], frac[j]) for j, r in enumerate(rows)]))


def _sample(split: Split, rng, batch: int, per_size: bool, by_segments: bool = False):
    if not per_size:
        if by_segments:  # a set is drawn in proportion to its segment count: long sets more often
            return rng.choice(len(split), batch, p=split.n_seg / split.n_seg.sum())
        return rng.integers(0, len(split), batch)
    # one waypoint count per batch, chosen in proportion to how many sets have it
    m = split.n_seg[rng.integers(0, len(split))]
    pool = np.flatnonzero(split.n_seg == m)
    return rng.choice(pool, min(batch, len(pool)), replace=len(pool) < batch)


def budget_loop(args, model, opt, config, step_loss, validate, run: Path, warmup: int) -> dict:
    """The training loop both targets share: AdamW steps of step_loss(rng) within args.minutes
    (warm-up, then cosine decay over the budget), validate() -> (score, metrics, short text)
    every args.eval_every s (the best score's weights are <run>/best.pt), <run>/last.pt every
    args.checkpoint_every s and at the end; an existing last.pt is resumed (--fresh: not)."""
    state = dict(step=0, elapsed=0.0, best=math.inf, history=[], loss_ema=None)
    last = run / "last.pt"
    if last.is_file() and not args.fresh:
        ck = torch.load(last, weights_only=False)
        if ck["model"] != args.model or ck["config"] != config:
            raise ValueError(f"checkpoint {last} is for model {ck['model']} {ck['config']}, not {args.model} {config}; "
                             "pass --fresh to start over or another --run directory.")
        model.load_state_dict(ck["state_dict"]); opt.load_state_dict(ck["opt"]); state = ck["state"]
        print(f"resuming {last} at step {state['step']} ({state['elapsed']:.0f} s spent)", file=sys.stderr)
    budget = args.minutes * 60.0
    rng = np.random.default_rng(args.seed + state["step"])

    def checkpoint():
        torch.save(dict(model=args.model, config=config, state_dict=model.state_dict(), opt=opt.state_dict(),
                        state=state), run / "last.tmp")
        (run / "last.tmp").replace(last)

    def evaluate_now():
        score, m, text = validate()
        state["history"].append(dict(step=state["step"], seconds=round(state["elapsed"], 1), loss=state["loss_ema"], **m))
        if score < state["best"]:
            state["best"], state["best_metrics"] = score, m
            torch.save(dict(model=args.model, config=config, state_dict=model.state_dict()), run / "best.pt")
        model.train()
        return text

    from tqdm import tqdm
    bar = tqdm(total=int(budget), initial=int(min(state["elapsed"], budget)), unit="s", desc=f"train {args.model}",
               file=sys.stderr, disable=args.quiet)
    t_ck = t_ev = time.perf_counter()
    model.train()
    while state["elapsed"] < budget and (args.max_steps is None or state["step"] < args.max_steps):
        t0 = time.perf_counter()
        # warm-up, then cosine decay over the budget: the time, or the step count where that ends
        # first (then the schedule, and so a seeded run, does not depend on how fast the machine is)
        frac = state["elapsed"] / budget
        if args.max_steps:
            frac = max(frac, state["step"] / args.max_steps)
        for g in opt.param_groups:
            g["lr"] = args.lr * min(1.0, (state["step"] + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))
        loss = step_loss(rng)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        state["step"] += 1
        li = float(loss.detach())
        state["loss_ema"] = li if state["loss_ema"] is None else 0.98 * state["loss_ema"] + 0.02 * li
        state["elapsed"] += time.perf_counter() - t0
        bar.update(min(budget, state["elapsed"]) - bar.n)
        now = time.perf_counter()
        if now - t_ev > args.eval_every:
            text = evaluate_now()
            bar.set_postfix(loss=f"{state['loss_ema']:.4f}", val=text)
            t_ev = now
        if now - t_ck > args.checkpoint_every:
            checkpoint()
            t_ck = now
    evaluate_now()
    checkpoint()
    bar.close()
    return state


def train(args) -> dict:
    if args.scheduled_sampling and args.model != "seed":
        raise ValueError(f"--scheduled-sampling applies to the seed transformer's decoder only; drop it for {args.model}.")
    if not 0.0 <= args.scheduled_sampling <= 1.0:
        raise ValueError(f"--scheduled-sampling {args.scheduled_sampling} is not a probability; give 0..1.")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    ds = Dataset(args.data)
    tr = load_split(ds, "train", args.fraction, args.seed, add_reversed=args.reversed)
    va = load_split(ds, "val")
    val_rows = np.random.default_rng(1).choice(len(va), min(args.val_sets, len(va)), replace=False)
    config = json.loads(args.config) if args.config else {}
    model = build_model(args.model, config)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    with_cost = args.loss == COST_LOSS
    loss_fn = LOSSES["cum_l1+logmse" if with_cost else args.loss]
    # fractions are scale-free: cost at total time 1, so log J_opt shifts by 7 log T
    log_j_opt = torch.from_numpy(np.log(ds["J_opt"][tr.idx]) + 7 * np.log(ds["total_time"][tr.idx])) if with_cost else None
    per_size = isinstance(model, PerSizeMLP)

    def step_loss(rng):
        rows = _sample(tr, rng, args.batch, per_size, args.by_segments)
        x, mask, y = tr.batch(rows)
        p = model(x, mask, y, sample_p=args.scheduled_sampling) if args.scheduled_sampling else model(x, mask, y)
        loss = loss_fn(p, y, mask)
        if with_cost:
            loss = loss + args.cost_weight * cost_gap(p, [tr.waypoints(ds, r) for r in rows], log_j_opt[rows])
        return loss

    def validate():
        e = validation_error(model, ds, va, val_rows)
        return e, dict(val_E=e), f"{e:.2f}%"

    state = budget_loop(args, model, opt, config, step_loss, validate, run, warmup=200)
    summary = dict(model=args.model, config=config, parameters=n_parameters(model), steps=state["step"],
                   train_seconds=round(state["elapsed"], 1), best_val_E=state["best"], n_train=len(np.unique(tr.idx)),
                   reversed=bool(args.reversed), scheduled_sampling=args.scheduled_sampling,
                   by_segments=bool(args.by_segments), fraction=args.fraction,
                   loss=args.loss, history=state["history"])
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.export:
        export(run / "best.pt", Path(args.export), summary, ds)
    return summary


def export(best: Path, stem: Path, summary: dict, ds: Dataset) -> None:
    """Write <stem>.pt (architecture, config, float32 weights) and <stem>.json (metadata + sha256)."""
    ck = torch.load(best, weights_only=False)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pt = stem.with_suffix(".pt")
    config = build_model(ck["model"], ck["config"]).config  # every hyper-parameter, not just the overrides
    torch.save(dict(kind=ck["model"], config=config, state_dict=ck["state_dict"]), pt)
    meta = dict(version=WEIGHTS_VERSION, name=stem.name, architecture=dict(kind=ck["model"], config=config,
                parameters=summary["parameters"]),
                data=dict(dataset=ds.path.name, parts=ds.params["parts"], seed=ds.params["seed"],
                          frac_3d=ds.params["frac_3d"], n_train=summary["n_train"], fraction=summary["fraction"],
                          reversed_copies=summary.get("reversed", False),
                          labels="planner.allocate(method='optimal') fractions at TVP total time (vmax 5, amax 2.5)"),
                training=dict(seconds=summary["train_seconds"], steps=summary["steps"], loss=summary["loss"],
                              scheduled_sampling=summary.get("scheduled_sampling", 0.0),
                              by_segments=summary.get("by_segments", False), hardware="CPU, 1 torch thread"),
                metrics=dict(val_mean_E_percent=summary["best_val_E"]),
                sha256=hashlib.sha256(pt.read_bytes()).hexdigest())
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------
# target "timeopt": the time-optimal planner's full warm start (plan_leg labels)

TIMEOPT_MODELS = ("timeopt_conv", "timeopt_seed")
PIECE_HIDDEN = 64


def train_timeopt(args) -> dict:
    """Train a warm-start network on a `--target timeopt` dataset: per piece the log ratio of the
    converged time to the hand-made one and the end point's offset, plus each leg's log total."""
    from .dataset import TimeoptDataset
    from .nets import build_timeopt_model
    from .training_data import TimeoptSplit, timeopt_losses, timeopt_metrics
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    ds = TimeoptDataset(args.data)
    rows = ds.rows("train")
    if args.fraction < 1.0:
        rows = rows[:max(1, int(round(args.fraction * len(rows))))]
    tr, va = TimeoptSplit(ds, rows), TimeoptSplit(ds, ds.rows("val"))
    if len(tr) == 0 or len(va) == 0:
        raise ValueError(f"dataset {args.data} has {len(tr)} usable training and {len(va)} validation legs; build more.")
    config = dict(pieces=PIECE_HIDDEN, **(json.loads(args.config) if args.config else {}))
    model = build_timeopt_model(args.model, config)
    if args.init:   # fine-tune exported weights (a resumed last.pt, below, takes precedence)
        ck = torch.load(args.init, map_location="cpu", weights_only=True)
        if ck.get("kind") != args.model or ck.get("config") != model.config:
            raise ValueError(f"--init {args.init} holds a {ck.get('kind')} {ck.get('config')}, not this run's "
                             f"{args.model} {model.config}; pass weights of the same architecture.")
        model.load_state_dict(ck["state_dict"])
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)

    def step_loss(rng):
        sel = rng.integers(0, len(tr), args.batch)
        x, mask, pieces, y, off, th, _ = tr.batch(sel)
        lt, lo, ltot = timeopt_losses(model(x, mask, pieces), y, off, th, pieces[0], len(sel))
        return lt + args.offset_weight * lo + args.total_weight * ltot

    def validate():
        m = timeopt_metrics(model, va)
        score = m["piece_rmse_log"] ** 2 + args.offset_weight * (m["waypoint_offset_rmse"] ** 2 + m[
            "intermediate_offset_rmse"] ** 2) + args.total_weight * (m["total_abs_err_percent"] / 100) ** 2
        return score, m, f"t {m['piece_rmse_log']:.3f} wp {m['waypoint_offset_rmse']:.3f} " \
                         f"in {m['intermediate_offset_rmse']:.3f} T {m['total_abs_err_percent']:.2f}%"

    state = budget_loop(args, model, opt, config, step_loss, validate, run, warmup=100)
    summary = dict(model=args.model, config=config, parameters=n_parameters(model), steps=state["step"],
                   train_seconds=round(state["elapsed"], 1), best_val=state.get("best_metrics"), n_train=len(tr),
                   n_val=len(va), train_sources={s: int((tr.source == k).sum()) for k, s in enumerate(ds.sources)},
                   total_weight=args.total_weight, offset_weight=args.offset_weight, batch=args.batch, lr=args.lr,
                   init=args.init, threads=args.threads, command="python -m models.train " + " ".join(sys.argv[1:]),
                   history=state["history"])
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.export:
        export_timeopt(run / "best.pt", Path(args.export), summary, ds)
    return summary


def build_commands(p: dict, name: str) -> str:
    """The models.dataset command(s) that built a timeopt dataset with params `p` (a merge: each part's, then the merge)."""
    def one(q, out):
        return (f"python -m models.dataset --target timeopt --out data/{out} --train {q['train']} --val {q['val']} "
                f"--n-max {q['n_max']} --draw {q.get('draw', 0)} --label-start {q.get('label_start', 'hand-made')}")
    parts = p.get("merged_from")
    if not parts:
        return one(p, name)
    outs = [f"part{k}.npz" for k in range(len(parts))]
    return "; ".join([one(q, o) for q, o in zip(parts, outs)] +
                     [f"python -m models.dataset --target timeopt --merge {' '.join('data/' + o for o in outs)} --out data/{name}"])


def export_timeopt(best: Path, stem: Path, summary: dict, ds) -> None:
    """<stem>.pt + <stem>.json (task timeopt_warmstart, as models.warmstart loads)."""
    from .nets import build_timeopt_model
    ck = torch.load(best, weights_only=False)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pt = stem.with_suffix(".pt")
    config = build_timeopt_model(ck["model"], ck["config"]).config
    torch.save(dict(kind=ck["model"], config=config, state_dict=ck["state_dict"]), pt)
    p = ds.params
    meta = dict(version=WEIGHTS_VERSION, task=TIMEOPT_TASK, name=stem.name,
                architecture=dict(kind=ck["model"], config=config, parameters=summary["parameters"]),
                data=dict(dataset=ds.path.name, n_sets=p["n_sets"], n_train=summary["n_train"], n_val=summary["n_val"],
                          train_sources=summary["train_sources"], waypoints=[p["n_min"], max(q["n_max"] for q in p.get("merged_from", [p]))], seed=p["seed"],
                          vary_limits=p["vary_limits"], corridor=p["corridor"], acceptance=p["acceptance"],
                          labels=f"planner.plan_leg {LABEL_STARTS[p.get('label_start', 'hand-made')]}, max_iter "
                                 f"{p['label_iter']}: per piece of its split log(converged time / hand-made time) "
                                 "and the end point's offset (nearer corner's frame; acceptance radii at waypoints, "
                                 "corridors elsewhere)",
                          features="models.features.leg_features (16 per segment) + piece_features (6 per piece)",
                          build=build_commands(p, ds.path.name)),
                training=dict(seconds=summary["train_seconds"], steps=summary["steps"], batch=summary["batch"],
                              lr=summary["lr"], loss=f"MSE(piece log ratio) + {summary['offset_weight']} MSE(offset) "
                                                     f"+ {summary['total_weight']} MSE(log total time)",
                              init=summary.get("init"), hardware=f"CPU, {summary.get('threads', 1)} torch thread(s)",
                              command=summary.get("command", "python -m models.train " + " ".join(sys.argv[1:]))),
                metrics=dict(val=summary["best_val"]),
                sha256=hashlib.sha256(pt.read_bytes()).hexdigest())
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m models.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="fractions", choices=["fractions", "timeopt"],
                    help="fractions: fixed-total-time allocators (the seed paper); timeopt: plan_leg's warm start")
    ap.add_argument("--data", required=True, help="dataset .npz from python -m models.dataset (the same --target)")
    ap.add_argument("--model", default=None, choices=["seed", "mlp", "conv_encoder"] + list(TIMEOPT_MODELS),
                    help="default conv_encoder (fractions) / timeopt_conv (timeopt)")
    ap.add_argument("--offset-weight", type=float, default=1.0, help="timeopt: weight of the end-point offsets")
    ap.add_argument("--total-weight", type=float, default=1.0, help="timeopt: weight of the log total time")
    ap.add_argument("--config", default=None, help="JSON architecture overrides, e.g. '{\"layers\": 2}'")
    ap.add_argument("--loss", default=None, choices=sorted(LOSSES) + [COST_LOSS],
                    help="default: cum_l1 (seed, mlp, as published), cum_l1+logmse+cost (ours)")
    ap.add_argument("--cost-weight", type=float, default=1.0, help="weight of the cost term in " + COST_LOSS)
    ap.add_argument("--minutes", type=float, default=10.0, help="wall-clock training budget")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--run", required=True, help="run directory (checkpoints, summary)")
    ap.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    ap.add_argument("--export", default=None, help="weights stem to write, e.g. models/weights/conv_encoder")
    ap.add_argument("--fraction", type=float, default=1.0, help="share of the training sets to use")
    ap.add_argument("--reversed", action="store_true",
                    help="also train on every set flown backwards (time-reversal symmetry: twice the sets)")
    ap.add_argument("--scheduled-sampling", type=float, default=0.0, metavar="P",
                    help="seed model: feed the decoder its own predictions with probability P (not in the paper)")
    ap.add_argument("--by-segments", action="store_true",
                    help="draw training sets in proportion to their segment count (more long sets), not uniformly")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--val-sets", type=int, default=300)
    ap.add_argument("--eval-every", type=float, default=60.0, help="seconds between validation passes")
    ap.add_argument("--checkpoint-every", type=float, default=60.0)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--init", default=None, help="timeopt: exported weights (.pt) to start from, e.g. "
                    "models/weights/timeopt/timeopt_conv.pt (fine-tuning)")
    ap.add_argument("--export-only", action="store_true", help="write --export from the run's best.pt and summary, no training")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    timeopt = args.target == "timeopt"
    args.model = args.model or ("timeopt_conv" if timeopt else "conv_encoder")
    if timeopt != (args.model in TIMEOPT_MODELS):
        print(f"error: --model {args.model} is not a {args.target} model; choose one of "
              f"{', '.join(TIMEOPT_MODELS) if timeopt else 'seed, mlp, conv_encoder'}.", file=sys.stderr)
        return 2
    if args.loss is None:
        args.loss = COST_LOSS if args.model == "conv_encoder" else "cum_l1"
    try:
        if timeopt:
            if args.export_only:
                from .dataset import TimeoptDataset
                s = json.loads((Path(args.run) / "summary.json").read_text())
                export_timeopt(Path(args.run) / "best.pt", Path(args.export), s, TimeoptDataset(args.data))
                return 0
            s = train_timeopt(args)
            print(json.dumps({k: v for k, v in s.items() if k != "history"}))
            return 0
        if args.export_only:
            if not args.export:
                raise ValueError("--export-only needs --export <stem>; give the weights stem to write.")
            s = json.loads((Path(args.run) / "summary.json").read_text())
            export(Path(args.run) / "best.pt", Path(args.export), s, Dataset(args.data))
            return 0
        s = train(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in s.items() if k != "history"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
