"""Learned time allocation for planner.allocate(method="learned" | "learned+refine").

The entry points `learned` and `learned_refine` are registered with planner through the
"planner.allocators" entry-point group (pyproject.toml), so planner never imports models.
By default they load the shipped model named in models/weights/default.json; pass
`model="seed"` (a name under models/weights/) or `weights="path/to/file.pt"` for another.

A weight file comes with a JSON metadata file of the same stem that records its architecture
and the sha256 of the .pt; a missing, truncated or mismatched file is refused with a message
naming the file and what to do, never half-loaded.
"""
from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from .features import segment_tokens
from .weightfiles import WEIGHTS_DIR, WeightsError, _fail, read_metadata  # noqa: F401 (re-exported)
from .warmstart import full_start
from .nets import ARCHITECTURES, PerSizeMLP, build_model

SUPPORTED_VERSIONS = {1}
REFINE_ITERATIONS = 4   # Newton steps: -4.7 % vs BGD in ~5 ms on the test writers (8: -4.9 %, ~7 ms)


def _default_name() -> str:
    f = WEIGHTS_DIR / "default.json"
    try:
        return json.loads(f.read_text())["model"]
    except (OSError, ValueError, KeyError) as exc:
        raise WeightsError(f"{f} does not name the default model ({exc}); restore it (it holds "
                           '{"model": "<stem>"}) or pass model=<name>.') from None


class LearnedAllocator:
    """A loaded network: fractions(waypoints) -> (N-1,) positive, summing to 1."""

    def __init__(self, weights: Path | str):
        pt = Path(weights)
        meta_path, meta = read_metadata(pt)
        if meta.get("version") not in SUPPORTED_VERSIONS:
            raise _fail(meta_path, f"metadata version {meta.get('version')!r} is not one this code reads "
                                   f"({sorted(SUPPORTED_VERSIONS)})")
        blob = pt.read_bytes()
        if hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
            raise _fail(pt, "the file is truncated or is not the one its metadata describes (sha256 differs)")
        try:
            ck = torch.load(pt, map_location="cpu", weights_only=True)
            kind, config = ck["kind"], ck["config"]
            if kind not in ARCHITECTURES or kind != meta["architecture"]["kind"]:
                raise ValueError(f"architecture {kind!r} does not match the metadata's "
                                 f"{meta['architecture'].get('kind')!r}")
            self.model = build_model(kind, config)
            self.model.load_state_dict(ck["state_dict"])  # strict: every tensor present with its shape
        except Exception as exc:  # any unreadable/mismatched content is one user-facing error
            raise _fail(pt, f"its contents do not fit the model code ({type(exc).__name__}: {exc})") from None
        self.model.eval()
        self.meta = meta
        self.path = pt
        self.kind = kind

    def fractions(self, waypoints) -> np.ndarray:
        w = np.asarray(waypoints, dtype=float)
        m = w.shape[0] - 1
        if m == 1:
            return np.ones(1)
        tok = torch.from_numpy(segment_tokens(w))[None]
        mask = torch.ones(1, m, dtype=torch.bool)
        with torch.inference_mode():
            f = self.model(tok, mask)[0].numpy().astype(float)
        f = np.maximum(f, 1e-6)  # every segment keeps a positive time
        return f / f.sum()

    def __call__(self, waypoints, total_time: float, **_limits) -> np.ndarray:
        return self.fractions(waypoints) * float(total_time)


@lru_cache(maxsize=8)
def load(model: str | None = None, weights: str | None = None) -> LearnedAllocator:
    """The allocator for a shipped model name (default: models/weights/default.json) or a weights path."""
    if weights is not None:
        return LearnedAllocator(weights)
    return LearnedAllocator(WEIGHTS_DIR / f"{model or _default_name()}.pt")


def _mlp_fallback(alloc: LearnedAllocator, n: int) -> bool:
    m = alloc.model
    return isinstance(m, PerSizeMLP) and not (m.config["n_min"] <= n <= m.config["n_max"])


def learned(waypoints, total_time, *, model=None, weights=None, **_limits) -> np.ndarray:
    """Durations from the learned model, summing to total_time (planner entry point)."""
    alloc = load(model, weights)
    if _mlp_fallback(alloc, len(waypoints)):
        raise ValueError(f"the MLP baseline has no network for {len(waypoints)} waypoints; "
                         "use method='learned' with the default model or another allocator.")
    return alloc(np.asarray(waypoints, float), total_time)


def learned_refine(waypoints, total_time, *, model=None, weights=None, max_iter=REFINE_ITERATIONS,
                   vmax=5.0, amax=2.5, **options) -> np.ndarray:
    """The learned guess, then at most `max_iter` trust-region Newton steps (exact gradient and Hessian)
    of planner's optimal allocator."""
    import planner
    t0 = learned(waypoints, total_time, model=model, weights=weights)
    if len(t0) == 1:
        return t0
    return planner.allocate(waypoints, total_time, method="optimal", initial=t0, max_iter=max_iter,
                            vmax=vmax, amax=amax, **options)


# the time-optimal planner's learned start: planner reaches it through the entry point group
# planner.starts, or, where an install's metadata predates that group, through this module (the
# planner.allocators plugin named "learned")
timeopt_start = full_start
