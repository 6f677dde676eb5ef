"""The learned allocator as planner sees it: loading (and refusing) weights, outputs, registration."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from shared_data import built_once
from test_models_dataset import tiny_params

import planner
from models.allocator import WEIGHTS_DIR, LearnedAllocator, WeightsError, learned, load
from models.train import main as train_main

# CPU-bound, with module-scoped data: one xdist worker runs the "cpu_bound" group (the root conftest.py)
pytestmark = pytest.mark.xdist_group("cpu_bound")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    data = built_once(tmp_path_factory, tiny_params())
    root = data.parent
    out = {}
    for kind in ("conv_encoder", "seed"):
        assert train_main(["--data", str(data), "--model", kind, "--run", str(root / kind), "--max-steps", "5",
                           "--quiet", "--val-sets", "5", "--export", str(root / "w" / kind)]) == 0
        out[kind] = root / "w" / f"{kind}.pt"
    return out


def _route(n=30, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(n, 3)) * [10, 10, 3], axis=0)


def test_shipped_default_works_through_planner_allocate():
    assert {"learned", "learned+refine"} <= set(planner.available_allocators())
    w = _route()
    for method in ("learned", "learned+refine"):
        t = planner.allocate(w, 60.0, method=method)
        assert t.shape == (29,) and np.all(t > 0) and t.sum() == pytest.approx(60.0)
    meta = json.loads((WEIGHTS_DIR / f"{json.loads((WEIGHTS_DIR / 'default.json').read_text())['model']}.json").read_text())
    assert meta["version"] == 1 and meta["training"]["seconds"] > 0 and "val_mean_E_percent" in meta["metrics"]


def test_learned_guess_is_far_better_than_equal_times_and_refine_improves_it():
    w = _route(30, 4)
    T = float(planner.tvp_durations(w).sum())
    J = lambda t: planner.cost_and_gradient(w, t)[0]
    t_l = planner.allocate(w, T, method="learned")
    t_r = planner.allocate(w, T, method="learned+refine")
    assert J(t_l) < J(np.full(29, T / 29))
    assert J(t_r) <= J(t_l)


def test_output_is_invariant_to_rotation_scale_and_2d_embedding():
    rng = np.random.default_rng(2)
    w2 = np.cumsum(rng.normal(size=(12, 2)), axis=0)
    f2 = learned(w2, 1.0)
    R = Rotation.random(random_state=5).as_matrix()
    w3 = (np.c_[w2, np.zeros(12)] * 40.0) @ R.T + [3, -2, 9]
    assert np.allclose(learned(w3, 1.0), f2, atol=1e-5)
    assert learned(w2[:2], 7.0) == pytest.approx([7.0])  # one segment gets all the time


def test_sums_to_total_time_for_many_lengths_including_40(exported):
    alloc = LearnedAllocator(exported["conv_encoder"])
    for n in (2, 3, 17, 30, 40):
        t = alloc(_route(n, n), 33.0)
        assert t.shape == (n - 1,) and np.all(t > 0) and t.sum() == pytest.approx(33.0)
    seed = LearnedAllocator(exported["seed"])
    assert seed(_route(10), 5.0).sum() == pytest.approx(5.0)


def test_missing_weights_name_the_file(tmp_path):
    with pytest.raises(WeightsError, match=r"nothere\.pt.*missing.*python -m models.train"):
        LearnedAllocator(tmp_path / "nothere.pt")
    with pytest.raises(WeightsError, match="weights"):
        load(model="no_such_model")


def test_truncated_weights_are_refused(exported, tmp_path):
    pt = tmp_path / "cut.pt"
    blob = exported["conv_encoder"].read_bytes()
    pt.write_bytes(blob[: len(blob) // 2])
    (tmp_path / "cut.json").write_text(exported["conv_encoder"].with_suffix(".json").read_text())
    with pytest.raises(WeightsError, match=r"cut\.pt.*truncated"):
        LearnedAllocator(pt)


def test_weights_of_another_architecture_are_refused(exported, tmp_path):
    # a seed-transformer file whose metadata claims it is the conv encoder (sha matches the file)
    pt = tmp_path / "swapped.pt"
    pt.write_bytes(exported["seed"].read_bytes())
    meta = json.loads(exported["conv_encoder"].with_suffix(".json").read_text())
    meta["sha256"] = json.loads(exported["seed"].with_suffix(".json").read_text())["sha256"]
    (tmp_path / "swapped.json").write_text(json.dumps(meta))
    with pytest.raises(WeightsError, match=r"swapped\.pt.*do not fit"):
        LearnedAllocator(pt)
    meta["version"] = 99
    (tmp_path / "swapped.json").write_text(json.dumps(meta))
    with pytest.raises(WeightsError, match="version 99"):
        LearnedAllocator(pt)
    (tmp_path / "swapped.json").write_text("{not json")
    with pytest.raises(WeightsError, match="not valid JSON"):
        LearnedAllocator(pt)


def test_evaluation_command_writes_the_table_plots_and_consistent_errors(exported, tmp_path):
    from models.dataset import Dataset
    from models.evaluate import main as evaluate_main
    data = exported["seed"].parent.parent / "tiny.npz"
    out = tmp_path / "report"
    assert evaluate_main(["--data", str(data), "--out", str(out), "--weights", str(exported["seed"].parent),
                          "--default", "conv_encoder", "--refine-iters", "2", "--latency-sets", "3"]) == 0
    res = json.loads((out / "results.json").read_text())
    ds = Dataset(data)
    for part in ("test30", "test40"):
        r = res[part]
        assert {"TVP", "BGD (reference)", "optimal (labels)", "optimal", "conv_encoder", "seed", "conv_encoder+refine (2 it)"} <= set(r)
        assert r["BGD (reference)"]["mean_E"] == 0
        # TVP's E recomputed by the evaluation agrees with the cost stored when the set was labelled
        idx = ds.indices(part)
        J, Jb = ds["J_tvp"][idx], ds["J_bgd"][idx]
        assert r["TVP"]["mean_E"] == pytest.approx(np.mean((J ** (1 / 7) - Jb ** (1 / 7)) / Jb ** (1 / 7) * 100), rel=1e-6)
        assert r["optimal (labels)"]["mean_E"] <= 1e-6 and r["optimal"]["mean_E"] <= 1e-6   # never loses to BGD
        assert r["conv_encoder+refine (2 it)"]["mean_E"] <= r["conv_encoder"]["mean_E"] + 1e-6
    table = (out / "table.md").read_text()
    assert table.startswith("| method |") and "conv_encoder+refine (2 it)" in table
    for png in ("error_histograms.png", "latency.png", "attention.png"):
        assert (out / png).stat().st_size > 10_000
