"""The labelled dataset: collocation, a tiny parallel build, resumption, a Dask cluster."""
import json

import numpy as np
import pytest

import planner
from models.curves import collocate, load_curves, split_writers
from models.dataset import BuildParams, Dataset, Part, build
from shared_data import built_once

# CPU-bound, with module-scoped data: one xdist worker runs the "cpu_bound" group (the root conftest.py)
pytestmark = pytest.mark.xdist_group("cpu_bound")

TINY = dict(curve_limit=2500, chunk=40, seed=3)


def tiny_params(**kw):
    parts = [Part("train", "train", 120, 3, 8), Part("val", "val", 30, 3, 8),
             Part("test30", "test", 10, 3, 10), Part("test40", "test", 10, 3, 12)]
    return BuildParams(parts, **{**TINY, **kw})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return built_once(tmp_path_factory, tiny_params())


def test_collocation_keeps_ends_in_order_without_repeats():
    rng = np.random.default_rng(0)
    curve = np.c_[np.arange(50.0), np.sin(np.arange(50.0))]
    for n in (3, 10, 30, 50):
        w = collocate(curve, n, rng)
        assert len(w) == n and np.array_equal(w[0], curve[0]) and np.array_equal(w[-1], curve[-1])
        assert np.all(np.diff(w[:, 0]) > 0)  # picked in curve order
    assert collocate(curve, 51, rng) is None
    # a curve that returns to its start: a pick of first+last alone would repeat a point
    loop = np.array([[0, 0], [1, 0], [0, 0.0]])
    assert collocate(loop, 2, rng) is None


def test_writer_split_is_disjoint_and_covers_everyone():
    c = load_curves(limit=2500)
    g = split_writers(c)
    sets = [set(v) for v in g.values()]
    assert all(s for s in sets)
    assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2])
    assert set().union(*sets) == set(c.writers)
    assert c.is_stroke.any() and (~c.is_stroke).any()


def test_tiny_build_labels_are_optimal_fractions(tiny):
    ds = Dataset(tiny)
    S = len(ds["n_waypoints"])
    assert S == 170 and ds.params["parts"][0]["size"] == 120 and ds.params["vmax"] == 5.0
    assert set(np.unique(ds["dim"])) == {2, 3}
    for i in range(S):
        n = ds["n_waypoints"][i]
        f = ds["frac_opt"][i]
        assert np.all(f[: n - 1] > 0) and np.all(f[n - 1:] == 0)
        assert abs(f.sum() - 1) < 1e-5 and abs(ds["frac_bgd"][i].sum() - 1) < 1e-5
    # the recorded cost is the cost of the recorded fractions, and optimal beats BGD and TVP
    for i in range(0, S, 17):
        w = ds.waypoints(i)
        J = planner.cost_and_gradient(w, ds["frac_opt"][i, : len(w) - 1] * ds["total_time"][i])[0]
        assert J == pytest.approx(ds["J_opt"][i], rel=1e-4)
        assert ds["J_opt"][i] <= ds["J_bgd"][i] * (1 + 1e-6) <= ds["J_tvp"][i] * (1 + 1e-6)
        T_tvp = planner.tvp_durations(w, 5.0, 2.5).sum()
        assert ds["total_time"][i] == pytest.approx(T_tvp)
    # writers of different splits never meet
    names = ds["writers"]
    by_part = {p: set(names[ds["writer"][ds.indices(p)]]) for p in ds.part_names}
    assert not (by_part["train"] & by_part["test30"]) and not (by_part["train"] & by_part["val"])


def test_interrupted_build_resumes_from_its_shards(tiny):
    shards = sorted(p for p in tiny.with_name(tiny.name + ".shards").rglob("*.npz"))
    assert len(shards) == 5  # 170 sets in chunks of 40
    before = {p: p.stat().st_mtime_ns for p in shards}
    shards[2].unlink()
    out2 = tiny.with_name("again.npz")
    # same parameters and the same shard folder (named after the output file): only shard 2 is redone
    for p in shards:
        if p.exists():
            dst = out2.with_name(out2.name + ".shards") / p.parent.name / p.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(p.read_bytes())
    build(tiny_params(), out2, workers=1, progress=False)
    a, b = Dataset(tiny), Dataset(out2)
    assert np.array_equal(a["frac_opt"], b["frac_opt"]) and np.array_equal(a["waypoints"], b["waypoints"])
    assert all(p.stat().st_mtime_ns == before[p] for p in shards if p.exists())


def test_dask_local_cluster_labels_the_same(tiny, tmp_path):
    from dask.distributed import LocalCluster
    small = BuildParams([Part("train", "train", 30, 3, 6), Part("val", "val", 5, 3, 6),
                         Part("test30", "test", 5, 3, 6), Part("test40", "test", 5, 3, 6)], curve_limit=2500, chunk=10)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        p_dask = build(small, tmp_path / "dask.npz", scheduler=cluster.scheduler_address, progress=False)
    p_pool = build(small, tmp_path / "pool.npz", workers=1, progress=False)
    a, b = Dataset(p_dask), Dataset(p_pool)
    assert np.allclose(a["frac_opt"], b["frac_opt"]) and np.allclose(a["J_bgd"], b["J_bgd"])
    assert json.loads(str(a["params"]))["n_sets"] == 45


def test_missing_corpus_and_dataset_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="--corpus"):
        load_curves(tmp_path / "nope.npz")
    with pytest.raises(FileNotFoundError, match="python -m models.dataset"):
        Dataset(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="build it again"):
        Dataset(bad)
