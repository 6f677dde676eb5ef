"""Learned warm start for the time-optimal corridor planner:

    import planner, models.warmstart as ws
    traj = planner.plan_leg(w, limits=lim, segment_times=ws.segment_times(w, lim))

segment_times(waypoints, limits) -> (N-1,) seconds per drawn segment: each segment's S-curve time
at the limits times exp(y), y the network's predicted log ratio of the converged time to it
(models.timeopt_features, trained by models.timeopt_train on plan_leg's own results). The
shipped model is models/weights/timeopt/timeopt_conv.pt (metadata and sha256 in its .json,
checked on load as for the fixed-time allocators). It lives in a sub-folder so that the tools
that load every models/weights/*.pt as a fixed-time allocator (models.evaluate, bench/models.py)
do not meet it.
"""
from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .allocator import WEIGHTS_DIR, WeightsError, _fail, read_metadata
from .timeopt_features import leg_features
from .timeopt_nets import TIMEOPT_ARCHITECTURES, build_timeopt_model
from .timeopt_train import TASK

DEFAULT_MODEL = "timeopt_conv"
TIMEOPT_WEIGHTS_DIR = WEIGHTS_DIR / "timeopt"
# a predicted ratio is kept within these bounds (a segment's time from 1/20 to 3x its S-curve time)
LOG_RATIO_RANGE = (np.log(0.05), np.log(3.0))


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

    def log_ratios(self, features: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))[None]
        mask = torch.ones(1, x.shape[1], dtype=torch.bool)
        with torch.inference_mode():
            y = self.model(x, mask)[0].numpy().astype(float)
        return np.clip(y, *LOG_RATIO_RANGE)

    def segment_times(self, waypoints, limits=None, corridor: float = 2.0, acceptance: float = 2.0) -> np.ndarray:
        f, ts = leg_features(waypoints, limits, corridor, acceptance)
        return ts * np.exp(self.log_ratios(f))


@lru_cache(maxsize=4)
def load(model: str | None = None, weights: str | None = None) -> WarmStart:
    return WarmStart(weights if weights is not None else TIMEOPT_WEIGHTS_DIR / f"{model or DEFAULT_MODEL}.pt")


def segment_times(waypoints, limits=None, *, corridor: float = 2.0, acceptance: float = 2.0,
                  model: str | None = None, weights: str | None = None) -> np.ndarray:
    """(N-1,) positive seconds per drawn segment for planner.plan_leg(segment_times=...).

    waypoints (N, 3) NED metres without repeated consecutive points; limits: planner.LegLimits
    (default: PX4 mission defaults); corridor / acceptance as given to plan_leg (metres)."""
    w = np.asarray(waypoints, float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
        raise ValueError(f"waypoints have shape {w.shape}; pass an (N, 3) NED array with N >= 2.")
    return load(model, weights).segment_times(w, limits, corridor, acceptance)


__all__ = ["WarmStart", "WeightsError", "load", "segment_times"]
