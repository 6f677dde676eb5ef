"""Learned warm start for the time-optimal corridor planner (target "timeopt" of the pipeline):

    import planner
    traj = planner.plan_leg(w, limits=lim, start="learned")        # through the plugin entry point
    traj = planner.plan_leg(w, limits=lim, start=models.warmstart.full_start(w, lim))   # the same, direct

full_start(waypoints, limits, corridor, acceptance) -> planner.LegStart: every piece of plan_leg's
split (planner.timeopt.leg_pieces) with its predicted time (the hand-made piece time times
exp(y)) and end point (the drawn point plus the predicted offset in the nearer corner's frame,
models.features.piece_inputs), hence also the segment times and the interior waypoints' corner
cuts. A model without the piece head (the issue-13 times-only models) gives segment times only.
segment_times(...) -> (N-1,) s is kept for those. Weights: models/weights/timeopt/<name>.pt
with metadata and sha256 in its .json, checked on load as for the fixed-time allocators (a
sub-folder, so the tools that load every models/weights/*.pt as an allocator do not meet it).
"""
from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .weightfiles import TIMEOPT_TASK as TASK, WEIGHTS_DIR, WeightsError, _fail, read_metadata
from .features import leg_features, piece_inputs
from .conv_numpy import NumpyTimeoptConv
from .nets import TIMEOPT_ARCHITECTURES, TimeoptConv, build_timeopt_model

DEFAULT_MODEL = "timeopt_conv"
TIMEOPT_WEIGHTS_DIR = WEIGHTS_DIR / "timeopt"
# a predicted ratio is kept within these bounds (a segment's time from 1/20 to 3x its S-curve time)
LOG_RATIO_RANGE = (np.log(0.05), np.log(3.0))
PIECE_LOG_RANGE = (np.log(0.3), np.log(3.0))   # a piece's time against the hand-made one
MAX_WP_OFFSET = 0.95    # acceptance radii (the planner keeps the optimiser's margin itself)
WINDOW, CONTEXT = 64, 12   # inference window (segments) for long legs, and the least context kept each side
MAX_IN_OFFSET = 0.8     # corridors: an intermediate point starts inside the optimiser's corridor


class WarmStart:
    """A loaded warm-start network."""

    def __init__(self, weights: Path | str):
        pt = Path(weights)
        meta_path, meta = read_metadata(pt)
        if meta.get("task") != TASK:
            raise _fail(meta_path, f"it is not a warm-start model (task {meta.get('task')!r}, expected {TASK!r})")
        if hashlib.sha256(pt.read_bytes()).hexdigest() != meta.get("sha256"):
            raise _fail(pt, "the file is truncated or is not the one its metadata describes (sha256 differs)")
        try:
            ck = torch.load(pt, map_location="cpu", weights_only=True)
            if ck["kind"] not in TIMEOPT_ARCHITECTURES or ck["kind"] != meta["architecture"]["kind"]:
                raise ValueError(f"architecture {ck['kind']!r} does not match the metadata")
            self.model = build_timeopt_model(ck["kind"], ck["config"])
            self.model.load_state_dict(ck["state_dict"])
        except Exception as exc:
            raise _fail(pt, f"its contents do not fit the model code ({type(exc).__name__}: {exc})") from None
        self.model.eval()
        self.meta, self.path, self.kind = meta, pt, ck["kind"]
        self.pieces = bool(ck["config"].get("pieces"))
        self.fast = NumpyTimeoptConv(self.model) if self.kind == TimeoptConv.kind and self.pieces else None

    def _encode(self, x: np.ndarray) -> np.ndarray:
        """(B, m, d) encodings of (B, m, 16) float32 features, every token real: in numpy for the
        conv network (models.conv_numpy: torch's per-call overhead is most of its time), else torch."""
        if self.fast is not None:
            return self.fast.encode(x)
        with torch.inference_mode():
            xt = torch.from_numpy(x)
            return self.model.encode(xt, torch.ones(xt.shape[:2], dtype=torch.bool)).numpy()

    def encodings(self, features: np.ndarray) -> np.ndarray:
        """(m, d) segment encodings of a leg's features (m, 16). Up to WINDOW segments in one
        pass (as trained: legs of 3..30 waypoints); a longer leg in overlapping windows of WINDOW
        segments, batched, each segment taken from the window where it has the most context on
        both sides (at least CONTEXT): linear in m where one pass over all would be quadratic
        (attention), and no segment sees more context than training ever showed."""
        x = np.ascontiguousarray(features, dtype=np.float32)
        m = x.shape[0]
        if m <= WINDOW:
            return self._encode(x[None])[0]
        core = WINDOW - 2 * CONTEXT
        s0 = np.minimum(np.arange(0, m - 2 * CONTEXT, core), m - WINDOW)
        s0 = np.unique(np.r_[s0, m - WINDOW])
        i = np.arange(m)[:, None]
        # context of segment i in window k on each side; the leg's own ends count as full context
        left = np.where(s0[None] == 0, m, i - s0[None])
        right = np.where(s0[None] == m - WINDOW, m, s0[None] + WINDOW - 1 - i)
        ctx = np.where((i >= s0[None]) & (i < s0[None] + WINDOW), np.minimum(left, right), -1)
        k = ctx.argmax(1)
        h = self._encode(x[s0[:, None] + np.arange(WINDOW)[None]])
        return h[k, np.arange(m) - s0[k]]

    def log_ratios(self, features: np.ndarray) -> np.ndarray:
        if self.pieces:
            raise ValueError(f"{self.path.name} predicts pieces; use full_start")
        x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))[None]
        mask = torch.ones(1, x.shape[1], dtype=torch.bool)
        with torch.inference_mode():
            y = self.model(x, mask)[0].numpy().astype(float)
        return np.clip(y, *LOG_RATIO_RANGE)

    def segment_times(self, waypoints, limits=None, corridor: float = 2.0, acceptance=2.0) -> np.ndarray:
        if self.pieces:
            return self.full_start(waypoints, limits, corridor, acceptance).segment_times
        f, ts = leg_features(waypoints, limits, corridor, float(np.mean(acceptance)))
        return ts * np.exp(self.log_ratios(f))

    def full_start(self, waypoints, limits=None, corridor: float = 2.0, acceptance=2.0):
        """planner.LegStart for plan_leg(start=...): pieces, segment times, corner cuts."""
        import planner
        w = np.asarray(waypoints, float)
        if not self.pieces:
            return planner.LegStart(self.segment_times(w, limits, corridor, acceptance), source=f"learned ({self.kind}, times)")
        f, _ = leg_features(w, limits, corridor, float(np.mean(acceptance)))
        p = piece_inputs(w, limits, corridor, acceptance)
        m = len(p["time"])
        h = self.encodings(f)
        if self.fast is not None:
            out = self.fast.piece_head(h, p["segment"], p["features"]).astype(float)
        else:
            with torch.inference_mode():
                out = self.model.piece_head(torch.from_numpy(h)[None], torch.zeros(m, dtype=torch.long),
                                            torch.from_numpy(p["segment"]).long(),
                                            torch.from_numpy(p["features"])).numpy().astype(float)
        T = p["time"] * np.exp(np.clip(out[:, 0], *PIECE_LOG_RANGE))
        off = out[:, 1:]
        lim = np.where(p["is_wp"], MAX_WP_OFFSET, MAX_IN_OFFSET)
        off *= np.minimum(1.0, lim / np.maximum(np.linalg.norm(off, axis=1), 1e-12))[:, None]
        Q = np.vstack([w[:1], p["base"] + np.einsum("mji,mj->mi", p["frames"], off) * p["scale"][:, None]])
        Q[-1] = w[-1]
        seg_t = np.bincount(p["segment"], weights=T, minlength=len(w) - 1)
        r = np.broadcast_to(np.asarray(acceptance, float), (len(w),))
        cuts = np.zeros((len(w), 3))
        end_of = np.cumsum(np.bincount(p["segment"], minlength=len(w) - 1))
        cuts[1:-1] = (Q[end_of[:-1]] - w[1:-1]) / r[1:-1, None]
        return planner.LegStart(seg_t, cuts, T, Q, source="learned")


@lru_cache(maxsize=4)
def load(model: str | None = None, weights: str | None = None) -> WarmStart:
    return WarmStart(weights if weights is not None else TIMEOPT_WEIGHTS_DIR / f"{model or DEFAULT_MODEL}.pt")


def _checked(waypoints) -> np.ndarray:
    w = np.asarray(waypoints, float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
        raise ValueError(f"waypoints have shape {w.shape}; pass an (N, 3) NED array with N >= 2.")
    return w


def segment_times(waypoints, limits=None, *, corridor: float = 2.0, acceptance=2.0,
                  model: str | None = None, weights: str | None = None) -> np.ndarray:
    """(N-1,) positive seconds per drawn segment (planner.plan_leg(segment_times=...)).

    waypoints (N, 3) NED metres without repeated consecutive points; limits: planner.LegLimits
    (default: PX4 mission defaults); corridor / acceptance as given to plan_leg (metres)."""
    return load(model, weights).segment_times(_checked(waypoints), limits, corridor, acceptance)


def full_start(waypoints, limits=None, corridor: float = 2.0, acceptance=2.0, *, model: str | None = None,
               weights: str | None = None):
    """planner.LegStart from the shipped (or the named) warm-start model; the planner's start
    provider "learned" (entry point group planner.starts)."""
    return load(model, weights).full_start(_checked(waypoints), limits, corridor, acceptance)


__all__ = ["WarmStart", "WeightsError", "full_start", "load", "segment_times"]
