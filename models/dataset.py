"""Build the labelled allocation dataset: waypoint sets from real handwriting, labelled with
planner's optimal and BGD allocations at TVP's total time.

    python -m models.dataset --out data/alloc.npz --train 16000 --workers 1
    python -m models.dataset --out data/alloc.npz --scheduler tcp://host:8786   # a Dask cluster

The sets are generated here (cheap, deterministic from the seed); labelling (the expensive
part) runs in chunks on a process pool or a Dask cluster. Each finished chunk is written as a
shard in `<out>.shards/`, so an interrupted build resumes where it stopped when run again
with the same parameters. At the end all shards are merged into one compressed .npz that
also records its generation parameters (array `params`, JSON).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .curves import DEFAULT_CORPUS, load_curves, collocate, split_writers, to_mission_scale

VERSION = 1
N_MAX = 40          # padding width: the longest sets (40 waypoints, the length-generalisation test)
VMAX, AMAX = 5.0, 2.5


@dataclass
class Part:
    name: str       # e.g. "train", "test30"
    split: str      # writer group: train / val / test
    size: int       # number of waypoint sets
    n_min: int
    n_max: int


@dataclass
class BuildParams:
    parts: list[Part]
    seed: int = 0
    frac_3d: float = 0.25       # share of sets lifted into 3D
    stroke_share: float = 0.5   # share of sets drawn from single strokes (else whole characters)
    chunk: int = 200
    corpus: str = str(DEFAULT_CORPUS)
    curve_limit: int | None = None   # use only the first k characters (tiny test builds)
    version: int = VERSION
    extra: dict = field(default_factory=dict)

    def key(self) -> str:
        """Fingerprint of everything that changes the sets, so shards of another build are never reused."""
        d = asdict(self)
        d.pop("extra")
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def default_parts(train: int, val: int | None = None, test: int | None = None) -> list[Part]:
    val = max(1, train // 16) if val is None else val
    test = max(1, train // 32) if test is None else test
    return [Part("train", "train", train, 3, 30), Part("val", "val", val, 3, 30),
            Part("test30", "test", test, 30, 30), Part("test40", "test", test, 40, 40)]


def generate_sets(params: BuildParams, curves=None) -> dict[str, np.ndarray]:
    """All unlabelled waypoint sets, deterministic in `params`. Returns padded arrays."""
    curves = curves or load_curves(params.corpus, limit=params.curve_limit)
    groups = split_writers(curves, params.seed)
    rng = np.random.default_rng(params.seed)
    rows = []
    for pi, part in enumerate(params.parts):
        pool = curves.of_writers(groups[part.split])
        lengths = np.array([len(curves.points[i]) for i in pool])
        strokes = curves.is_stroke[pool]
        made = 0
        for _ in range(50 * part.size + 100):
            if made == part.size:
                break
            n = int(rng.integers(part.n_min, part.n_max + 1))
            want_stroke = rng.random() < params.stroke_share
            ok = np.flatnonzero((lengths >= n) & (strokes == want_stroke))
            if ok.size == 0:
                ok = np.flatnonzero(lengths >= n)
                if ok.size == 0:
                    continue
            c = int(pool[rng.choice(ok)])
            w2 = collocate(curves.points[c], n, rng)
            if w2 is None:
                continue
            lift = rng.random() < params.frac_3d
            w = to_mission_scale(w2, rng, lift=lift).astype(np.float32)
            rows.append((pi, int(curves.writer[c]), c, 3 if lift else 2, w))
            made += 1
        if made < part.size:
            raise ValueError(f"part {part.name!r}: only {made} of {part.size} sets could be drawn from the "
                             f"{part.split} writers; ask for fewer sets or a wider waypoint range.")
    S = len(rows)
    W = np.zeros((S, N_MAX, 3), np.float32)
    n_wp = np.zeros(S, np.int16)
    for i, r in enumerate(rows):
        W[i, :len(r[4])] = r[4]
        n_wp[i] = len(r[4])
    return {"waypoints": W, "n_waypoints": n_wp, "part": np.array([r[0] for r in rows], np.int8),
            "writer": np.array([r[1] for r in rows], np.int16), "curve": np.array([r[2] for r in rows], np.int32),
            "dim": np.array([r[3] for r in rows], np.int8), "writers": np.array(curves.writers)}


def label_chunk(waypoints: np.ndarray, n_wp: np.ndarray, dims: np.ndarray) -> dict[str, np.ndarray]:
    """Optimal and BGD fractions, their costs and compute times, at TVP's total time. Runs in workers."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import planner
    from planner.allocation import tvp_durations
    S = len(n_wp)
    out = {k: np.zeros((S, N_MAX - 1), np.float32) for k in ("frac_opt", "frac_bgd")}
    for k in ("total_time", "J_opt", "J_bgd", "J_tvp", "sec_opt", "sec_bgd"):
        out[k] = np.zeros(S)
    for i in range(S):
        w = waypoints[i, :n_wp[i], :dims[i]].astype(float)
        T = float(tvp_durations(w, VMAX, AMAX).sum())
        t0 = time.perf_counter()
        t_opt = planner.allocate(w, T, method="optimal")
        t1 = time.perf_counter()
        t_bgd = planner.allocate(w, T, method="bgd")
        t2 = time.perf_counter()
        m = len(t_opt)
        out["total_time"][i] = T
        out["frac_opt"][i, :m] = t_opt / T
        out["frac_bgd"][i, :m] = t_bgd / T
        out["J_opt"][i] = planner.cost_and_gradient(w, t_opt)[0]
        out["J_bgd"][i] = planner.cost_and_gradient(w, t_bgd)[0]
        out["J_tvp"][i] = planner.cost_and_gradient(w, planner.allocate(w, T, method="tvp"))[0]
        out["sec_opt"][i], out["sec_bgd"][i] = t1 - t0, t2 - t1
    return out


def _executor(workers: int, scheduler: str | None):
    if scheduler:
        from dask.distributed import Client
        return Client(scheduler)
    return ProcessPoolExecutor(max_workers=workers)


def build(params: BuildParams, out: Path | str, *, workers: int = 1, scheduler: str | None = None,
          progress: bool = True) -> Path:
    """Generate, label (in parallel, resumably) and merge; returns the dataset path."""
    out = Path(out)
    shard_dir = out.with_name(out.name + ".shards") / params.key()
    shard_dir.mkdir(parents=True, exist_ok=True)
    sets = generate_sets(params)
    S = len(sets["n_waypoints"])
    chunks = [(a, min(a + params.chunk, S)) for a in range(0, S, params.chunk)]
    todo = [c for c in chunks if not (shard_dir / f"{c[0]:08d}.npz").is_file()]
    from tqdm import tqdm
    bar = tqdm(total=S, initial=S - sum(b - a for a, b in todo), desc="labelling", unit="set",
               disable=not progress, file=sys.stderr)
    ex = _executor(workers, scheduler)
    try:
        futs = {ex.submit(label_chunk, sets["waypoints"][a:b], sets["n_waypoints"][a:b], sets["dim"][a:b]): (a, b)
                for a, b in todo}
        pending = as_completed(futs) if not scheduler else _dask_as_completed(futs)
        for f in pending:
            a, b = futs[f]
            res = f.result()
            tmp = shard_dir / f"{a:08d}.tmp.npz"
            np.savez(tmp, **res)
            tmp.replace(shard_dir / f"{a:08d}.npz")  # atomic: a shard is either whole or absent
            bar.update(b - a)
    finally:
        bar.close()
        (ex.close() if scheduler else ex.shutdown(cancel_futures=True))
    labels = [np.load(shard_dir / f"{a:08d}.npz") for a, _ in chunks]
    merged = dict(sets)
    for k in labels[0].files:
        merged[k] = np.concatenate([z[k] for z in labels])
    meta = asdict(params)
    meta.update(part_names=[p.name for p in params.parts], n_sets=S, built=time.strftime("%Y-%m-%dT%H:%M:%S"),
                label_seconds=float(merged["sec_opt"].sum() + merged["sec_bgd"].sum()), vmax=VMAX, amax=AMAX)
    merged["params"] = np.array(json.dumps(meta))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **merged)
    tmp.replace(out)
    return out


def _dask_as_completed(futs):
    from dask.distributed import as_completed as dac
    return dac(list(futs))


class Dataset:
    """A built dataset file: arrays plus the generation parameters."""

    def __init__(self, path: Path | str):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset {path} not found; build it with `python -m models.dataset --out {path}`.")
        try:
            with np.load(path) as z:
                self.arrays = {k: z[k] for k in z.files}
        except Exception as exc:
            raise ValueError(f"dataset {path} could not be read ({exc}); delete it and build it again.") from None
        self.path = path
        self.params = json.loads(str(self.arrays["params"]))
        self.part_names = self.params["part_names"]

    def __getitem__(self, key):
        return self.arrays[key]

    @property
    def valid(self) -> np.ndarray:
        """Rows whose labels are usable: finite positive costs and fractions summing to 1 (a
        labelling run that overflowed is dropped, not learned from)."""
        a = self.arrays
        ok = np.isfinite(a["J_opt"]) & np.isfinite(a["J_bgd"]) & np.isfinite(a["J_tvp"]) & (a["J_opt"] > 0) & (a["J_bgd"] > 0)
        for k in ("frac_opt", "frac_bgd"):
            ok &= np.isfinite(a[k]).all(axis=1) & (np.abs(a[k].sum(axis=1) - 1) < 1e-3)
        return ok

    def indices(self, part: str) -> np.ndarray:
        """Usable rows of one part (see `valid`)."""
        if part not in self.part_names:
            raise ValueError(f"dataset {self.path} has no part {part!r} (it has {', '.join(self.part_names)}); rebuild it.")
        return np.flatnonzero((self.arrays["part"] == self.part_names.index(part)) & self.valid)

    def waypoints(self, i: int) -> np.ndarray:
        return self.arrays["waypoints"][i, :self.arrays["n_waypoints"][i], :self.arrays["dim"][i]].astype(float)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.dataset", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="dataset file to write (.npz)")
    ap.add_argument("--train", type=int, default=16000, help="training sets (N in 3..30)")
    ap.add_argument("--val", type=int, default=None, help="validation sets (default train/16)")
    ap.add_argument("--test", type=int, default=None, help="test sets at each of 30 and 40 waypoints (default train/32)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frac-3d", type=float, default=0.25)
    ap.add_argument("--chunk", type=int, default=200, help="sets per shard (the unit of resumption)")
    ap.add_argument("--workers", type=int, default=1, help="local worker processes")
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address; labels on that cluster instead")
    ap.add_argument("--corpus", default=str(DEFAULT_CORPUS))
    ap.add_argument("--curve-limit", type=int, default=None, help="use only the first K characters")
    a = ap.parse_args(argv)
    p = BuildParams(default_parts(a.train, a.val, a.test), seed=a.seed, frac_3d=a.frac_3d, chunk=a.chunk,
                    corpus=a.corpus, curve_limit=a.curve_limit)
    t0 = time.time()
    try:
        path = build(p, a.out, workers=a.workers, scheduler=a.scheduler)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({len(Dataset(path)['n_waypoints'])} sets) in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
