"""The networks and the training command: architecture facts, a tiny run that learns, resumption."""
import json

import numpy as np
import pytest
import torch
from test_models_dataset import tiny  # noqa: F401  (the tiny dataset fixture)

from models.dataset import Dataset
from models.nets import (
    ConvEncoder,
    PerSizeMLP,
    SeedTransformer,
    build_model,
    n_parameters,
)
from models.train import LOSSES
from models.train import main as train_main
from models.training_data import load_split

# CPU-bound, with module-scoped data: one xdist worker runs the "cpu_bound" group (the root conftest.py)
pytestmark = pytest.mark.xdist_group("cpu_bound")


def test_seed_transformer_has_the_published_size():
    # the paper's inputs are 2D (length, turn): 139,329 parameters; our third feature (torsion) adds 32
    assert n_parameters(SeedTransformer(n_features=2)) == 139_329
    assert n_parameters(SeedTransformer()) == 139_361
    assert 430_000 < n_parameters(PerSizeMLP()) < 445_000 and len(PerSizeMLP().nets) == 28


def test_seed_decoder_is_causal_and_decodes_autoregressively():
    torch.manual_seed(0)
    m = SeedTransformer().eval()
    x, mask = torch.rand(2, 7, 3), torch.ones(2, 7, dtype=torch.bool)
    y = torch.rand(2, 7)
    with torch.no_grad():
        mem = m._encode(x, mask)
        a = m._decode(mem, y, mask, mask)
        y2 = y.clone(); y2[:, 4:] = 5.0  # changing later inputs must not change earlier outputs
        b = m._decode(mem, y2, mask, mask)
        assert torch.allclose(a[:, :4], b[:, :4], atol=1e-6) and not torch.allclose(a[:, 4:], b[:, 4:])
        out = m(x, mask)
    assert out.shape == (2, 7) and torch.allclose(out.sum(1), torch.ones(2)) and (out > 0).all()


@pytest.mark.parametrize("model", [SeedTransformer(), ConvEncoder(), PerSizeMLP()])
def test_outputs_are_fractions_and_ignore_padding(model):
    torch.manual_seed(1)
    model.eval()
    x = torch.rand(1, 6, 3)
    mask = torch.ones(1, 6, dtype=torch.bool)
    with torch.no_grad():
        alone = model(x, mask)
        if isinstance(model, PerSizeMLP):
            return  # one length per network: padding never happens
        padded_x = torch.cat([x, torch.rand(1, 4, 3)], 1)
        padded_m = torch.cat([mask, torch.zeros(1, 4, dtype=torch.bool)], 1)
        padded = model(padded_x, padded_m)
    assert torch.allclose(alone.sum(), torch.tensor(1.0)) and (alone > 0).all()
    assert torch.allclose(padded[:, :6], alone, atol=1e-5) and (padded[:, 6:] == 0).all()


def test_cumulative_l1_is_zero_only_at_the_target():
    q = torch.tensor([[0.2, 0.3, 0.5]])
    m = torch.ones(1, 3)
    assert LOSSES["cum_l1"](q, q, m) == 0
    assert LOSSES["cum_l1"](torch.tensor([[0.3, 0.2, 0.5]]), q, m) == pytest.approx(0.1 / 3)


@pytest.mark.parametrize("kind,steps", [("conv_encoder", 40), ("seed", 40), ("mlp", 300)])
def test_tiny_training_lowers_the_loss_and_resumes(tiny, tmp_path, kind, steps):
    run = tmp_path / kind
    args = ["--data", str(tiny), "--model", kind, "--run", str(run), "--max-steps", str(steps), "--minutes", "5",
            "--quiet", "--val-sets", "10", "--lr", "3e-3", "--export", str(tmp_path / "w" / kind)]
    assert train_main(args) == 0
    ds = Dataset(tiny)
    tr = load_split(ds, "train")
    x, mask, y = tr.batch(np.arange(len(tr)))
    loss = LOSSES["cum_l1"]

    def loss_of(model):
        model.eval()
        with torch.no_grad():
            if isinstance(model, PerSizeMLP):
                vals = [loss(model(*tr.batch(np.flatnonzero(tr.n_seg == k))[:2]), tr.batch(np.flatnonzero(tr.n_seg == k))[2],
                             tr.batch(np.flatnonzero(tr.n_seg == k))[1].float()) for k in np.unique(tr.n_seg)]
                return float(np.mean(vals))
            return float(loss(model(x, mask, y), y, mask.float()))

    torch.manual_seed(0)
    fresh = build_model(kind, {})
    ck = torch.load(run / "last.pt", weights_only=False)
    trained = build_model(kind, {})
    trained.load_state_dict(ck["state_dict"])
    assert loss_of(trained) < 0.8 * loss_of(fresh)
    assert ck["state"]["step"] == steps
    # the same command with a larger step cap continues from the checkpoint
    args[args.index("--max-steps") + 1] = str(steps + 15)
    assert train_main(args) == 0
    assert torch.load(run / "last.pt", weights_only=False)["state"]["step"] == steps + 15
    meta = json.loads((tmp_path / "w" / f"{kind}.json").read_text())
    assert meta["architecture"]["kind"] == kind and meta["training"]["steps"] == steps + 15 and len(meta["sha256"]) == 64


def test_a_seeded_run_with_a_step_cap_gives_the_same_weights_however_fast_the_machine(tiny, tmp_path, monkeypatch):
    # the learning-rate schedule follows the step cap, not the seconds spent: a run slowed down
    # (here: every step "takes" 2 s more) ends with bit-identical weights
    import models.train as train_mod

    def weights(run, slow):
        if slow:
            real = train_mod.time.perf_counter
            calls = [0]

            def late():
                calls[0] += 1
                return real() + 2.0 * calls[0]
            monkeypatch.setattr(train_mod.time, "perf_counter", late)
        assert train_main(["--data", str(tiny), "--model", "seed", "--run", str(tmp_path / run), "--max-steps", "8",
                           "--minutes", "5", "--quiet", "--val-sets", "5", "--lr", "3e-3",
                           "--eval-every", "1e9", "--checkpoint-every", "1e9"]) == 0
        monkeypatch.undo()
        return torch.load(tmp_path / run / "last.pt", weights_only=False)["state_dict"]
    a, b = weights("fast", False), weights("slow", True)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resuming_with_another_architecture_is_refused(tiny, tmp_path):
    run = tmp_path / "r"
    base = ["--data", str(tiny), "--run", str(run), "--max-steps", "2", "--quiet", "--val-sets", "5"]
    assert train_main(base + ["--model", "conv_encoder"]) == 0
    assert train_main(base + ["--model", "seed"]) == 2


def test_reversed_copies_are_the_reversed_polylines_with_their_optimal_fractions(tiny):
    import planner
    ds = Dataset(tiny)
    plain = load_split(ds, "train")
    both = load_split(ds, "train", add_reversed=True)
    n = len(plain)
    assert len(both) == 2 * n and not both.reversed[:n].any() and both.reversed[n:].all()
    for r in range(0, n, max(1, n // 5)):
        m = int(plain.n_seg[r])
        w, wr = both.waypoints(ds, r), both.waypoints(ds, n + r)
        assert np.array_equal(wr, w[::-1])
        assert torch.equal(both.target[n + r, :m], plain.target[r, :m].flip(0))
        # the symmetry the copies stand on: min-snap cost is unchanged under time reversal
        t = plain.target[r, :m].double().numpy() * ds["total_time"][plain.idx[r]]
        assert planner.cost_and_gradient(wr, t[::-1])[0] == pytest.approx(planner.cost_and_gradient(w, t)[0], rel=1e-9)
        # and the reversed set's tokens are its own features, not the forward ones re-ordered
        from models.features import segment_tokens
        assert np.allclose(both.tokens[n + r, :m].numpy(), segment_tokens(wr))


def test_count_scaled_seed_decoder_sees_values_near_one_for_every_set_size():
    torch.manual_seed(0)
    m = SeedTransformer(count_scaled=True).eval()
    seen = []
    m.embed_y.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].detach()))
    for k in (4, 25):
        x, mask = torch.rand(1, k, 3), torch.ones(1, k, dtype=torch.bool)
        y = torch.full((1, k), 1.0 / k)
        with torch.no_grad():
            out = m(x, mask, y)
        assert torch.allclose(seen[-1][0, 1:, 0], torch.ones(k - 1))   # m * (1/m), after the leading 0
        assert out.shape == (1, k) and (out > 0).all()


@pytest.mark.parametrize("count_scaled", [False, True])
def test_incremental_decoding_equals_re_decoding_the_whole_prefix(count_scaled):
    torch.manual_seed(3)
    m = SeedTransformer(count_scaled=count_scaled).eval()
    x, mask = torch.rand(3, 12, 3), torch.ones(3, 12, dtype=torch.bool)
    mask[1, 7:] = False  # a shorter set padded in the batch
    with torch.no_grad():
        mem = m._encode(x, mask)
        fast = m._autoregress(mem, mask)
        # reference: nn.TransformerDecoder on the whole prefix (causal mask) at every step
        y_in = torch.zeros(3, 1)
        for k in range(12):
            y = m._decode(mem, y_in, mask, mask[:, :k + 1])
            y_in = torch.cat([y_in, y[:, -1:].abs()], dim=1)
    assert torch.allclose(fast[mask], y_in[:, 1:][mask], atol=1e-5)
    assert fast[mask].std() > 1e-3  # not a constant that would match trivially


def test_sampling_by_segments_draws_long_sets_in_proportion_to_their_length():
    from models.train import _sample
    split = type("S", (), {"n_seg": np.array([2, 6, 2, 6]), "__len__": lambda self: 4})()
    rows = _sample(split, np.random.default_rng(0), 40_000, per_size=False, by_segments=True)
    share_long = np.isin(rows, [1, 3]).mean()
    assert share_long == pytest.approx(0.75, abs=0.01)      # 6 / (2 + 6)
    uniform = _sample(split, np.random.default_rng(0), 40_000, per_size=False)
    assert np.isin(uniform, [1, 3]).mean() == pytest.approx(0.5, abs=0.01)
