"""A causal Transformer in the Qwen3 style, from scratch: RMSNorm (pre-norm), rotary positions,
grouped-query attention with QK-norm (RMSNorm over each head before rotary), gated SiLU MLP.

Two ways to run the same weights:
- `forward(x)`: x [B, S, D], a batched causal run over a clip with a sliding window of W frames
  (frame t sees frames t-W+1 .. t); rotary at absolute positions 0..S-1. For training.
- `step(x, past_key, past_value, position)`: one frame with a fixed-size KV cache of the last W frames,
  so the cost of a frame is constant. The cache holds keys *before* rotary; each step rotates the W
  cached keys by their slot index and the query by slot W-1. Rotary scores depend only on the offset
  between positions, so this equals the batched run exactly, and positions never grow (no float
  precision loss at frame 10,000). Slots older than `position` frames are masked.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .presets import TransformerConf


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    a, b = x.chunk(2, dim=-1)
    return torch.cat([-b, a], dim=-1)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x: [..., S, dh]; cos, sin: [S, dh]."""
    return x * cos + rotate_half(x) * sin


class Rotary(nn.Module):
    def __init__(self, head_dim: int, theta: float):
        super().__init__()
        inv = 1.0 / theta ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)
        self.register_buffer("inv_freq", inv.float(), persistent=False)

    def forward(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """positions: [S] -> cos, sin: [S, dh]."""
        f = positions.float()[:, None] * self.inv_freq[None, :]
        f = torch.cat([f, f], dim=-1)
        return f.cos(), f.sin()


class Attention(nn.Module):
    def __init__(self, dim: int, conf: TransformerConf):
        super().__init__()
        self.h, self.hkv, self.dh = conf.num_heads, conf.kv_heads, conf.head_dim
        if self.h % self.hkv:
            raise ValueError(f"num_heads {self.h} is not a multiple of kv_heads {self.hkv}")
        self.q_proj = nn.Linear(dim, self.h * self.dh, bias=False)
        self.k_proj = nn.Linear(dim, self.hkv * self.dh, bias=False)
        self.v_proj = nn.Linear(dim, self.hkv * self.dh, bias=False)
        self.o_proj = nn.Linear(self.h * self.dh, dim, bias=False)
        self.q_norm = RMSNorm(self.dh, conf.eps)
        self.k_norm = RMSNorm(self.dh, conf.eps)

    def _qkv(self, x: torch.Tensor):
        """x: [B, S, D] -> q [B, H, S, dh], k, v [B, Hkv, S, dh] (normed, not rotated)."""
        B, S, _ = x.shape
        q = self.q_norm(self.q_proj(x).view(B, S, self.h, self.dh)).transpose(1, 2)
        k = self.k_norm(self.k_proj(x).view(B, S, self.hkv, self.dh)).transpose(1, 2)
        v = self.v_proj(x).view(B, S, self.hkv, self.dh).transpose(1, 2)
        return q, k, v

    def _attend(self, q, k, v, bias):
        """q: [B, H, Sq, dh]; k, v: [B, Hkv, Sk, dh]; bias: [Sq, Sk] additive -> [B, Sq, H*dh]."""
        B, _, Sq, _ = q.shape
        g = self.h // self.hkv
        q = q.reshape(B, self.hkv, g * Sq, self.dh)          # group the query heads of one kv head
        att = (q @ k.transpose(-1, -2)) / math.sqrt(self.dh)
        att = att.view(B, self.hkv, g, Sq, -1) + bias
        out = att.softmax(-1).view(B, self.hkv, g * Sq, -1) @ v
        return out.view(B, self.h, Sq, self.dh).transpose(1, 2).reshape(B, Sq, self.h * self.dh)

    def forward(self, x, cos, sin, bias):
        q, k, v = self._qkv(x)
        return self.o_proj(self._attend(apply_rotary(q, cos, sin), apply_rotary(k, cos, sin), v, bias))

    def step(self, x, past_k, past_v, cos_w, sin_w, bias):
        """x: [1, 1, D]; past_k, past_v: [Hkv, W, dh] -> out [1, 1, D], present_k, present_v."""
        q, k, v = self._qkv(x)
        pk = torch.cat([past_k[:, 1:], k[0]], dim=1)
        pv = torch.cat([past_v[:, 1:], v[0]], dim=1)
        qr = apply_rotary(q, cos_w[-1:], sin_w[-1:])
        kr = apply_rotary(pk, cos_w, sin_w)[None]
        return self.o_proj(self._attend(qr, kr, pv[None], bias)), pk, pv


class MLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.gate = nn.Linear(dim, hidden, bias=False)
        self.up = nn.Linear(dim, hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)
        self.act = nn.SiLU()

    def forward(self, x):
        return self.down(self.act(self.gate(x)) * self.up(x))


class Block(nn.Module):
    def __init__(self, dim: int, conf: TransformerConf):
        super().__init__()
        self.norm1 = RMSNorm(dim, conf.eps)
        self.attn = Attention(dim, conf)
        self.norm2 = RMSNorm(dim, conf.eps)
        self.mlp = MLP(dim, conf.intermediate)

    def forward(self, x, cos, sin, bias):
        x = x + self.attn(self.norm1(x), cos, sin, bias)
        return x + self.mlp(self.norm2(x))

    def step(self, x, pk, pv, cos_w, sin_w, bias):
        a, pk, pv = self.attn.step(self.norm1(x), pk, pv, cos_w, sin_w, bias)
        x = x + a
        return x + self.mlp(self.norm2(x)), pk, pv


class CausalTransformer(nn.Module):
    def __init__(self, dim: int, conf: TransformerConf):
        super().__init__()
        self.conf = conf
        self.layers = nn.ModuleList(Block(dim, conf) for _ in range(conf.num_layers))
        self.norm = RMSNorm(dim, conf.eps)
        self.rotary = Rotary(conf.head_dim, conf.rope_theta)

    def cache_shape(self) -> tuple[int, int, int, int]:
        c = self.conf
        return (c.num_layers, c.kv_heads, c.window, c.head_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, S, D] -> [B, S, D], causal within a window of W frames."""
        S = x.shape[1]
        pos = torch.arange(S, device=x.device)
        cos, sin = self.rotary(pos)
        d = pos[:, None] - pos[None, :]
        allowed = (d >= 0) & (d < self.conf.window)
        bias = torch.zeros(S, S, device=x.device).masked_fill(~allowed, float("-inf"))
        for layer in self.layers:
            x = layer(x, cos, sin, bias)
        return self.norm(x)

    def step(self, x: torch.Tensor, past_key: torch.Tensor, past_value: torch.Tensor, position: torch.Tensor):
        """x: [1, D]; past_key, past_value: [L, Hkv, W, dh]; position: [1] int64 (frames seen before
        this one) -> (y [1, D], present_key, present_value [L, Hkv, W, dh])."""
        W = self.conf.window
        slots = torch.arange(W, device=x.device)
        cos_w, sin_w = self.rotary(slots)
        valid = slots >= (W - 1) - position          # slot j holds frame position - (W-1) + j
        bias = torch.zeros(W, device=x.device).masked_fill(~valid, float("-inf"))[None]
        h = x[None]
        keys, values = [], []
        for i, layer in enumerate(self.layers):
            h, pk, pv = layer.step(h, past_key[i], past_value[i], cos_w, sin_w, bias)
            keys.append(pk)
            values.append(pv)
        return self.norm(h)[0], torch.stack(keys), torch.stack(values)
