"""Dataset parts as padded tensors for the networks, and the cost error E used everywhere."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

import planner

from .dataset import Dataset, N_MAX
from .features import N_FEATURES, segment_tokens


@dataclass
class Split:
    idx: np.ndarray          # rows of the dataset
    tokens: torch.Tensor     # (S, N_MAX-1, 3)
    mask: torch.Tensor       # (S, N_MAX-1) bool
    target: torch.Tensor     # (S, N_MAX-1) optimal fractions, 0 on padding
    n_seg: np.ndarray        # (S,)
    reversed: np.ndarray | None = None   # (S,) bool: the row is set idx flown backwards

    def __len__(self):
        return len(self.idx)

    def batch(self, rows) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rows trimmed to their longest set, so short batches stay cheap."""
        m = int(self.n_seg[rows].max())
        return self.tokens[rows, :m], self.mask[rows, :m], self.target[rows, :m]

    def waypoints(self, ds: Dataset, row: int) -> np.ndarray:
        w = ds.waypoints(self.idx[row])
        return w[::-1] if self.reversed is not None and self.reversed[row] else w


def tokens_of(ds: Dataset, rows, backwards: bool = False) -> tuple[np.ndarray, np.ndarray]:
    X = np.zeros((len(rows), N_MAX - 1, N_FEATURES), np.float32)
    n_seg = np.zeros(len(rows), np.int64)
    for j, i in enumerate(rows):
        w = ds.waypoints(i)
        tok = segment_tokens(w[::-1] if backwards else w)
        X[j, :len(tok)] = tok
        n_seg[j] = len(tok)
    return X, n_seg


def load_split(ds: Dataset, part: str, fraction: float = 1.0, seed: int = 0, label: str = "frac_opt",
               add_reversed: bool = False) -> Split:
    """One part of the dataset; `fraction` < 1 keeps a seeded random subset (sample-efficiency runs).

    add_reversed: also every set flown backwards, with its fractions reversed. Rest-to-rest
    min-snap is symmetric under time reversal (r(T - t) has the same snap and the same
    boundary conditions), so the reversed fractions are that polyline's optimum: twice the
    training sets for no labelling.
    """
    idx = ds.indices(part)
    if fraction < 1.0:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(idx, max(1, int(round(fraction * len(idx)))), replace=False))
    X, n_seg = tokens_of(ds, idx)
    y = ds[label][idx].astype(np.float32)
    rev = np.zeros(len(idx), bool)
    if add_reversed:
        Xr, _ = tokens_of(ds, idx, backwards=True)
        yr = np.zeros_like(y)
        for j, m in enumerate(n_seg):
            yr[j, :m] = y[j, :m][::-1]
        X, y, n_seg = np.concatenate([X, Xr]), np.concatenate([y, yr]), np.concatenate([n_seg, n_seg])
        idx, rev = np.concatenate([idx, idx]), np.r_[rev, np.ones(len(rev), bool)]
    mask = np.arange(N_MAX - 1)[None, :] < n_seg[:, None]
    return Split(idx, torch.from_numpy(X), torch.from_numpy(mask), torch.from_numpy(y), n_seg, rev)


def cost_error(ds: Dataset, i: int, fractions: np.ndarray) -> float:
    """E = (J^(1/7) - J_bgd^(1/7)) / J_bgd^(1/7) * 100 for set i with these fractions at its total time."""
    w = ds.waypoints(i)
    T = float(ds["total_time"][i])
    t = np.asarray(fractions, float)[: len(w) - 1] * T
    J = planner.cost_and_gradient(w, t)[0]
    return float((J ** (1 / 7) - ds["J_bgd"][i] ** (1 / 7)) / ds["J_bgd"][i] ** (1 / 7) * 100)


# ---------------------------------------------------------------------------------------------
# target "timeopt": the time-optimal planner's warm start, per segment and per piece


class TimeoptSplit:
    """Segment tokens (leg_features) and, per piece of plan_leg's split, the piece features and
    the labels: y = log(converged piece time / hand-made piece time), the converged end point's
    offset (models.features.piece_inputs' frame and scale). Rows whose stored pieces do not
    match today's split (or that fell back to stopping) are left out."""

    def __init__(self, ds, rows):
        from .features import leg_features, piece_inputs
        X, n_seg, PF, Y, OFF, TH, IS_WP, P_ROW, P_SEG, kept = [], [], [], [], [], [], [], [], [], []
        ptr = np.r_[0, np.cumsum(ds.a["n_pieces"])]
        for i in rows:
            w, lim = ds.waypoints(i), ds.limits(i)
            f, _ = leg_features(w, lim, ds.corridor, ds.acceptance)
            p = piece_inputs(w, lim, ds.corridor, ds.acceptance)
            T = ds.a["piece_T"][ptr[i]:ptr[i + 1]]
            Q = ds.a["piece_Q"][ptr[i]:ptr[i + 1]].astype(float)
            if len(T) != len(p["time"]):
                continue
            j = len(kept)
            kept.append(i)
            X.append(f); n_seg.append(len(f))
            PF.append(p["features"]); TH.append(p["time"]); IS_WP.append(p["is_wp"])
            Y.append(np.log(np.maximum(T, 1e-3) / p["time"]))
            OFF.append(np.einsum("mij,mj->mi", p["frames"], Q - p["base"]) / p["scale"][:, None])
            P_ROW.append(np.full(len(T), j)); P_SEG.append(p["segment"])
        self.rows = np.array(kept, int)
        self.n_seg = np.array(n_seg, np.int64)
        m_max = int(self.n_seg.max()) if len(kept) else 1
        self.x = torch.zeros(len(kept), m_max, X[0].shape[1] if X else 1)
        for j, f in enumerate(X):
            self.x[j, :len(f)] = torch.from_numpy(f)
        self.mask = torch.from_numpy(np.arange(m_max)[None, :] < self.n_seg[:, None])
        cat = lambda a, dt: torch.from_numpy(np.concatenate(a).astype(dt)) if a else torch.zeros(0)
        self.pf, self.y, self.off = cat(PF, np.float32), cat(Y, np.float32), cat(OFF, np.float32)
        self.t_hand, self.is_wp = cat(TH, np.float32), cat(IS_WP, bool)
        self.p_row, self.p_seg = cat(P_ROW, np.int64), cat(P_SEG, np.int64)
        self.p_ptr = np.r_[0, np.cumsum([len(t) for t in TH])]
        self.source = ds.a["source"][self.rows] if len(kept) else np.zeros(0, int)

    def __len__(self):
        return len(self.rows)

    def batch(self, sel):
        """(x, mask, (piece batch index, segment index, features), y, offsets, hand-made times, is_wp)."""
        sel = np.asarray(sel)
        m = int(self.n_seg[sel].max())
        idx = np.concatenate([np.arange(self.p_ptr[j], self.p_ptr[j + 1]) for j in sel])
        b = np.repeat(np.arange(len(sel)), np.diff(self.p_ptr)[sel])
        idx = torch.from_numpy(idx)
        return (self.x[sel, :m], self.mask[sel, :m], (torch.from_numpy(b), self.p_seg[idx], self.pf[idx]),
                self.y[idx], self.off[idx], self.t_hand[idx], self.is_wp[idx])


OFFSET_WEIGHT = 1.0   # offsets (in radii / corridors) against log time ratios in the loss


def timeopt_losses(out, y, off, t_hand, b, n_rows):
    """(MSE of the piece log time ratios, MSE of the end-point offsets, MSE of each leg's log
    total time): the parts of the warm-start loss."""
    lt = ((out[:, 0] - y) ** 2).mean()
    lo = ((out[:, 1:] - off) ** 2).sum(1).mean()
    tp = torch.zeros(n_rows).index_add(0, b, t_hand * torch.exp(out[:, 0]))
    ty = torch.zeros(n_rows).index_add(0, b, t_hand * torch.exp(y))
    return lt, lo, ((torch.log(tp) - torch.log(ty)) ** 2).mean()


def timeopt_metrics(model, split: TimeoptSplit, batch: int = 128) -> dict:
    """Validation: RMSE of the piece log time ratios, of the waypoints' and the intermediate
    points' offsets, and the mean |leg total time error| in %."""
    model.eval()
    se_t, se_w, se_i, n_w, n_i, tot = 0.0, 0.0, 0.0, 0, 0, []
    with torch.inference_mode():
        for a in range(0, len(split), batch):
            sel = np.arange(a, min(a + batch, len(split)))
            x, mask, pieces, y, off, th, wp = split.batch(sel)
            out = model(x, mask, pieces)
            se_t += float(((out[:, 0] - y) ** 2).sum())
            d2 = ((out[:, 1:] - off) ** 2).sum(1)
            se_w += float(d2[wp].sum()); n_w += int(wp.sum())
            se_i += float(d2[~wp].sum()); n_i += int((~wp).sum())
            tp = torch.zeros(len(sel)).index_add(0, pieces[0], th * torch.exp(out[:, 0]))
            ty = torch.zeros(len(sel)).index_add(0, pieces[0], th * torch.exp(y))
            tot.append((tp / ty - 1).abs().numpy())
    model.train()
    n = len(split.y)
    return dict(piece_rmse_log=math.sqrt(se_t / n), waypoint_offset_rmse=math.sqrt(se_w / max(n_w, 1)),
                intermediate_offset_rmse=math.sqrt(se_i / max(n_i, 1)),
                total_abs_err_percent=float(100 * np.concatenate(tot).mean()))
