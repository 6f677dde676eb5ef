"""The warm-start conv network (models.nets.TimeoptConv) evaluated in numpy, for inference.

The network is tiny (135 k parameters) and a leg is a few dozen tokens: torch spends most of a
call in per-operator dispatch (1.4 ms for a 30-point leg against ~0.2 ms of arithmetic, 27 ms
for 1000 points in windows). The same layers as plain float32 array operations, with weights
taken once from the torch module: conv1 / GELU / conv2 (zero padding, as Conv1d), pre-LN
encoder layers (self-attention over every token: inference has no padding), the final
LayerNorm, and the piece head's MLP (GELU's erf by a compiled rational approximation when numba
is installed). tests/test_models_warmstart.py checks it against torch.
"""
from __future__ import annotations

import numpy as np

_SQRT1_2 = np.float32(np.sqrt(0.5))


def _gelu_scipy(x):
    """GELU with erf, as torch's default (not the tanh approximation)."""
    from scipy.special import erf
    return x * (0.5 + 0.5 * erf(x * _SQRT1_2))


try:
    import numba as _nb
except ImportError:  # pragma: no cover - numba is a dependency
    _nb = None

if _nb is not None:
    _f = np.float32
    # erf(z) on [-4, 4] (+-1 in float32 beyond) as the rational minimax approximation x P(x^2) / Q(x^2)
    # that Eigen's fast float erf uses: |error| < 1e-6 on GELU (tests), one fused pass; scipy's
    # float32 erf costs ~3x as much per element (it was a third of a 1,000-point leg's encoding)
    _A = tuple(_f(c) for c in (-2.72614225801306e-10, 2.77068142495902e-08, -2.10102402082508e-06,
                               -5.69250639462346e-05, -7.34990630326855e-04, -2.95459980854025e-03,
                               -1.60960333262415e-02))
    _B = tuple(_f(c) for c in (-1.45660718464996e-05, -2.13374055278905e-04, -1.68282697438203e-03,
                               -7.37332916720468e-03, -1.42647390514189e-02))

    @_nb.njit(cache=True, nogil=True, fastmath=True)
    def _gelu_into(x, out):
        a0, a1, a2, a3, a4, a5, a6 = _A
        b0, b1, b2, b3, b4 = _B
        for i in range(x.size):
            v = x[i]
            z = min(max(v * _f(0.7071067811865476), _f(-4.0)), _f(4.0))
            z2 = z * z
            p = z * (((((((a0 * z2 + a1) * z2 + a2) * z2 + a3) * z2 + a4) * z2 + a5) * z2 + a6))
            q = (((b0 * z2 + b1) * z2 + b2) * z2 + b3) * z2 + b4
            out[i] = v * (_f(0.5) + _f(0.5) * (p / q))

    def _gelu(x):
        x = np.ascontiguousarray(x, np.float32)
        out = np.empty_like(x)
        _gelu_into(x.reshape(-1), out.reshape(-1))
        return out
else:  # pragma: no cover
    _gelu = _gelu_scipy


def _layer_norm(x, w, b, eps):
    inv = np.float32(1.0 / x.shape[-1])   # sums, not np.mean (its Python wrapper costs more than the sum here)
    xc = x - x.sum(-1, keepdims=True) * inv
    var = (xc * xc).sum(-1, keepdims=True) * inv
    return xc / np.sqrt(var + eps) * w + b


def _np(t):
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(np.float32))


class NumpyTimeoptConv:
    """encode(x (B, m, 16) float32) -> (B, m, d) and piece_head(h (m, d), seg (P,), feats (P, 6))
    -> (P, 4): TimeoptConv.encode / .piece_head with an all-True mask."""

    def __init__(self, model):
        c = model.config
        self.k = c["kernel"]
        self.d = c["d_model"]
        self.heads = c["nhead"]
        # conv weights (out, in, k) -> (k * in, out) for the shifted-copies product
        self.c1w = _np(model.conv1.weight).transpose(2, 1, 0).reshape(-1, self.d).copy()
        self.c1b = _np(model.conv1.bias)
        self.c2w = _np(model.conv2.weight).transpose(2, 1, 0).reshape(-1, self.d).copy()
        self.c2b = _np(model.conv2.bias)
        self.layers = []
        for layer in model.encoder.layers:
            sa = layer.self_attn
            self.layers.append(dict(
                n1=(_np(layer.norm1.weight), _np(layer.norm1.bias), layer.norm1.eps),
                n2=(_np(layer.norm2.weight), _np(layer.norm2.bias), layer.norm2.eps),
                qkv=(_np(sa.in_proj_weight).T.copy(), _np(sa.in_proj_bias)),
                out=(_np(sa.out_proj.weight).T.copy(), _np(sa.out_proj.bias)),
                l1=(_np(layer.linear1.weight).T.copy(), _np(layer.linear1.bias)),
                l2=(_np(layer.linear2.weight).T.copy(), _np(layer.linear2.bias))))
        self.norm = (_np(model.norm.weight), _np(model.norm.bias), model.norm.eps)
        mlp = model.piece_head.mlp if model.piece_head is not None else None
        self.head = None if mlp is None else [(_np(mlp[i].weight).T.copy(), _np(mlp[i].bias)) for i in (0, 2, 4)]

    def _conv(self, x, w, b):
        """Conv1d along the tokens (B, m, c_in), zero padding k // 2: one product of the k shifted copies."""
        B, m, c = x.shape
        p = self.k // 2
        xp = np.zeros((B, m + 2 * p, c), np.float32)
        xp[:, p:p + m] = x
        cols = np.concatenate([xp[:, i:i + m] for i in range(self.k)], axis=2)
        return cols @ w + b

    def encode(self, x):
        x = np.asarray(x, np.float32)
        B, m, _ = x.shape
        h = self._conv(_gelu(self._conv(x, self.c1w, self.c1b)), self.c2w, self.c2b)
        H, dh = self.heads, self.d // self.heads
        scale = np.float32(1.0 / np.sqrt(dh))
        for L in self.layers:
            y = _layer_norm(h, *L["n1"])
            qkv = (y @ L["qkv"][0] + L["qkv"][1]).reshape(B, m, 3, H, dh).transpose(2, 0, 3, 1, 4)
            s = (qkv[0] * scale) @ qkv[1].transpose(0, 1, 3, 2)          # (B, H, m, m)
            s -= s.max(-1, keepdims=True)   # softmax in place (the scores are this layer's own array)
            np.exp(s, out=s)
            s /= s.sum(-1, keepdims=True)
            a = (s @ qkv[2]).transpose(0, 2, 1, 3).reshape(B, m, self.d)
            h = h + (a @ L["out"][0] + L["out"][1])
            y = _layer_norm(h, *L["n2"])
            h = h + (_gelu(y @ L["l1"][0] + L["l1"][1]) @ L["l2"][0] + L["l2"][1])
        return _layer_norm(h, *self.norm)

    def piece_head(self, h, seg, feats):
        (w0, b0), (w1, b1), (w2, b2) = self.head
        z = np.concatenate([h[seg], np.asarray(feats, np.float32)], axis=1)
        return _gelu(_gelu(z @ w0 + b0) @ w1 + b1) @ w2 + b2
