"""Build a labelled dataset for one of the two learning targets (the one pipeline: this
module builds, models.train trains, models.evaluate / bench evaluate, each with --target):

* fractions (default): waypoint sets from real handwriting, labelled with planner's optimal and
  BGD allocations at TVP's total time (the fixed-total-time allocators, the seed paper's task);
* timeopt: handwriting and generated mission legs labelled with planner.plan_leg's converged
  plans (the time-optimal planner's warm start; section "target timeopt" below).

    python -m models.dataset --out data/alloc.npz --train 16000 --workers 1
    python -m models.dataset --out data/alloc.npz --scheduler tcp://host:8786   # a Dask cluster
    python -m models.dataset --target timeopt --out data/timeopt.npz --train 2400 --val 300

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
from .mission_shapes import KINDS, mission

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
    target = "fractions"   # a class attribute: not part of the build's key

    def key(self) -> str:
        """Fingerprint of everything that changes the sets, so shards of another build are never reused."""
        d = asdict(self)
        d.pop("extra")
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]

    def generate(self):
        return generate_sets(self)

    def label_job(self, sets, a, b):
        return label_chunk, (sets["waypoints"][a:b], sets["n_waypoints"][a:b], sets["dim"][a:b])

    def meta(self, merged) -> dict:
        return dict(part_names=[p.name for p in self.parts], vmax=VMAX, amax=AMAX,
                    label_seconds=float(merged["sec_opt"].sum() + merged["sec_bgd"].sum()))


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


def build(params, out: Path | str, *, workers: int = 1, scheduler: str | None = None,
          progress: bool = True) -> Path:
    """Generate, label (in parallel, resumably) and merge; returns the dataset path. params: a
    BuildParams (target fractions) or TimeoptParams (target timeopt): what the sets are and how
    a chunk of them is labelled."""
    out = Path(out)
    shard_dir = out.with_name(out.name + ".shards") / params.key()
    shard_dir.mkdir(parents=True, exist_ok=True)
    sets = params.generate()
    S = len(sets["n_waypoints"])
    chunks = [(a, min(a + params.chunk, S)) for a in range(0, S, params.chunk)]
    todo = [c for c in chunks if not (shard_dir / f"{c[0]:08d}.npz").is_file()]
    from tqdm import tqdm
    bar = tqdm(total=S, initial=S - sum(b - a for a, b in todo), desc="labelling", unit="set",
               disable=not progress, file=sys.stderr)
    ex = _executor(workers, scheduler)
    try:
        futs = {ex.submit(*_job(params, sets, a, b)): (a, b) for a, b in todo}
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
    meta.update(target=params.target, n_sets=S, built=time.strftime("%Y-%m-%dT%H:%M:%S"), **params.meta(merged))
    merged["params"] = np.array(json.dumps(meta))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **merged)
    tmp.replace(out)
    return out


def _job(params, sets, a, b):
    fn, args = params.label_job(sets, a, b)
    return (fn,) + args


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


# ---------------------------------------------------------------------------------------------
# target "timeopt": legs labelled with planner.plan_leg's converged plans (its warm start)
#
#     python -m models.dataset --target timeopt --out data/timeopt.npz --train 2400 --val 300
#
# Sets: half handwriting curves (UNIPEN, writers split as models.curves does: train / val / test
# writers disjoint), collocated to 3..30 waypoints and placed at a 40..400 m extent (a quarter
# lifted to 3D), half generated missions (models.mission_shapes: surveys, corridor scans, random
# 3D routes). Limits: PX4 mission defaults (planner.LegLimits()) for 70 % of the sets, the rest a
# random variation (speeds, accelerations and jerk each scaled 0.5..2). Labels: plan_leg cold
# with --label-iter iterations (default 200, twice the old fixed count, so close to converged):
# per drawn segment its time, per interior waypoint its corner cut (NED offset in acceptance
# radii), and every converged piece (duration, end point, drawn segment; n_pieces per set),
# from which models.training_data derives the per-piece targets.
# --label-start best also plans each leg from the shipped learned start and keeps the plan of
# the lower objective (rho T + J): from its start plan_leg reaches optima 1-9 % faster than from
# the hand-made one (models/RESULTS.md, curves at k = 100), which a cold label never shows the
# network. The label then depends on the model that was shipped when it was built (recorded in
# the parameters); a leg whose learned plan does not use today's piece split keeps the cold one.

TIMEOPT_VERSION = 2  # 2: corner cuts and the converged pieces stored too
TIMEOPT_N_MAX = 101            # padding width (bench sets go to 100 waypoints)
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
    draw: int = 0            # another draw of sets with the same writer split (more data, no leak)
    label_start: str = "hand-made"   # or "best": the better of the hand-made and the learned start's plans
    version: int = TIMEOPT_VERSION
    target = "timeopt"

    def key(self) -> str:
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]

    def generate(self):
        return generate_timeopt_sets(self)

    def label_job(self, sets, a, b):
        return label_timeopt_chunk, (sets["waypoints"][a:b], sets["n_waypoints"][a:b], sets["limits"][a:b], self.label_iter,
                                     self.label_start)

    def meta(self, merged) -> dict:
        return dict(label_seconds=float(merged["seconds"].sum()), sources=list(SOURCES), limit_keys=list(LIMIT_KEYS),
                    corridor=CORRIDOR, acceptance=ACCEPTANCE)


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


def generate_timeopt_sets(params: TimeoptParams, curves=None) -> dict[str, np.ndarray]:
    curves = curves or load_curves(params.corpus, limit=params.curve_limit)
    groups = split_writers(curves, params.seed)
    rng = np.random.default_rng(params.seed + 1000 + 7919 * params.draw)
    rows = []
    # validation sets first: a build stopped part-way still has them
    for part, split, size in ((1, "val", params.val), (0, "train", params.train)):
        pool = curves.of_writers(groups[split])
        for r in draw_sets(rng, size, params.n_min, params.n_max, params.hand_share, params.vary_limits, curves, pool):
            rows.append((part,) + r)
    S = len(rows)
    W = np.zeros((S, TIMEOPT_N_MAX, 3), np.float32)
    n_wp = np.zeros(S, np.int16)
    lim = np.zeros((S, len(LIMIT_KEYS)))
    for i, r in enumerate(rows):
        W[i, :len(r[3])] = r[3]
        n_wp[i] = len(r[3])
        lim[i] = [getattr(r[4], k) for k in LIMIT_KEYS]
    return dict(waypoints=W, n_waypoints=n_wp, limits=lim, part=np.array([r[0] for r in rows], np.int8),
                source=np.array([SOURCES.index(r[1]) for r in rows], np.int8),
                writer=np.array([r[2] for r in rows], np.int32))


LABEL_CONV_TOL = 1e-4   # the labels' convergence stop, whichever start (CONV_TOL_GIVEN is the flown one's)
RHO = 1000.0            # plan_leg's default weight of time against snap
LABEL_STARTS = {"hand-made": "cold start",   # --label-start: what each label is planned from
                "best": "the better (rho T + J) of the cold and the then shipped learned start"}


def label_one(w: np.ndarray, limits, max_iter: int, label_start: str = "hand-made") -> dict:
    """plan_leg to convergence: per-segment converged seconds, each interior waypoint's corner cut
    (its offset from the drawn waypoint in units of the acceptance radius, NED axes), the pieces
    and the plan's figures. label_start "best": planned from the hand-made and from the learned
    start, the plan of the lower objective kept (`start` says which)."""
    import planner
    t0 = time.perf_counter()
    kw = dict(limits=limits, corridor=CORRIDOR, acceptance=ACCEPTANCE, max_iter=max_iter, conv_tol=LABEL_CONV_TOL, rho=RHO)
    tr = planner.plan_leg(w, **kw)
    src = 0
    if label_start == "best":
        learned = planner.plan_leg(w, start="learned", **kw)
        same_split = len(learned.durations) == len(tr.durations)
        objective = lambda t: RHO * t.report.total_time + t.cost   # plan_leg's rho T + J (cost: the snap J)
        if (same_split and learned.report.within_limits and learned.report.start == "learned"
                and objective(learned) < objective(tr)):
            tr, src = learned, 1
    sec = time.perf_counter() - t0
    r = tr.report
    seg = np.bincount(r.piece_segment, weights=tr.durations, minlength=len(w) - 1)
    end_of = np.cumsum(np.bincount(r.piece_segment, minlength=len(w) - 1))   # piece point ending each segment
    cut = (tr.waypoints[end_of[:-1]] - w[1:-1]) / ACCEPTANCE
    return dict(seg_time=seg, cut=cut, piece_T=np.asarray(tr.durations), piece_Q=np.asarray(tr.waypoints),
                piece_seg=np.asarray(r.piece_segment), total_time=r.total_time, cost=float(tr.cost),
                stop_and_go=r.stop_and_go_time, iterations=r.iterations,
                seconds=sec, fallback=any("every waypoint" in x for x in r.repairs), within=r.within_limits,
                label_source=src)


def label_timeopt_chunk(W, n_wp, lim, max_iter: int, label_start: str = "hand-made") -> dict[str, np.ndarray]:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import planner
    S = len(n_wp)
    out = dict(seg_time=np.zeros((S, TIMEOPT_N_MAX - 1)), cut=np.zeros((S, TIMEOPT_N_MAX, 3), np.float32), total_time=np.zeros(S),
               cost=np.zeros(S), stop_and_go=np.zeros(S), iterations=np.zeros(S, np.int32), seconds=np.zeros(S),
               fallback=np.zeros(S, bool), within=np.zeros(S, bool), ok=np.zeros(S, bool),
               n_pieces=np.zeros(S, np.int32), label_source=np.zeros(S, np.int8))
    pT, pQ, pS = [], [], []
    for i in range(S):
        w = W[i, :n_wp[i]].astype(float)
        try:
            r = label_one(w, planner.LegLimits(*lim[i]), max_iter, label_start)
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


class TimeoptDataset:
    def __init__(self, path):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset {path} not found; build it with "
                                    f"`python -m models.dataset --target timeopt --out {path}`.")
        with np.load(path) as z:
            self.a = {k: z[k] for k in z.files}
        self.path = path
        self.params = json.loads(str(self.a["params"]))
        if self.params.get("target", "timeopt") != "timeopt" or "piece_T" not in self.a:
            raise ValueError(f"dataset {path} is not a current timeopt dataset (no converged pieces); build it with "
                             f"`python -m models.dataset --target timeopt --out {path}`.")
        self.corridor, self.acceptance = self.params["corridor"], self.params["acceptance"]
        self.sources = self.params["sources"]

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



def merge_timeopt(paths, out: Path | str) -> Path:
    """One timeopt dataset from several builds (e.g. --draw 0 and 1 of the same writer split):
    per-set arrays and the concatenated pieces are joined in order; params lists the builds."""
    parts = [TimeoptDataset(p) for p in paths]
    keys = [k for k in parts[0].a if k != "params"]
    merged = {k: np.concatenate([d.a[k] for d in parts]) for k in keys}
    meta = dict(parts[0].params)
    if len({(d.params["seed"], d.params["label_iter"]) for d in parts}) != 1:
        raise ValueError("the datasets to merge differ in writer split or label iterations; build them alike.")
    meta.update(train=sum(d.params["train"] for d in parts), val=sum(d.params["val"] for d in parts),
                n_sets=sum(d.params["n_sets"] for d in parts), merged_from=[d.params for d in parts])
    merged["params"] = np.array(json.dumps(meta))
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **merged)
    tmp.replace(out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.dataset", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="fractions", choices=["fractions", "timeopt"],
                    help="fractions: optimal/BGD fractions at TVP's total time (fixed-time allocators); "
                         "timeopt: plan_leg's converged plans (its warm start)")
    ap.add_argument("--out", required=True, type=Path, help="dataset file to write (.npz)")
    ap.add_argument("--train", type=int, default=None, help="training sets (N in 3..30; default 16000 / 2400)")
    ap.add_argument("--val", type=int, default=None, help="validation sets (default train/16 / 300)")
    ap.add_argument("--test", type=int, default=None,
                    help="fractions: test sets at each of 30 and 40 waypoints (default train/32)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frac-3d", type=float, default=0.25, help="fractions: share of sets lifted to 3D")
    ap.add_argument("--label-iter", type=int, default=200, help="timeopt: plan_leg's iteration cap for the labels")
    ap.add_argument("--n-max", type=int, default=30, help="timeopt: most waypoints per leg")
    ap.add_argument("--draw", type=int, default=0, help="timeopt: another draw of sets (same writer split)")
    ap.add_argument("--label-start", default="hand-made", choices=list(LABEL_STARTS),
                    help="timeopt: label from the hand-made start, or the better plan of it and the shipped learned start")
    ap.add_argument("--merge", nargs="+", type=Path, default=None, help="timeopt: join these built datasets into --out")
    ap.add_argument("--chunk", type=int, default=None, help="sets per shard (the unit of resumption; 200 / 100)")
    ap.add_argument("--workers", type=int, default=1, help="local worker processes")
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address; labels on that cluster instead")
    ap.add_argument("--corpus", default=str(DEFAULT_CORPUS))
    ap.add_argument("--curve-limit", type=int, default=None, help="use only the first K characters")
    a = ap.parse_args(argv)
    if a.merge:
        try:
            path = merge_timeopt(a.merge, a.out)
        except (FileNotFoundError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {path} ({TimeoptDataset(path).params['n_sets']} sets) from {len(a.merge)} datasets")
        return 0
    if a.target == "fractions":
        train = 16000 if a.train is None else a.train
        p = BuildParams(default_parts(train, a.val, a.test), seed=a.seed, frac_3d=a.frac_3d, chunk=a.chunk or 200,
                        corpus=a.corpus, curve_limit=a.curve_limit)
    else:
        p = TimeoptParams(train=2400 if a.train is None else a.train, val=300 if a.val is None else a.val,
                          seed=a.seed, label_iter=a.label_iter, chunk=a.chunk or 100, n_max=a.n_max, corpus=a.corpus,
                          curve_limit=a.curve_limit, draw=a.draw, label_start=a.label_start)
    t0 = time.time()
    try:
        path = build(p, a.out, workers=a.workers, scheduler=a.scheduler)
        with np.load(path) as z:
            n = len(z["n_waypoints"])
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({n} sets) in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
