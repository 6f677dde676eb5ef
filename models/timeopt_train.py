"""Train the time-optimal warm start on plan_leg labels, within a wall-clock budget.

    python -m models.timeopt_train --data data/timeopt.npz --model timeopt_conv --minutes 12 \
        --run runs/timeopt_conv --export models/weights/timeopt_conv

Loss: masked MSE of the per-segment log ratio y = log(T_i / ts_i) plus the squared error of the
leg's log total time (sum_i ts_i exp(y_i)), the figure the solver is judged by. <run>/last.pt is
written every minute and at the end; the same command resumes from it (--fresh starts over).
The checkpoint with the best validation loss is <run>/best.pt, which --export writes
(<stem>.pt + <stem>.json with the recipe, metrics and sha256).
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

from .timeopt_data import ACCEPTANCE, CORRIDOR, SOURCES, TimeoptDataset
from .timeopt_features import N_TIMEOPT_FEATURES, leg_features
from .timeopt_nets import build_timeopt_model

WEIGHTS_VERSION = 1
TASK = "timeopt_warmstart"


class Part:
    """Padded features, labels and S-curve times of some dataset rows."""

    def __init__(self, ds: TimeoptDataset, rows):
        rows = np.asarray(rows)
        m_max = int(ds.a["n_waypoints"][rows].max()) - 1 if len(rows) else 1
        self.rows = rows
        self.x = np.zeros((len(rows), m_max, N_TIMEOPT_FEATURES), np.float32)
        self.y = np.zeros((len(rows), m_max), np.float32)
        self.ts = np.ones((len(rows), m_max), np.float32)
        self.n_seg = np.zeros(len(rows), np.int64)
        for j, i in enumerate(rows):
            f, ts = leg_features(ds.waypoints(i), ds.limits(i), CORRIDOR, ACCEPTANCE)
            m = len(ts)
            self.x[j, :m], self.ts[j, :m], self.n_seg[j] = f, ts, m
            self.y[j, :m] = np.log(np.maximum(ds.seg_time(i), 1e-3) / ts)
        self.mask = np.arange(m_max)[None, :] < self.n_seg[:, None]
        self.source = ds.a["source"][rows]
        self.x, self.y, self.ts, self.mask = map(torch.from_numpy, (self.x, self.y, self.ts, self.mask))

    def __len__(self):
        return len(self.rows)

    def batch(self, sel):
        m = int(self.n_seg[sel].max())
        return self.x[sel, :m], self.mask[sel, :m], self.y[sel, :m], self.ts[sel, :m]


def losses(pred, y, mask, ts):
    """(per-segment MSE of log ratios, MSE of log total times) over a batch."""
    mf = mask.float()
    seg = (((pred - y) * mf) ** 2).sum() / mf.sum()
    tot_p = (ts * torch.exp(pred) * mf).sum(1)
    tot_y = (ts * torch.exp(y) * mf).sum(1)
    tot = ((torch.log(tot_p) - torch.log(tot_y)) ** 2).mean()
    return seg, tot


def metrics(model, part: Part, batch: int = 256) -> dict:
    """Validation: segment RMSE of y, mean |total error| in %, and the same for a constant ratio."""
    model.eval()
    seg_se, n, tot_err = 0.0, 0, []
    with torch.inference_mode():
        for a in range(0, len(part), batch):
            sel = np.arange(a, min(a + batch, len(part)))
            x, mask, y, ts = part.batch(sel)
            p = model(x, mask)
            mf = mask.float()
            seg_se += float((((p - y) * mf) ** 2).sum()); n += int(mf.sum())
            tp, ty = (ts * torch.exp(p) * mf).sum(1), (ts * torch.exp(y) * mf).sum(1)
            tot_err.append((tp / ty - 1).abs().numpy())
    model.train()
    tot_err = np.concatenate(tot_err)
    return dict(seg_rmse_log=math.sqrt(seg_se / n), total_abs_err_percent=float(100 * tot_err.mean()))


def constant_baseline(train: Part, val: Part) -> dict:
    """The best single ratio (mean training label): what a learned model must beat."""
    c = float(train.y[train.mask].mean())
    y, mf, ts = val.y, val.mask.float(), val.ts
    seg = float(torch.sqrt((((c - y) * mf) ** 2).sum() / mf.sum()))
    tot = ((ts * math.exp(c) * mf).sum(1) / (ts * torch.exp(y) * mf).sum(1) - 1).abs().mean()
    return dict(log_ratio=c, seg_rmse_log=seg, total_abs_err_percent=float(100 * tot))


def train(args) -> dict:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    ds = TimeoptDataset(args.data)
    tr_rows = ds.rows("train")
    if args.max_train:
        tr_rows = tr_rows[:args.max_train]
    tr, va = Part(ds, tr_rows), Part(ds, ds.rows("val"))
    if len(tr) == 0 or len(va) == 0:
        raise ValueError(f"dataset {args.data} has {len(tr)} usable training and {len(va)} validation sets; build more.")
    base = constant_baseline(tr, va)
    config = json.loads(args.config) if args.config else {}
    model = build_timeopt_model(args.model, config)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    state = dict(step=0, elapsed=0.0, best=math.inf, history=[], loss_ema=None, first_loss=None)
    last = run / "last.pt"
    if last.is_file() and not args.fresh:
        ck = torch.load(last, weights_only=False)
        if ck["model"] != args.model or ck["config"] != config:
            raise ValueError(f"checkpoint {last} is for {ck['model']} {ck['config']}; pass --fresh or another --run.")
        model.load_state_dict(ck["state_dict"]); opt.load_state_dict(ck["opt"]); state = ck["state"]
        print(f"resuming {last} at step {state['step']} ({state['elapsed']:.0f} s spent)", file=sys.stderr)
    budget = args.minutes * 60.0
    rng = np.random.default_rng(args.seed + state["step"])

    def checkpoint():
        torch.save(dict(model=args.model, config=config, state_dict=model.state_dict(), opt=opt.state_dict(),
                        state=state), run / "last.tmp")
        (run / "last.tmp").replace(last)

    def evaluate_now():
        m = metrics(model, va)
        score = m["seg_rmse_log"] ** 2 + args.total_weight * (m["total_abs_err_percent"] / 100) ** 2
        state["history"].append(dict(step=state["step"], seconds=round(state["elapsed"], 1), loss=state["loss_ema"], **m))
        if score < state["best"]:
            state["best"] = score
            state["best_metrics"] = m
            torch.save(dict(model=args.model, config=config, state_dict=model.state_dict()), run / "best.pt")
        return m

    from tqdm import tqdm
    bar = tqdm(total=int(budget), initial=int(min(state["elapsed"], budget)), unit="s", desc=f"train {args.model}",
               file=sys.stderr, disable=args.quiet)
    t_ck = t_ev = time.perf_counter()
    model.train()
    while state["elapsed"] < budget and (args.max_steps is None or state["step"] < args.max_steps):
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = args.lr * min(1.0, (state["step"] + 1) / 100) * 0.5 * (1 + math.cos(math.pi * min(state["elapsed"] / budget, 1.0)))
        sel = rng.integers(0, len(tr), args.batch)
        x, mask, y, ts = tr.batch(sel)
        seg, tot = losses(model(x, mask), y, mask, ts)
        loss = seg + args.total_weight * tot
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        state["step"] += 1
        li = float(loss.detach())
        state["first_loss"] = li if state["first_loss"] is None else state["first_loss"]
        state["loss_ema"] = li if state["loss_ema"] is None else 0.98 * state["loss_ema"] + 0.02 * li
        state["elapsed"] += time.perf_counter() - t0
        bar.update(min(budget, state["elapsed"]) - bar.n)
        now = time.perf_counter()
        if now - t_ev > args.eval_every:
            m = evaluate_now()
            bar.set_postfix(loss=f"{state['loss_ema']:.4f}", seg=f"{m['seg_rmse_log']:.3f}",
                            tot=f"{m['total_abs_err_percent']:.2f}%")
            t_ev = now
        if now - t_ck > args.checkpoint_every:
            checkpoint(); t_ck = now
    evaluate_now()
    checkpoint()
    bar.close()
    summary = dict(model=args.model, config=config, parameters=sum(p.numel() for p in model.parameters()),
                   steps=state["step"], train_seconds=round(state["elapsed"], 1), first_loss=state["first_loss"],
                   final_loss_ema=state["loss_ema"], best_val=state.get("best_metrics"), constant_baseline=base,
                   n_train=len(tr), n_val=len(va), total_weight=args.total_weight, batch=args.batch, lr=args.lr,
                   history=state["history"])
    (run / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.export:
        export(run / "best.pt", Path(args.export), summary, ds, args)
    return summary


def export(best: Path, stem: Path, summary: dict, ds: TimeoptDataset, args=None) -> None:
    ck = torch.load(best, weights_only=False)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pt = stem.with_suffix(".pt")
    config = build_timeopt_model(ck["model"], ck["config"]).config
    torch.save(dict(kind=ck["model"], config=config, state_dict=ck["state_dict"]), pt)
    p = ds.params
    counts = {s: int((ds.a["source"][ds.rows("train")] == k).sum()) for k, s in enumerate(SOURCES)}
    meta = dict(version=WEIGHTS_VERSION, task=TASK, name=stem.name,
                architecture=dict(kind=ck["model"], config=config, parameters=summary["parameters"]),
                data=dict(dataset=ds.path.name, n_sets=p["n_sets"], n_train=summary["n_train"], n_val=summary["n_val"],
                          train_sources=counts, waypoints=[p["n_min"], p["n_max"]], seed=p["seed"],
                          vary_limits=p["vary_limits"], corridor=p["corridor"], acceptance=p["acceptance"],
                          labels=f"log(T_i / ts_i): per drawn segment, planner.plan_leg cold start, max_iter "
                                 f"{p['label_iter']}, summed piece durations via report.piece_segment; ts_i the "
                                 "segment's S-curve time; limits PX4 defaults (70 %) or each scaled 0.5..2",
                          features="models.timeopt_features.leg_features (16, dimensionless)",
                          build=f"python -m models.timeopt_data --out data/timeopt.npz --train {p['train']} --val {p['val']}"),
                training=dict(seconds=summary["train_seconds"], steps=summary["steps"], batch=summary["batch"],
                              lr=summary["lr"], loss=f"MSE(log ratio) + {summary['total_weight']} MSE(log total time)",
                              hardware="CPU, 1 torch thread",
                              command="python -m models.timeopt_train " + " ".join(sys.argv[1:])),
                metrics=dict(val=summary["best_val"], val_constant_ratio_baseline=summary["constant_baseline"]),
                sha256=hashlib.sha256(pt.read_bytes()).hexdigest())
    stem.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")


def parser():
    ap = argparse.ArgumentParser(prog="python -m models.timeopt_train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", default="timeopt_conv", choices=["timeopt_conv", "timeopt_seed"])
    ap.add_argument("--config", default=None)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--max-train", type=int, default=None, help="use only the first K training sets")
    ap.add_argument("--run", required=True)
    ap.add_argument("--fresh", action="store_true")
    ap.add_argument("--export", default=None)
    ap.add_argument("--export-only", action="store_true")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--total-weight", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--eval-every", type=float, default=30.0)
    ap.add_argument("--checkpoint-every", type=float, default=60.0)
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.export_only:
            s = json.loads((Path(args.run) / "summary.json").read_text())
            export(Path(args.run) / "best.pt", Path(args.export), s, TimeoptDataset(args.data), args)
            return 0
        s = train(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in s.items() if k != "history"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
