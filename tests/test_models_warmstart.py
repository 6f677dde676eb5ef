"""The time-optimal warm start: invariant features, the shipped model's output in plan_leg, a tiny
training run that learns, and the loader's refusals. No timing asserts."""
import json
from dataclasses import fields

import numpy as np
import pytest
import torch
from shared_data import shared_file

import planner
from models import warmstart
from models.allocator import WEIGHTS_DIR, WeightsError
from models.mission_shapes import KINDS, mission
from models.timeopt_data import TimeoptDataset, TimeoptParams, build
from models.timeopt_features import N_TIMEOPT_FEATURES, leg_features, scurve_segment_times
from models.timeopt_nets import TimeoptConv, TimeoptSeed
from models.timeopt_train import main as train_main

ODD = planner.LegLimits(v_horizontal=7.0, v_up=2.0, v_down=1.0, a_horizontal=2.0, a_up=3.0, a_down=2.5, jerk=6.0)


def leg(seed=0, n=12):
    rng = np.random.default_rng(seed)
    w = np.cumsum(rng.uniform(-30, 30, (n, 3)) * [1, 1, 0.3], axis=0)
    return w - [0, 0, 30]


def yaw(w, a, shift):
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return w @ R.T + shift


@pytest.mark.parametrize("limits", [planner.LegLimits(), ODD])
def test_features_are_invariant_to_yaw_rotation_and_translation(limits):
    w = leg(1)
    f, ts = leg_features(w, limits)
    for a in (0.3, 2.0, -2.9):
        g, tg = leg_features(yaw(w, a, [100.0, -40.0, -7.0]), limits)
        np.testing.assert_allclose(g, f, atol=2e-5)
        np.testing.assert_allclose(tg, ts, rtol=1e-9)
    # tilting the leg changes its vertical components: the problem is not invariant to that
    tilt = w @ np.array([[1, 0, 0], [0, np.cos(0.5), -np.sin(0.5)], [0, np.sin(0.5), np.cos(0.5)]]).T
    assert not np.allclose(leg_features(tilt, limits)[0], f, atol=1e-3)


@pytest.mark.parametrize("s, tau", [(3.0, 1.0), (0.5, 2.0), (4.0, 0.7)])
def test_features_are_invariant_to_scaling_space_time_and_limits_together(s, tau):
    """x -> s x, t -> tau t: speeds scale s/tau, accelerations s/tau^2, jerk s/tau^3, the corridor and
    acceptance radii s; the features do not change and the S-curve times scale by tau."""
    w = leg(2)
    order = {"v": 1, "a": 2, "j": 3}
    scaled = planner.LegLimits(**{f.name: getattr(ODD, f.name) * s / tau ** order[f.name[0]] for f in fields(ODD)})
    f, ts = leg_features(w, ODD, corridor=2.0, acceptance=2.0)
    g, tg = leg_features(s * w, scaled, corridor=2.0 * s, acceptance=2.0 * s)
    np.testing.assert_allclose(g, f, atol=2e-5)
    np.testing.assert_allclose(tg, tau * ts, rtol=1e-6)
    # scaling space alone (limits fixed) is a different problem: the length features move
    assert not np.allclose(leg_features(s * w, ODD)[0][:, 0], f[:, 0])


def test_scurve_times_are_plan_legs_stop_and_go_reference():
    w = leg(3)
    ts = scurve_segment_times(w, ODD)
    assert ts.shape == (len(w) - 1,) and np.isclose(ts.sum(), planner.stop_and_go_time(w, ODD))


@pytest.mark.parametrize("kind", KINDS)
def test_generated_missions_have_mission_sized_segments(kind):
    rng = np.random.default_rng(5)
    for n in (3, 10, 30):
        _, w = mission(rng, n, kind)
        L = np.linalg.norm(np.diff(w, axis=0), axis=1)
        assert w.shape[1] == 3 and abs(len(w) - n) <= 1 and L.min() > 0.5 and L.max() < 400


@pytest.mark.parametrize("limits", [planner.LegLimits(), ODD])
def test_shipped_warm_start_is_positive_per_segment_and_plan_leg_flies_it(limits):
    w = leg(4, n=9)
    t = warmstart.segment_times(w, limits)
    assert t.shape == (len(w) - 1,) and np.all(np.isfinite(t)) and np.all(t > 0)
    traj = planner.plan_leg(w, limits=limits, segment_times=t, max_iter=20)
    assert traj.report.within_limits and traj.report.corridor_bound <= 0.0
    assert np.isclose(traj.durations.sum(), traj.report.total_time)


def test_shipped_metadata_records_recipe_and_metrics():
    meta = json.loads((warmstart.TIMEOPT_WEIGHTS_DIR / "timeopt_conv.json").read_text())
    assert meta["task"] == "timeopt_warmstart" and meta["architecture"]["kind"] == "timeopt_conv"
    assert meta["data"]["n_train"] > 1000 and "plan_leg" in meta["data"]["labels"]
    assert meta["metrics"]["val"]["seg_rmse_log"] < meta["metrics"]["val_constant_ratio_baseline"]["seg_rmse_log"]


def test_a_fixed_time_allocator_is_not_taken_for_a_warm_start():
    with pytest.raises(WeightsError, match="warm-start"):
        warmstart.WarmStart(WEIGHTS_DIR / "conv_encoder.pt")
    with pytest.raises(WeightsError, match="missing"):
        warmstart.WarmStart(WEIGHTS_DIR / "timeopt" / "nothing.pt")


def test_networks_map_tokens_to_one_value_per_real_segment():
    torch.manual_seed(0)
    for net in (TimeoptConv(), TimeoptSeed()):
        x = torch.randn(2, 7, N_TIMEOPT_FEATURES)
        mask = torch.ones(2, 7, dtype=torch.bool)
        mask[1, 5:] = False
        y = net(x, mask)
        assert y.shape == (2, 7) and torch.all(y[1, 5:] == 0)
        # padding does not leak into the real segments
        x2 = x.clone(); x2[1, 5:] = 99.0
        assert torch.allclose(net(x2, mask)[1, :5], y[1, :5], atol=1e-5)


@pytest.fixture(scope="module")
def tiny_timeopt(tmp_path_factory):
    corpus = shared_file("unipen", "unipen_r01_v07_chars.npz")
    out = tmp_path_factory.mktemp("timeopt") / "tiny.npz"
    build(TimeoptParams(train=24, val=6, label_iter=15, chunk=10, n_max=12, corpus=str(corpus), curve_limit=2000),
          out, progress=False)
    return out


def test_tiny_build_is_resumable_and_labels_every_segment(tiny_timeopt):
    ds = TimeoptDataset(tiny_timeopt)
    assert len(ds.rows("train")) > 15 and len(ds.rows("val")) > 3
    for i in ds.rows("train")[:5]:
        assert ds.seg_time(i).shape == (len(ds.waypoints(i)) - 1,) and np.all(ds.seg_time(i) > 0)
        assert np.isclose(ds.seg_time(i).sum(), ds.a["total_time"][i])
    shards = sorted(tiny_timeopt.with_name(tiny_timeopt.name + ".shards").rglob("*.npz"))
    assert len(shards) == 3   # 30 sets in chunks of 10; a second build reuses them
    before = [p.stat().st_mtime for p in shards]
    build(TimeoptParams(train=24, val=6, label_iter=15, chunk=10, n_max=12,
                        corpus=str(ds.params["corpus"]), curve_limit=2000), tiny_timeopt, progress=False)
    assert [p.stat().st_mtime for p in shards] == before


def test_tiny_training_run_lowers_the_loss(tiny_timeopt, tmp_path):
    run = tmp_path / "run"
    assert train_main(["--data", str(tiny_timeopt), "--run", str(run), "--max-steps", "60", "--minutes", "5",
                       "--batch", "8", "--quiet", "--export", str(tmp_path / "w" / "timeopt_conv")]) == 0
    s = json.loads((run / "summary.json").read_text())
    assert s["final_loss_ema"] < s["first_loss"]
    ws = warmstart.WarmStart(tmp_path / "w" / "timeopt_conv.pt")
    t = ws.segment_times(leg(6, n=5))
    assert t.shape == (4,) and np.all(t > 0)
