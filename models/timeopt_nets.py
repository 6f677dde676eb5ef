"""Networks for the time-optimal warm start: per-segment log time ratios y_i = log(T_i / ts_i)
from the dimensionless features of models.timeopt_features (B, m, 16) with a padding mask.

* TimeoptConv (ours, as models.nets.ConvEncoder): two 1D convolutions give every token its
  neighbourhood, pre-LN encoder layers with no absolute positions mix globally (so 100-waypoint
  legs are not out of range after training on <= 30), a linear head gives y per token. No
  softmax: the output is a time per segment, not a share of a fixed total.
* TimeoptSeed: the seed transformer's encoder (Tankasala & Pryor: linear embedding, sinusoidal
  positions, 3 layers, d_model 32, 16 heads, FFN 256) with a regression head; the decoder's
  autoregression exists to make fractions sum to one, which a per-segment time does not need.
"""
from __future__ import annotations

import torch
from torch import nn

from .nets import sinusoidal
from .timeopt_features import N_TIMEOPT_FEATURES


class TimeoptConv(nn.Module):
    kind = "timeopt_conv"

    def __init__(self, d_model=64, nhead=4, layers=3, ffn=128, kernel=5, n_features=N_TIMEOPT_FEATURES):
        super().__init__()
        self.config = dict(d_model=d_model, nhead=nhead, layers=layers, ffn=ffn, kernel=kernel, n_features=n_features)
        self.conv1 = nn.Conv1d(n_features, d_model, kernel, padding=kernel // 2)
        self.conv2 = nn.Conv1d(d_model, d_model, kernel, padding=kernel // 2)
        layer = nn.TransformerEncoderLayer(d_model, nhead, ffn, 0.0, batch_first=True, norm_first=True,
                                           activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, 1)

    def forward(self, x, mask):
        keep = mask[:, None, :]
        f = (x * mask[..., None]).transpose(1, 2)
        h = torch.nn.functional.gelu(self.conv1(f)) * keep
        h = (self.conv2(h) * keep).transpose(1, 2)
        h = self.encoder(h, src_key_padding_mask=~mask)
        return self.head(self.norm(h))[..., 0] * mask


class TimeoptSeed(nn.Module):
    kind = "timeopt_seed"

    def __init__(self, d_model=32, nhead=16, layers=3, ffn=256, max_len=128, n_features=N_TIMEOPT_FEATURES):
        super().__init__()
        self.config = dict(d_model=d_model, nhead=nhead, layers=layers, ffn=ffn, max_len=max_len, n_features=n_features)
        self.embed = nn.Linear(n_features, d_model)
        self.register_buffer("pe", sinusoidal(max_len, d_model), persistent=False)
        layer = nn.TransformerEncoderLayer(d_model, nhead, ffn, 0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d_model, 1)

    def forward(self, x, mask):
        m = x.shape[1]
        if m > self.config["max_len"]:
            raise ValueError(f"{m} segments is more than this model's {self.config['max_len']} positions; "
                             "use the timeopt_conv model for longer legs.")
        h = self.encoder(self.embed(x) + self.pe[:m], src_key_padding_mask=~mask)
        return self.head(h)[..., 0] * mask


TIMEOPT_ARCHITECTURES = {c.kind: c for c in (TimeoptConv, TimeoptSeed)}


def build_timeopt_model(kind: str, config: dict) -> nn.Module:
    if kind not in TIMEOPT_ARCHITECTURES:
        raise ValueError(f"unknown warm-start architecture {kind!r}; known: {', '.join(TIMEOPT_ARCHITECTURES)}.")
    return TIMEOPT_ARCHITECTURES[kind](**config)
