"""The time-optimal warm start (target "timeopt" of the one models pipeline): invariant features
per segment and per piece, the shipped model's full start in plan_leg, a tiny build + training
run through models.dataset / models.train --target timeopt, and the loader's refusals. No timing
asserts."""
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
from models.dataset import TimeoptDataset, TimeoptParams, build
from models.features import N_PIECE_FEATURES, N_TIMEOPT_FEATURES, leg_features, piece_inputs, scurve_segment_times
from models.nets import TimeoptConv, TimeoptSeed
from models.train import main as train_main

# CPU-bound, with module-scoped data: one xdist worker runs the "cpu_bound" group (the root conftest.py)
pytestmark = pytest.mark.xdist_group("cpu_bound")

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
def test_shipped_full_start_fits_plan_legs_split_and_is_flown(limits):
    w = leg(4, n=9)
    st = warmstart.full_start(w, limits)
    n_pieces = len(planner.timeopt.leg_pieces(w, 2.0, limits)["time"])
    assert st.source == "learned" and st.piece_times.shape == (n_pieces,) and st.piece_points.shape == (n_pieces + 1, 3)
    assert np.all(st.piece_times > 0) and np.allclose(st.segment_times.sum(), st.piece_times.sum())
    np.testing.assert_allclose(st.piece_points[[0, -1]], w[[0, -1]])
    assert np.all(np.linalg.norm(st.corner_cuts, axis=1) < 1.0)   # inside the acceptance spheres
    for k in (0, 20):
        traj = planner.plan_leg(w, limits=limits, start=st, max_iter=k)
        assert traj.report.within_limits and traj.report.corridor_bound <= 0.0
        assert np.isclose(traj.durations.sum(), traj.report.total_time)


def test_the_learned_start_is_reached_through_planners_provider():
    """planner.plan_leg(start="learned") finds models' provider (planner never imports models)."""
    w = leg(5, n=7)
    tr = planner.plan_leg(w, start="learned", max_iter=10)
    assert tr.report.start == "learned" and tr.report.within_limits


def test_shipped_metadata_records_recipe_and_metrics():
    meta = json.loads((warmstart.TIMEOPT_WEIGHTS_DIR / "timeopt_conv.json").read_text())
    assert meta["task"] == "timeopt_warmstart" and meta["architecture"]["kind"] == "timeopt_conv"
    assert meta["architecture"]["config"]["pieces"] > 0
    assert meta["data"]["n_train"] > 1000 and "plan_leg" in meta["data"]["labels"]
    val = meta["metrics"]["val"]
    assert val["piece_rmse_log"] < 0.2 and val["waypoint_offset_rmse"] < 0.5 and val["total_abs_err_percent"] < 10


def test_the_times_only_model_of_issue_13_still_loads():
    ws = warmstart.load("times_conv")
    t = ws.segment_times(leg(4, n=9))
    assert not ws.pieces and t.shape == (8,) and np.all(t > 0)
    st = ws.full_start(leg(4, n=9))
    assert st.piece_times is None and st.corner_cuts is None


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


def test_piece_head_gives_four_values_per_piece_and_ignores_padding():
    torch.manual_seed(0)
    for net in (TimeoptConv(pieces=16), TimeoptSeed(pieces=16)):
        x = torch.randn(2, 6, N_TIMEOPT_FEATURES)
        mask = torch.ones(2, 6, dtype=torch.bool)
        mask[1, 4:] = False
        b, seg = torch.tensor([0, 0, 1, 1]), torch.tensor([0, 5, 1, 3])
        pf = torch.randn(4, N_PIECE_FEATURES)
        y = net(x, mask, (b, seg, pf))
        x2 = x.clone(); x2[1, 4:] = 50.0
        assert y.shape == (4, 4) and torch.allclose(net(x2, mask, (b, seg, pf))[2:], y[2:], atol=1e-5)


def test_piece_offsets_are_invariant_to_yaw_and_translation():
    """The converged end points measured in the corner frames do not change when the leg is yawed
    and moved: what the piece head learns is the same problem."""
    w = leg(7, n=6)
    p, q = piece_inputs(w), piece_inputs(yaw(w, 1.1, [50.0, 20.0, -3.0]))
    np.testing.assert_allclose(q["features"], p["features"], atol=1e-5)
    tr = planner.plan_leg(w, max_iter=30)
    R = np.array([[np.cos(1.1), -np.sin(1.1), 0], [np.sin(1.1), np.cos(1.1), 0], [0, 0, 1]])
    moved = tr.waypoints[1:] @ R.T + [50.0, 20.0, -3.0]
    off_p = np.einsum("mij,mj->mi", p["frames"], tr.waypoints[1:] - p["base"])
    off_q = np.einsum("mij,mj->mi", q["frames"], moved - q["base"])
    np.testing.assert_allclose(off_q, off_p, atol=1e-6)


@pytest.fixture(scope="module")
def tiny_timeopt(tmp_path_factory):
    corpus = shared_file("unipen", "unipen_r01_v07_chars.npz")
    out = tmp_path_factory.mktemp("timeopt") / "tiny.npz"
    build(TimeoptParams(train=24, val=6, label_iter=15, chunk=10, n_max=12, corpus=str(corpus), curve_limit=2000),
          out, progress=False)
    return out


def test_tiny_build_is_resumable_and_labels_every_segment_and_piece(tiny_timeopt):
    ds = TimeoptDataset(tiny_timeopt)
    assert len(ds.rows("train")) > 15 and len(ds.rows("val")) > 3
    ptr = np.r_[0, np.cumsum(ds.a["n_pieces"])]
    for i in ds.rows("train")[:5]:
        assert ds.seg_time(i).shape == (len(ds.waypoints(i)) - 1,) and np.all(ds.seg_time(i) > 0)
        assert np.isclose(ds.seg_time(i).sum(), ds.a["total_time"][i])
        T = ds.a["piece_T"][ptr[i]:ptr[i + 1]]
        assert np.isclose(T.sum(), ds.a["total_time"][i]) and np.all(np.abs(ds.a["cut"][i]) <= 1.0 + 1e-6)
        np.testing.assert_allclose(ds.a["piece_Q"][ptr[i + 1] - 1], ds.waypoints(i)[-1], atol=1e-4)
    shards = sorted(tiny_timeopt.with_name(tiny_timeopt.name + ".shards").rglob("*.npz"))
    assert len(shards) == 3   # 30 sets in chunks of 10; a second build reuses them
    before = [p.stat().st_mtime for p in shards]
    build(TimeoptParams(train=24, val=6, label_iter=15, chunk=10, n_max=12,
                        corpus=str(ds.params["corpus"]), curve_limit=2000), tiny_timeopt, progress=False)
    assert [p.stat().st_mtime for p in shards] == before



def test_a_best_label_is_the_lower_objective_of_both_starts_on_todays_split():
    from models.dataset import RHO, label_one
    w = np.array([[0, 0, -10], [40, 0, -10], [40, 30, -12], [0, 50, -10.0], [10, 80, -10], [30, 60, -15]])
    lim = planner.LegLimits()
    cold = label_one(w, lim, 60, "hand-made")
    best = label_one(w, lim, 60, "best")
    # the two plans, by an independent route: plan_leg called here from each start
    kw = dict(limits=lim, max_iter=60, conv_tol=1e-4)
    plans = {0: planner.plan_leg(w, **kw), 1: planner.plan_leg(w, start="learned", **kw)}
    objective = {k: RHO * p.report.total_time + p.cost for k, p in plans.items()}
    assert cold["label_source"] == 0 and np.isclose(cold["total_time"], plans[0].report.total_time)
    assert best["label_source"] == min(objective, key=objective.get)
    chosen = plans[best["label_source"]]
    assert np.isclose(best["total_time"], chosen.report.total_time) and np.isclose(best["cost"], chosen.cost)
    assert RHO * best["total_time"] + best["cost"] <= RHO * cold["total_time"] + cold["cost"] + 1e-6
    assert len(best["piece_T"]) == len(cold["piece_T"])   # today's split: what models.training_data matches


def test_a_fractions_dataset_is_not_taken_for_a_timeopt_one(tmp_path):
    np.savez(tmp_path / "f.npz", params=np.array(json.dumps({"target": "fractions"})), n_waypoints=np.zeros(1))
    with pytest.raises(ValueError, match="--target timeopt"):
        TimeoptDataset(tmp_path / "f.npz")


def test_tiny_training_run_lowers_the_loss(tiny_timeopt, tmp_path):
    run = tmp_path / "run"
    assert train_main(["--target", "timeopt", "--data", str(tiny_timeopt), "--run", str(run), "--max-steps", "60",
                       "--minutes", "5", "--batch", "8", "--quiet", "--eval-every", "0",
                       "--export", str(tmp_path / "w" / "timeopt_conv")]) == 0
    s = json.loads((run / "summary.json").read_text())
    h = s["history"]
    assert h[-1]["loss"] < h[0]["loss"] and s["steps"] == 60
    ws = warmstart.WarmStart(tmp_path / "w" / "timeopt_conv.pt")
    st = ws.full_start(leg(6, n=5))
    assert st.segment_times.shape == (4,) and np.all(st.piece_times > 0)
    # a model of the other target is refused by the command line
    assert train_main(["--target", "timeopt", "--data", str(tiny_timeopt), "--run", str(run), "--model", "seed"]) == 2


def test_fine_tuning_starts_from_the_given_weights_and_refuses_another_architecture(tiny_timeopt, tmp_path):
    import torch
    shipped = warmstart.TIMEOPT_WEIGHTS_DIR / "timeopt_conv.pt"
    common = ["--target", "timeopt", "--data", str(tiny_timeopt), "--minutes", "5", "--batch", "8", "--quiet",
              "--eval-every", "0", "--init", str(shipped)]
    # no step at all: the run's best (its first validation) is the shipped network itself
    assert train_main(common + ["--run", str(tmp_path / "a"), "--max-steps", "0"]) == 0
    got = torch.load(tmp_path / "a" / "best.pt", weights_only=False)["state_dict"]
    want = torch.load(shipped, weights_only=True)["state_dict"]
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["init"] == str(shipped)
    assert train_main(common + ["--run", str(tmp_path / "b"), "--max-steps", "1", "--config", '{"layers": 2}']) == 2


# ---------------------------------------------------------------------------------------------
# the companion's timeopt path (companion.flight.planning): learned start, or hand-made and why


def _route():
    from companion.mission.route import Leg, Route, Target
    pts = [[0, 0, -20], [40, 0, -20], [40, 30, -22], [0, 30, -25], [0, 60, -25]]
    targets = [Target(np.array(p, float), k, 2.0, 0.0, None, "waypoint") for k, p in enumerate(pts)]
    return Route([Leg(targets)], "hold", (47.0, 8.0, 400.0), (47.0, 8.0, 400.0), "px4")


def test_the_companions_timeopt_plans_from_the_learned_start():
    from companion.flight.planning import plan_route
    plan = plan_route(_route(), "timeopt")
    pl = plan.legs[-1]
    assert pl.start == "learned" and pl.allocator_flown == "timeopt" and plan.allocator_flown == "timeopt"
    assert pl.iterations > 0 and pl.solve_ms > 0   # the cap (100) is per sub-leg; a leg sums its sub-legs


def test_without_the_model_the_companion_says_it_flies_the_hand_made_start(monkeypatch):
    from companion.flight.planning import plan_route

    def missing(*_a, **_k):
        raise FileNotFoundError("model weights models/weights/timeopt/timeopt_conv.pt: the file is missing")

    monkeypatch.setitem(planner.warmstart._STARTS, "learned", missing)
    plan = plan_route(_route(), "timeopt")
    pl = plan.legs[-1]
    assert pl.start.startswith("hand-made (learned start unavailable: model weights")
    assert plan.allocator_flown.startswith("timeopt (hand-made start; learned start unavailable")
    assert pl.trajectory.report.within_limits


def test_companion_plan_shows_the_start_the_iterations_and_the_planning_time(capsys):
    from pathlib import Path

    from companion.cli import main
    demo = Path(__file__).resolve().parents[1] / "companion" / "data" / "demo_mission.plan"
    assert main(["plan", str(demo), "--allocator", "timeopt"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("timeopt: "))
    # the take-off is one straight line (its S-curve's shares: hand-made), the survey is learned
    assert line.startswith("timeopt: hand-made (one straight line) / learned start, "), line
    assert " iterations over 2 leg(s) " in line and line.endswith(" ms"), line


def test_one_straight_line_is_planned_from_the_s_curve_not_asked_of_the_provider():
    asked = []
    planner.register_start("probe", lambda w, *a: asked.append(len(w)) or planner.LegStart(np.ones(len(w) - 1)))
    tr = planner.plan_leg(np.array([[0.0, 0.0, -10.0], [40.0, 5.0, -12.0]]), start="probe")
    assert asked == [] and tr.report.start == "hand-made (one straight line)"
    planner.plan_leg(np.array([[0.0, 0.0, -10.0], [40.0, 5.0, -12.0], [40.0, 30.0, -12.0]]), start="probe")
    assert asked == [3]


def test_long_legs_are_encoded_in_windows_that_each_segment_sees_with_context(monkeypatch):
    """Up to WINDOW segments: one pass, bit for bit; longer: every segment's encoding equals a
    direct pass over a window of WINDOW segments around it that leaves it >= CONTEXT segments
    of context on each side (or the leg's own end), so nothing sees more than one window."""
    ws = warmstart.load()
    monkeypatch.setattr(warmstart, "WINDOW", 16)
    monkeypatch.setattr(warmstart, "CONTEXT", 4)
    for n in (10, 17, 60):
        f, _ = leg_features(leg(9, n=n + 1), planner.LegLimits())
        h = ws.encodings(f)
        assert h.shape == (n, ws.model.config["d_model"])
        if n <= 16:
            assert np.array_equal(h, ws._encode(f[None])[0])
            continue
        for i in range(n):  # some window with enough context reproduces this segment's row
            ok = False
            for s in range(0, n - 16 + 1):
                if (i - s >= 4 or s == 0) and (s + 15 - i >= 4 or s == n - 16) and s <= i < s + 16:
                    hw = ws._encode(f[None, s:s + 16])[0]
                    ok = ok or np.allclose(h[i], hw[i - s], atol=1e-5)
            assert ok, f"segment {i} of {n}"


def test_the_numpy_inference_is_the_torch_network():
    """models.conv_numpy (what full_start runs) against the torch module it was read from: the
    encodings of single legs and of a batch of windows, and the piece head's outputs."""
    ws = warmstart.load()
    assert ws.fast is not None   # the shipped model is the conv network with the piece head
    for seed, n in ((1, 4), (2, 31), (3, 90)):
        f, _ = leg_features(leg(seed, n=n), planner.LegLimits())
        x = np.stack([f, f[::-1]])   # a batch of two (windows are batched)
        with torch.inference_mode():
            ref = ws.model.encode(torch.from_numpy(x), torch.ones(2, n - 1, dtype=torch.bool)).numpy()
        got = ws.fast.encode(x)
        assert np.abs(got - ref).max() < 2e-5
        p = piece_inputs(leg(seed, n=n), planner.LegLimits())
        with torch.inference_mode():
            out = ws.model.piece_head(torch.from_numpy(ref[:1]), torch.zeros(len(p["segment"]), dtype=torch.long),
                                      torch.from_numpy(p["segment"]).long(), torch.from_numpy(p["features"])).numpy()
        assert np.abs(ws.fast.piece_head(ref[0], p["segment"], p["features"]) - out).max() < 2e-5
