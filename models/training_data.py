"""Dataset parts as padded tensors for the networks, and the cost error E used everywhere."""
from __future__ import annotations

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
