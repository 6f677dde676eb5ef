"""Labelled data for the time-optimal planner's warm start (issue 13): legs labelled with the
converged per-segment times of planner.plan_leg (cold start).

    python -m models.timeopt_data --out data/timeopt.npz --train 4000 --val 300

Sets: half handwriting curves (UNIPEN, writers split as models.curves does: train / val / test
writers disjoint), collocated to 3..30 waypoints and placed at a 40..400 m extent (a quarter
lifted to 3D), half generated missions (models.mission_shapes: surveys, corridor scans, random
3D routes). Limits: PX4 mission defaults (planner.LegLimits()) for 70 % of the sets, the rest a
random variation (speeds, accelerations and jerk each scaled 0.5..2).

Label per drawn segment i: y_i = log(T_i / ts_i), T_i the sum of segment i's piece durations in
plan_leg's result (report.piece_segment), ts_i its S-curve time (plan_leg's cold start). plan_leg
runs cold with --label-iter iterations (default 200: well past the 100 the companion uses, so
the labels are close to converged). Labelling runs in chunks; each finished chunk is a shard in
<out>.shards/<key>/, so a run that is stopped resumes where it was when run again.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .curves import DEFAULT_CORPUS, collocate, load_curves, split_writers, to_mission_scale
from .mission_shapes import KINDS, mission

VERSION = 2  # 2: corner cuts and the converged pieces stored too
N_MAX = 101            # padding width (bench sets go to 100 waypoints)
LIMIT_KEYS = ("v_horizontal", "v_up", "v_down", "a_horizontal", "a_up", "a_down", "jerk")
CORRIDOR = ACCEPTANCE = 2.0
SOURCES = ("handwriting",) + KINDS


@dataclass
class TimeoptParams:
    train: int = 4000
    val: int = 300
    seed: int = 0
    n_min: int = 3
    n_max: int = 30
    hand_share: float = 0.5
    vary_limits: float = 0.3
    label_iter: int = 200
    chunk: int = 100
    corpus: str = str(DEFAULT_CORPUS)
    curve_limit: int | None = None
    version: int = VERSION

    def key(self) -> str:
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


def random_limits(rng, vary: float):
    """PX4 defaults, or with probability `vary` each limit scaled by a log-uniform 0.5..2."""
    import planner
    if rng.random() >= vary:
        return planner.LegLimits()
    base = planner.LegLimits()
    return planner.LegLimits(**{k: getattr(base, k) * float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
                                for k in LIMIT_KEYS})


def handwriting_leg(curves, pool, rng, n: int, extent=(40.0, 400.0), min_seg: float = 1.0):
    """One handwriting curve from `pool` collocated to n waypoints, in NED metres (None: retry)."""
    lengths = np.array([len(curves.points[i]) for i in pool])
    ok = np.flatnonzero(lengths >= n)
    if ok.size == 0:
        return None
    c = int(pool[rng.choice(ok)])
    w2 = collocate(curves.points[c], n, rng)
    if w2 is None:
        return None
    w = to_mission_scale(w2, rng, extent=extent, lift=rng.random() < 0.25)
    w[:, 2] = -rng.uniform(10, 50) - w[:, 2]
    if np.linalg.norm(np.diff(w, axis=0), axis=1).min() < min_seg:
        return None
    return w, int(curves.writer[c])


def draw_sets(rng, count: int, n_min: int, n_max: int, hand_share: float, vary: float, curves=None, pool=None):
    """`count` (source, writer, waypoints, limits) tuples; handwriting from `pool` (curve indices)."""
    out = []
    while len(out) < count:
        n = int(rng.integers(n_min, n_max + 1))
        lim = random_limits(rng, vary)
        if curves is not None and rng.random() < hand_share:
            r = handwriting_leg(curves, pool, rng, n)
            if r is None:
                continue
            out.append(("handwriting", r[1], r[0], lim))
        else:
            kind, w = mission(rng, n)
            if len(w) < 2:
                continue
            out.append((kind, -1, w, lim))
    return out


def generate(params: TimeoptParams, curves=None) -> dict[str, np.ndarray]:
    curves = curves or load_curves(params.corpus, limit=params.curve_limit)
    groups = split_writers(curves, params.seed)
    rng = np.random.default_rng(params.seed + 1000)
    rows = []
    # validation sets first: a build stopped part-way still has them
    for part, split, size in ((1, "val", params.val), (0, "train", params.train)):
        pool = curves.of_writers(groups[split])
        for r in draw_sets(rng, size, params.n_min, params.n_max, params.hand_share, params.vary_limits, curves, pool):
            rows.append((part,) + r)
    S = len(rows)
    W = np.zeros((S, N_MAX, 3), np.float32)
    n_wp = np.zeros(S, np.int16)
    lim = np.zeros((S, len(LIMIT_KEYS)))
    for i, r in enumerate(rows):
        W[i, :len(r[3])] = r[3]
        n_wp[i] = len(r[3])
        lim[i] = [getattr(r[4], k) for k in LIMIT_KEYS]
    return dict(waypoints=W, n_waypoints=n_wp, limits=lim, part=np.array([r[0] for r in rows], np.int8),
                source=np.array([SOURCES.index(r[1]) for r in rows], np.int8),
                writer=np.array([r[2] for r in rows], np.int32))


def label_one(w: np.ndarray, limits, max_iter: int) -> dict:
    """plan_leg cold: per-segment converged seconds, each interior waypoint's corner cut (its
    offset from the drawn waypoint in units of the acceptance radius, NED axes), the pieces and
    the plan's figures."""
    import planner
    t0 = time.perf_counter()
    tr = planner.plan_leg(w, limits=limits, corridor=CORRIDOR, acceptance=ACCEPTANCE, max_iter=max_iter)
    sec = time.perf_counter() - t0
    r = tr.report
    seg = np.bincount(r.piece_segment, weights=tr.durations, minlength=len(w) - 1)
    end_of = np.cumsum(np.bincount(r.piece_segment, minlength=len(w) - 1))   # piece point ending each segment
    cut = (tr.waypoints[end_of[:-1]] - w[1:-1]) / ACCEPTANCE
    return dict(seg_time=seg, cut=cut, piece_T=np.asarray(tr.durations), piece_Q=np.asarray(tr.waypoints),
                piece_seg=np.asarray(r.piece_segment), total_time=r.total_time, cost=float(tr.cost),
                stop_and_go=r.stop_and_go_time, iterations=r.iterations,
                seconds=sec, fallback=any("every waypoint" in x for x in r.repairs), within=r.within_limits)


def label_chunk(W, n_wp, lim, max_iter: int) -> dict[str, np.ndarray]:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import planner
    S = len(n_wp)
    out = dict(seg_time=np.zeros((S, N_MAX - 1)), cut=np.zeros((S, N_MAX, 3), np.float32), total_time=np.zeros(S),
               cost=np.zeros(S), stop_and_go=np.zeros(S), iterations=np.zeros(S, np.int32), seconds=np.zeros(S),
               fallback=np.zeros(S, bool), within=np.zeros(S, bool), ok=np.zeros(S, bool),
               n_pieces=np.zeros(S, np.int32))
    pT, pQ, pS = [], [], []
    for i in range(S):
        w = W[i, :n_wp[i]].astype(float)
        try:
            r = label_one(w, planner.LegLimits(*lim[i]), max_iter)
        except Exception as exc:  # an unplannable set is recorded as unusable, not fatal
            print(f"set skipped: {type(exc).__name__}: {exc}", file=sys.stderr)
            continue
        out["seg_time"][i, :n_wp[i] - 1] = r.pop("seg_time")
        out["cut"][i, 1:n_wp[i] - 1] = r.pop("cut")
        pT.append(r.pop("piece_T")); pS.append(r.pop("piece_seg")); pQ.append(r.pop("piece_Q")[1:])
        out["n_pieces"][i] = len(pT[-1])
        for k, v in r.items():
            out[k][i] = v
        out["ok"][i] = True
    # the converged pieces, concatenated (set i's are n_pieces[i] rows; its first point is waypoint 0)
    out["piece_T"] = np.concatenate(pT) if pT else np.zeros(0)
    out["piece_Q"] = (np.concatenate(pQ) if pQ else np.zeros((0, 3))).astype(np.float32)
    out["piece_seg"] = (np.concatenate(pS) if pS else np.zeros(0)).astype(np.int16)
    return out


def build(params: TimeoptParams, out: Path | str, progress: bool = True) -> Path:
    out = Path(out)
    shard_dir = out.with_name(out.name + ".shards") / params.key()
    shard_dir.mkdir(parents=True, exist_ok=True)
    sets = generate(params)
    S = len(sets["n_waypoints"])
    chunks = [(a, min(a + params.chunk, S)) for a in range(0, S, params.chunk)]
    todo = [c for c in chunks if not (shard_dir / f"{c[0]:08d}.npz").is_file()]
    from tqdm import tqdm
    bar = tqdm(total=S, initial=S - sum(b - a for a, b in todo), desc="plan_leg labels", unit="set",
               disable=not progress, file=sys.stderr)
    try:
        for a, b in todo:
            res = label_chunk(sets["waypoints"][a:b], sets["n_waypoints"][a:b], sets["limits"][a:b], params.label_iter)
            tmp = shard_dir / f"{a:08d}.tmp.npz"
            np.savez(tmp, **res)
            tmp.replace(shard_dir / f"{a:08d}.npz")
            bar.update(b - a)
    finally:
        bar.close()
    labels = [np.load(shard_dir / f"{a:08d}.npz") for a, _ in chunks]
    merged = dict(sets)
    for k in labels[0].files:
        merged[k] = np.concatenate([z[k] for z in labels])  # the piece arrays too: n_pieces gives each set's
    meta = asdict(params)
    meta.update(n_sets=S, built=time.strftime("%Y-%m-%dT%H:%M:%S"), label_seconds=float(merged["seconds"].sum()),
                sources=list(SOURCES), limit_keys=list(LIMIT_KEYS), corridor=CORRIDOR, acceptance=ACCEPTANCE)
    merged["params"] = np.array(json.dumps(meta))
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **merged)
    tmp.replace(out)
    return out


class TimeoptDataset:
    def __init__(self, path):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset {path} not found; build it with `python -m models.timeopt_data --out {path}`.")
        with np.load(path) as z:
            self.a = {k: z[k] for k in z.files}
        self.path = path
        self.params = json.loads(str(self.a["params"]))

    def rows(self, part: str) -> np.ndarray:
        p = {"train": 0, "val": 1}[part]
        return np.flatnonzero((self.a["part"] == p) & self.a["ok"] & ~self.a["fallback"])

    def waypoints(self, i):
        return self.a["waypoints"][i, :self.a["n_waypoints"][i]].astype(float)

    def limits(self, i):
        import planner
        return planner.LegLimits(*self.a["limits"][i])

    def seg_time(self, i):
        return self.a["seg_time"][i, :self.a["n_waypoints"][i] - 1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.timeopt_data", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--train", type=int, default=4000)
    ap.add_argument("--val", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--label-iter", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--n-max", type=int, default=30)
    ap.add_argument("--corpus", default=str(DEFAULT_CORPUS))
    ap.add_argument("--curve-limit", type=int, default=None)
    a = ap.parse_args(argv)
    p = TimeoptParams(train=a.train, val=a.val, seed=a.seed, label_iter=a.label_iter, chunk=a.chunk, n_max=a.n_max,
                      corpus=a.corpus, curve_limit=a.curve_limit)
    t0 = time.time()
    try:
        path = build(p, a.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({len(TimeoptDataset(path).a['n_waypoints'])} sets) in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
