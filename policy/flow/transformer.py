"""The alternative velocity network (issue #7): a 1D transformer over the action chunk with adaLN conditioning.

Same interface as :class:`policy.flow.model.ConditionalUnet1D`:
``net(x, t, cond, film=None) -> v`` with ``x`` / ``v`` of shape
``(B, Tp, action_dim)``, flow time ``t`` (B,) or scalar, condition
``cond`` (B, cond_dim); ``net.film(t, cond)`` precomputes everything that
depends only on ``(t, cond)`` (a list of (B, ...) tensors, sliceable along
the batch like the U-Net's), so :func:`policy.flow.matching.euler_sample`
runs it unchanged.

Architecture (DiT-style, Peebles & Xie 2023, on Diffusion Policy's
action-token layout): every chunk step is a token (``Linear(action_dim,
d_model)`` + a learned positional embedding); ``n_layers`` pre-norm blocks
``x += g1 * Attn(LN(x) * (1 + s1) + b1)``, ``x += g2 * MLP(LN(x) * (1 + s2) +
b2)`` with full (non-causal) multi-head self-attention over the chunk and a
GELU MLP; the shift / scale / gate of each block (adaLN-Zero: the
modulation layers start at zero, so every block starts as the identity)
come from ``c = MLP(sinusoidal(time_scale * t)) + Linear(cond)``; a final
modulated LayerNorm and a zero-initialised ``Linear(d_model, action_dim)``.
Conditioning by modulation instead of prefix tokens keeps the sequence at
``Tp`` tokens and makes the whole condition path precomputable (as the
U-Net's FiLM) for all Euler steps of a chunk at once.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from policy.flow.config import TransformerConfig  # re-exported
from policy.flow.model import SinusoidalPosEmb


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1.0 + scale[:, None]) + shift[:, None]


class AdaLNBlock(nn.Module):
    """Pre-norm transformer block whose LayerNorms are modulated (shift, scale) and whose branches are gated by the condition."""

    def __init__(self, d: int, n_heads: int, ff_mult: int, dropout: float) -> None:
        super().__init__()
        self.d, self.n_heads, self.dropout = d, n_heads, dropout
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.Linear(d, ff_mult * d), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(ff_mult * d, d))
        self.modulation = nn.Linear(d, 6 * d)  # from SiLU(c)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def film(self, c: Tensor) -> Tensor:
        """(B, 6, d): shift1, scale1, gate1, shift2, scale2, gate2 from the activated condition embedding (B, d)."""
        return self.modulation(c).reshape(c.shape[0], 6, self.d)

    def forward(self, x: Tensor, film: Tensor) -> Tensor:
        b, n, d = x.shape
        h = _modulate(self.norm1(x), film[:, 0], film[:, 1])
        q, k, v = self.qkv(h).reshape(b, n, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        x = x + film[:, 2, None] * self.proj(a.transpose(1, 2).reshape(b, n, d))
        h = _modulate(self.norm2(x), film[:, 3], film[:, 4])
        return x + film[:, 5, None] * self.mlp(h)


class ConditionalTransformer1D(nn.Module):
    """Velocity field ``v(x_t, t | cond)`` over an action chunk; drop-in for :class:`ConditionalUnet1D`."""

    def __init__(self, config: TransformerConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        d = c.d_model
        self.time_encoder = nn.Sequential(SinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        self.cond_encoder = nn.Linear(c.cond_dim, d) if c.cond_dim else None
        self.input = nn.Linear(c.action_dim, d)
        self.pos = nn.Parameter(torch.randn(1, c.max_len, d) * 0.02)
        self.drop = nn.Dropout(c.dropout)
        self.blocks = nn.ModuleList([AdaLNBlock(d, c.n_heads, c.ff_mult, c.dropout) for _ in range(c.n_layers)])
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(d, 2 * d)
        self.output = nn.Linear(d, c.action_dim)
        for lin in (self.final_modulation, self.output):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def film(self, t: Tensor, cond: Tensor) -> list[Tensor]:
        """Modulation of every block and of the output layer for flow times ``t`` (B,) and conditions ``cond`` (B, cond_dim)."""
        emb = self.time_encoder(t * self.config.time_scale)
        if self.cond_encoder is not None:
            emb = emb + self.cond_encoder(cond)
        c = F.silu(emb)
        return [blk.film(c) for blk in self.blocks] + [self.final_modulation(c).reshape(c.shape[0], 2, self.config.d_model)]

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, film: list[Tensor] | None = None) -> Tensor:
        """Velocity (B, Tp, action_dim) at ``x`` (B, Tp, action_dim), flow time ``t`` (B,) or scalar, condition (B, cond_dim).

        ``film``: precomputed :meth:`film` of ``(t, cond)`` (then ``t`` and ``cond`` are not used).

        Raises:
            ValueError: a chunk longer than ``config.max_len``.
        """
        n = x.shape[1]
        if n > self.config.max_len:
            raise ValueError(f"chunk length {n} exceeds the positional embedding's max_len {self.config.max_len}")
        if film is None:
            if t.dim() == 0:
                t = t.expand(x.shape[0])
            film = self.film(t, cond)
        h = self.drop(self.input(x) + self.pos[:, :n])
        for blk, f in zip(self.blocks, film):
            h = blk(h, f)
        last = film[-1]
        return self.output(_modulate(self.final_norm(h), last[:, 0], last[:, 1]))
