"""Handwriting curves from the UNIPEN corpus and seed-style waypoint collocation.

A curve is either one pen-down stroke or a whole character with its strokes joined in
writing order; zero-length steps (the tablet repeats points at 200 Hz) are dropped. Writers
(contributor folders) are split into disjoint train / val / test groups so that evaluation
is on handwriting the models never saw.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_CORPUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "unipen" / "unipen_r01_v07_chars.npz"
SPLITS = ("train", "val", "test")


@dataclass
class CurveSet:
    points: list[np.ndarray]      # each (K, 2) float64, no zero-length steps
    writer: np.ndarray            # (n_curves,) writer index into `writers`
    is_stroke: np.ndarray         # (n_curves,) True for a single stroke, False for a whole character
    writers: list[str]

    def of_writers(self, names) -> np.ndarray:
        """Indices of the curves written by `names`."""
        wanted = np.isin(np.asarray(self.writers), list(names))
        return np.flatnonzero(wanted[self.writer])


def _dedup(p: np.ndarray) -> np.ndarray:
    keep = np.r_[True, np.any(p[1:] != p[:-1], axis=1)]
    return p[keep]


def load_curves(path: Path | str = DEFAULT_CORPUS, min_points: int = 3, limit: int | None = None) -> CurveSet:
    """Strokes and whole characters with at least `min_points` points (`limit`: only that many characters)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"handwriting corpus {path} not found; pass --corpus with the path of "
                                "unipen_r01_v07_chars.npz (see shared/data/unipen/README.md).")
    with np.load(path) as z:
        pts, ss, cs, wr = z["points"], z["stroke_start"], z["sample_start"], z["writer"]
    writers = sorted(set(wr.tolist()))
    widx = {w: i for i, w in enumerate(writers)}
    curves, writer, is_stroke = [], [], []
    n_all = len(cs) - 1
    # a limit takes evenly spaced characters, so every writer stays represented
    chars = range(n_all) if limit is None else np.unique(np.linspace(0, n_all - 1, min(limit, n_all)).astype(int))
    for c in chars:
        wi = widx[wr[c]]
        strokes = [pts[ss[k]:ss[k + 1]] for k in range(cs[c], cs[c + 1])]
        whole = _dedup(np.concatenate(strokes).astype(float))
        if len(whole) >= min_points:
            curves.append(whole); writer.append(wi); is_stroke.append(False)
        if len(strokes) > 1:  # a one-stroke character is its own stroke already
            for s in strokes:
                s = _dedup(s.astype(float))
                if len(s) >= min_points:
                    curves.append(s); writer.append(wi); is_stroke.append(True)
    return CurveSet(curves, np.asarray(writer), np.asarray(is_stroke), writers)


def split_writers(curves: CurveSet, seed: int = 0, fractions=(0.15, 0.10)) -> dict[str, list[str]]:
    """Disjoint writer groups: test and val take writers (in a seeded random order) until they
    hold `fractions` of the curves; train gets the rest."""
    rng = np.random.default_rng(seed)
    counts = np.bincount(curves.writer, minlength=len(curves.writers))
    order = rng.permutation(len(curves.writers))
    total = counts.sum()
    groups = {"test": [], "val": [], "train": []}
    filled = {"test": 0, "val": 0}
    for i in order:
        name = curves.writers[i]
        for g, f in zip(("test", "val"), fractions):
            if filled[g] < f * total and counts[i] <= 2 * f * total:
                groups[g].append(name); filled[g] += counts[i]
                break
        else:
            groups["train"].append(name)
    return groups


def collocate(curve: np.ndarray, n: int, rng: np.random.Generator, tries: int = 20) -> np.ndarray | None:
    """n waypoints from a curve the seed way: first and last point kept, n-2 others at random,
    in curve order. None when the curve is too short or every try repeats a point."""
    k = len(curve)
    if k < n:
        return None
    for _ in range(tries):
        inner = np.sort(rng.choice(np.arange(1, k - 1), n - 2, replace=False))
        w = curve[np.r_[0, inner, k - 1]]
        if np.all(np.any(w[1:] != w[:-1], axis=1)):  # a joined character can revisit a point
            return w
    return None


def to_mission_scale(w2: np.ndarray, rng: np.random.Generator, extent=(20.0, 200.0),
                     lift: bool = False, lift_ratio=(0.1, 0.4)) -> np.ndarray:
    """Place a 2D curve in metres: a random rotation, a log-uniform largest extent, and, with
    `lift`, a smooth altitude profile (two random sinusoids in arc length) so the set is 3D."""
    w = w2 - w2.mean(axis=0)
    a = rng.uniform(0, 2 * np.pi)
    w = w @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    size = np.exp(rng.uniform(np.log(extent[0]), np.log(extent[1])))
    w = w * (size / max(np.ptp(w, axis=0).max(), 1e-12))
    z = np.zeros(len(w))
    if lift:
        s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))]
        s = s / s[-1]
        amp = size * rng.uniform(*lift_ratio)
        for _ in range(2):
            z += amp / 2 * np.sin(2 * np.pi * rng.uniform(0.3, 2.0) * s + rng.uniform(0, 2 * np.pi))
    return np.c_[w, z]
