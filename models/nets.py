"""The learned allocators' networks (torch). Every model maps segment tokens (B, m, 3) with a
padding mask (B, m) (True = real segment) to time fractions (B, m) that sum to 1 per row.

* SeedTransformer: Tankasala & Pryor's encoder-decoder as published (linear embedding,
  sinusoidal positions, 3 + 3 layers, d_model 32, 16 heads, FFN 256, decoder fed the shifted
  fractions starting with 0 under a causal mask, linear head, autoregressive decoding at
  inference with the outputs normalised to sum 1 at the end). In training (teacher forcing)
  it returns its raw outputs, which the loss compares with the fractions: were the loss on
  normalised outputs, their scale would be free and decoding would feed back values the
  decoder never saw (we measured val E of several hundred % that way).
* PerSizeMLP: de Almeida & Akella's baseline as the seed paper ran it: one MLP per waypoint
  count (3..30), flattened tokens in, fractions out.
* ConvEncoder (ours): one shot, no autoregressive loop. A small 1D convolution gives every
  token its neighbourhood (relative position, and the distance to a boundary through the
  zero padding); encoder layers without absolute positions then mix globally, so nothing
  depends on the absolute index and sets longer than any training set are not out of range.
  The head emits log-fractions and a masked softmax normalises them.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .features import N_FEATURES, N_PIECE_FEATURES, N_TIMEOPT_FEATURES


def sinusoidal(length: int, d: int) -> torch.Tensor:
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(length, d)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)
    return pe


def _normalise(y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Linear outputs -> positive fractions summing to 1 over the real segments (|y| keeps the
    published linear head; the small floor keeps every segment's time positive)."""
    y = (y.abs() + 1e-4) * mask
    return y / y.sum(dim=1, keepdim=True)


class SeedTransformer(nn.Module):
    kind = "seed"

    # dropout 0: dropout's random masks cost twice the rest of a training step on this CPU
    def __init__(self, d_model=32, nhead=16, layers=3, ffn=256, dropout=0.0, max_len=64, n_features=N_FEATURES,
                 count_scaled=False):
        super().__init__()
        self.config = dict(d_model=d_model, nhead=nhead, layers=layers, ffn=ffn, dropout=dropout, max_len=max_len,
                           n_features=n_features, count_scaled=count_scaled)
        self.embed = nn.Linear(n_features, d_model)
        self.embed_y = nn.Linear(1, d_model)
        self.register_buffer("pe", sinusoidal(max_len, d_model), persistent=False)
        self.core = nn.Transformer(d_model, nhead, layers, layers, ffn, dropout, batch_first=True)
        self.head = nn.Linear(d_model, 1)

    def _encode(self, x, mask):
        m = x.shape[1]
        return self.core.encoder(self.embed(x) + self.pe[:m], src_key_padding_mask=~mask)

    def _decode(self, mem, y_in, mask_src, mask_tgt):
        m = y_in.shape[1]
        causal = torch.triu(torch.ones(m, m, dtype=torch.bool), diagonal=1)
        h = self.core.decoder(self.embed_y(y_in[..., None]) + self.pe[:m], mem, tgt_mask=causal,
                              tgt_key_padding_mask=~mask_tgt, memory_key_padding_mask=~mask_src)
        return self.head(h)[..., 0]

    def forward(self, x, mask, target=None, sample_p: float = 0.0):
        """Teacher forcing with `target` (training); autoregressive decoding without it.

        sample_p > 0: parallel scheduled sampling (Duckworth et al., 2019) - a first, gradient-free
        teacher-forced pass predicts every fraction, and each decoder input is that prediction
        instead of the true fraction with probability sample_p, so training also sees the
        decoder's own (imperfect) outputs, as autoregressive decoding does.
        """
        mem = self._encode(x, mask)
        # count_scaled: the decoder reads and writes m * fraction (1 = this set's mean), so its
        # values are O(1) for every set size instead of O(1/m)
        scale = mask.sum(dim=1, keepdim=True).float() if self.config["count_scaled"] else torch.ones(mask.shape[0], 1)
        if target is not None:
            # training returns the raw outputs: the loss ties them to the fractions themselves, so
            # what decoding feeds back at inference is on the scale the decoder was trained on
            t = target * scale
            y_in = torch.cat([torch.zeros_like(t[:, :1]), t[:, :-1]], dim=1)
            if sample_p > 0:
                with torch.no_grad():
                    own = self._decode(mem, y_in, mask, mask).abs() + 1e-4
                t = torch.where(torch.rand(t.shape) < sample_p, own, t)
                y_in = torch.cat([torch.zeros_like(t[:, :1]), t[:, :-1]], dim=1)
            return (self._decode(mem, y_in, mask, mask).abs() + 1e-4) / scale * mask
        return _normalise(self._autoregress(mem, mask), mask)

    def _autoregress(self, mem, mask):
        """Raw decoder outputs (B, m), each step fed the previous one, one token per step.

        Incremental: under the causal mask a token's activations never change once computed, so
        each layer keeps the projected keys and values of the tokens so far, the memory's keys
        and values are projected once, and a step runs only the new token through the layers -
        the same outputs as re-decoding the whole prefix every step (tested) for a fraction of
        the calls (nn.MultiheadAttention's per-call overhead dominates at this size)."""
        F = torch.nn.functional
        B, m = mask.shape
        d = self.config["d_model"]
        H = self.config["nhead"]
        split = lambda t: t.view(B, -1, H, d // H).transpose(1, 2)  # (B, L, d) -> (B, H, L, d/H)
        keep = mask[:, None, None, :]  # cross-attention: real encoder tokens only
        layers = self.core.decoder.layers
        mem_kv, self_kv = [], []
        for layer in layers:
            w, b = layer.multihead_attn.in_proj_weight, layer.multihead_attn.in_proj_bias
            mem_kv.append((split(F.linear(mem, w[d:2 * d], b[d:2 * d])), split(F.linear(mem, w[2 * d:], b[2 * d:]))))
            self_kv.append(([], []))
        y_prev = torch.zeros(B, 1)
        out = []
        for k in range(m):
            h = self.embed_y(y_prev[..., None]) + self.pe[k]
            for layer, (km, vm), (ks, vs) in zip(layers, mem_kv, self_kv):
                # post-LN decoder layer, as nn.TransformerDecoderLayer (norm_first=False, no dropout at eval)
                sa = layer.self_attn
                q, kk, vv = F.linear(h, sa.in_proj_weight, sa.in_proj_bias).chunk(3, dim=-1)
                ks.append(split(kk)); vs.append(split(vv))
                a = F.scaled_dot_product_attention(split(q), torch.cat(ks, 2), torch.cat(vs, 2))
                h = layer.norm1(h + sa.out_proj(a.transpose(1, 2).reshape(B, 1, d)))
                ca = layer.multihead_attn
                q = F.linear(h, ca.in_proj_weight[:d], ca.in_proj_bias[:d])
                a = F.scaled_dot_product_attention(split(q), km, vm, attn_mask=keep)
                h = layer.norm2(h + ca.out_proj(a.transpose(1, 2).reshape(B, 1, d)))
                h = layer.norm3(h + layer.linear2(layer.activation(layer.linear1(h))))
            if self.core.decoder.norm is not None:
                h = self.core.decoder.norm(h)
            y_prev = self.head(h)[..., 0].abs()
            out.append(y_prev)
        return torch.cat(out, dim=1)


class PerSizeMLP(nn.Module):
    """One MLP per segment count; a batch must hold one waypoint count only."""
    kind = "mlp"

    def __init__(self, n_min=3, n_max=30, hidden=97, n_features=N_FEATURES):
        super().__init__()
        self.config = dict(n_min=n_min, n_max=n_max, hidden=hidden, n_features=n_features)
        self.nets = nn.ModuleDict({
            str(n): nn.Sequential(nn.Linear(n_features * (n - 1), hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                  nn.ReLU(), nn.Linear(hidden, n - 1))
            for n in range(n_min, n_max + 1)})

    def forward(self, x, mask, target=None):
        m = int(mask[0].sum())
        if not bool((mask.sum(dim=1) == m).all()):
            raise ValueError("PerSizeMLP batches must hold sets of one waypoint count; group them by size.")
        key = str(m + 1)
        if key not in self.nets:
            raise ValueError(f"the MLP baseline has no network for {m + 1} waypoints (trained for "
                             f"{self.config['n_min']}..{self.config['n_max']}); use another allocator for this set.")
        logits = self.nets[key](x[:, :m].reshape(x.shape[0], -1))
        out = torch.zeros(mask.shape)
        out[:, :m] = torch.softmax(logits, dim=1)
        return out


class ConvEncoder(nn.Module):
    kind = "conv_encoder"

    def __init__(self, d_model=64, nhead=4, layers=3, ffn=128, kernel=5, dropout=0.0, n_features=N_FEATURES):
        super().__init__()
        self.config = dict(d_model=d_model, nhead=nhead, layers=layers, ffn=ffn, kernel=kernel, dropout=dropout,
                           n_features=n_features)
        n_in = n_features + 1  # torsion enters as cos and sin: it is an angle on a circle
        self.conv1 = nn.Conv1d(n_in, d_model, kernel, padding=kernel // 2)
        self.conv2 = nn.Conv1d(d_model, d_model, kernel, padding=kernel // 2)
        layer = nn.TransformerEncoderLayer(d_model, nhead, ffn, dropout, batch_first=True, norm_first=True,
                                           activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, 1)

    @staticmethod
    def inputs(x, mask):
        f = torch.stack([x[..., 0], x[..., 1], torch.cos(x[..., 2]), torch.sin(x[..., 2])], dim=-1)
        return f * mask[..., None]

    def forward(self, x, mask, target=None):
        f = self.inputs(x, mask)
        # re-mask between the convolutions so padding acts as the zero boundary of a shorter set
        keep = mask[:, None, :]
        h = torch.nn.functional.gelu(self.conv1(f.transpose(1, 2))) * keep
        h = (self.conv2(h) * keep).transpose(1, 2)
        h = self.encoder(h, src_key_padding_mask=~mask)
        logit = self.head(self.norm(h))[..., 0].masked_fill(~mask, float("-inf"))
        return torch.softmax(logit, dim=1)


ARCHITECTURES = {c.kind: c for c in (SeedTransformer, PerSizeMLP, ConvEncoder)}


def build_model(kind: str, config: dict) -> nn.Module:
    if kind not in ARCHITECTURES:
        raise ValueError(f"unknown model architecture {kind!r}; known: {', '.join(ARCHITECTURES)}.")
    return ARCHITECTURES[kind](**config)


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# ---------------------------------------------------------------------------------------------
# target "timeopt": the time-optimal planner's warm start
#
# Networks for the time-optimal warm start: per-segment log time ratios y_i = log(T_i / ts_i)
# from the dimensionless features of models.features.leg_features (B, m, 16) with a padding mask.
#
# * TimeoptConv (ours, as models.nets.ConvEncoder): two 1D convolutions give every token its
#   neighbourhood, pre-LN encoder layers with no absolute positions mix globally (so 100-waypoint
#   legs are not out of range after training on <= 30), a linear head gives y per token. No
#   softmax: the output is a time per segment, not a share of a fixed total.
# * TimeoptSeed: the seed transformer's encoder (Tankasala & Pryor: linear embedding, sinusoidal
#   positions, 3 layers, d_model 32, 16 heads, FFN 256) with a regression head; the decoder's
#   autoregression exists to make fractions sum to one, which a per-segment time does not need.
# With `pieces` (hidden width) a PieceHead also predicts every piece of plan_leg's split: its
# time and its end point (models.features.piece_features); forward(x, mask, pieces=(batch index,
# segment index, piece features)) then returns (P, 4) instead of the (B, m) segment ratios.


class PieceHead(nn.Module):
    """Per piece of plan_leg's split: its segment's encoding and its piece features -> (log time
    ratio to the hand-made piece time, offset of its end point (3) in the nearer corner's frame)."""

    def __init__(self, d_model, hidden, n_features=N_PIECE_FEATURES):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_model + n_features, hidden), nn.GELU(), nn.Linear(hidden, hidden),
                                 nn.GELU(), nn.Linear(hidden, 4))

    def forward(self, h, batch_idx, seg_idx, feats):
        return self.mlp(torch.cat([h[batch_idx, seg_idx], feats], dim=1))


class TimeoptConv(nn.Module):
    kind = "timeopt_conv"

    def __init__(self, d_model=64, nhead=4, layers=3, ffn=128, kernel=5, n_features=N_TIMEOPT_FEATURES, pieces=0):
        super().__init__()
        self.config = dict(d_model=d_model, nhead=nhead, layers=layers, ffn=ffn, kernel=kernel, n_features=n_features,
                           pieces=pieces)
        self.piece_head = PieceHead(d_model, pieces) if pieces else None
        self.conv1 = nn.Conv1d(n_features, d_model, kernel, padding=kernel // 2)
        self.conv2 = nn.Conv1d(d_model, d_model, kernel, padding=kernel // 2)
        layer = nn.TransformerEncoderLayer(d_model, nhead, ffn, 0.0, batch_first=True, norm_first=True,
                                           activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, 1)

    def encode(self, x, mask):
        """(B, m, d_model): every segment's encoding (what both heads read)."""
        keep = mask[:, None, :]
        f = (x * mask[..., None]).transpose(1, 2)
        h = torch.nn.functional.gelu(self.conv1(f)) * keep
        h = (self.conv2(h) * keep).transpose(1, 2)
        return self.norm(self.encoder(h, src_key_padding_mask=~mask))

    def forward(self, x, mask, pieces=None):
        h = self.encode(x, mask)
        return self.head(h)[..., 0] * mask if pieces is None else self.piece_head(h, *pieces)


class TimeoptSeed(nn.Module):
    kind = "timeopt_seed"

    def __init__(self, d_model=32, nhead=16, layers=3, ffn=256, max_len=128, n_features=N_TIMEOPT_FEATURES, pieces=0):
        super().__init__()
        self.config = dict(d_model=d_model, nhead=nhead, layers=layers, ffn=ffn, max_len=max_len, n_features=n_features,
                           pieces=pieces)
        self.piece_head = PieceHead(d_model, pieces) if pieces else None
        self.embed = nn.Linear(n_features, d_model)
        self.register_buffer("pe", sinusoidal(max_len, d_model), persistent=False)
        layer = nn.TransformerEncoderLayer(d_model, nhead, ffn, 0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d_model, 1)

    def encode(self, x, mask):
        m = x.shape[1]
        if m > self.config["max_len"]:
            raise ValueError(f"{m} segments is more than this model's {self.config['max_len']} positions; "
                             "use the timeopt_conv model for longer legs.")
        return self.encoder(self.embed(x) + self.pe[:m], src_key_padding_mask=~mask)

    def forward(self, x, mask, pieces=None):
        h = self.encode(x, mask)
        return self.head(h)[..., 0] * mask if pieces is None else self.piece_head(h, *pieces)


TIMEOPT_ARCHITECTURES = {c.kind: c for c in (TimeoptConv, TimeoptSeed)}


def build_timeopt_model(kind: str, config: dict) -> nn.Module:
    if kind not in TIMEOPT_ARCHITECTURES:
        raise ValueError(f"unknown warm-start architecture {kind!r}; known: {', '.join(TIMEOPT_ARCHITECTURES)}.")
    return TIMEOPT_ARCHITECTURES[kind](**config)
