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

:meth:`ConditionalTransformer1D.euler_loop` builds the batch-1 real-time form of
the Euler loop (:class:`TransformerEulerLoop`, same weights and arithmetic up to
float rounding) that :class:`policy.flow.matching.FastSampler` traces.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from policy.flow import integrators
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

    @property
    def adaln_blocks(self) -> list[AdaLNBlock]:
        """``blocks``, typed (``nn.ModuleList`` items are typed as plain ``nn.Module``)."""
        return [cast(AdaLNBlock, blk) for blk in self.blocks]

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def film(self, t: Tensor, cond: Tensor) -> list[Tensor]:
        """Modulation of every block and of the output layer for flow times ``t`` (B,) and conditions ``cond`` (B, cond_dim)."""
        emb = self.time_encoder(t * self.config.time_scale)
        if self.cond_encoder is not None:
            emb = emb + self.cond_encoder(cond)
        c = F.silu(emb)
        return [blk.film(c) for blk in self.adaln_blocks] + [self.final_modulation(c).reshape(c.shape[0], 2, self.config.d_model)]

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

    def euler_loop(self, horizon: int, steps: int, *, method: str = "euler", prediction: str = "velocity") -> TransformerEulerLoop:
        """The batch-1 Euler loop of this network for chunks of ``horizon`` steps and ``steps`` Euler steps (a weight snapshot).

        Raises:
            ValueError: a horizon longer than ``config.max_len``, or ``steps < 1``.
        """
        return TransformerEulerLoop(self, horizon, steps, method=method, prediction=prediction)


# --- batch-1 real-time form (issue #7) ------------------------------------------------------------------------------
# Same function as the eager blocks, with fewer / cheaper operators at batch 1: weights pre-transposed for ``addmm``
# (MKL is up to ~2x faster on (K, N) than on the transposed (N, K) that ``F.linear`` passes for these shapes), the
# modulation and the gates as one ``addcmul`` each (``1 + scale`` precomputed for all steps with the rest of the
# condition path), attention on 4-D (1, heads, n, d_head) tensors (the fused CPU kernel; 3-D inputs take a slower path),
# and the tanh-GELU as ``x * sigmoid(2u)`` (= ``0.5 x (1 + tanh(u))``, u = sqrt(2/pi) (x + 0.044715 x^3)): ATen's tanh-GELU
# kernel costs ~2 ns per element, this form ~1.2. Differences from eager: float rounding only (~1e-7 relative).

_GELU_2C = 2.0 * math.sqrt(2.0 / math.pi)


def _gelu_tanh(x: Tensor) -> Tensor:
    u = torch.addcmul(x, x * x, x, value=0.044715)
    return x * torch.sigmoid_(u.mul_(_GELU_2C))


def _linear_weights(layer: nn.Linear) -> tuple[Tensor, Tensor]:
    """(in, out) weight and bias of a Linear, for ``addmm(bias, x, weight)``."""
    return layer.weight.detach().t().contiguous(), layer.bias.detach().clone()


class TransformerEulerLoop(nn.Module):
    """``euler_sample`` of a :class:`ConditionalTransformer1D` at batch 1 for a fixed horizon and number of steps, in traceable form.

    ``forward(x0, cond)``: noise (1, horizon, action_dim), condition (1, cond_dim) -> integrated chunk (1, horizon, action_dim),
    normalised, as :func:`policy.flow.matching.euler_sample` with ``x0`` (eval mode: no dropout). Weights are copied at construction.
    """

    input_weight: Tensor  # buffers (the per-block ones are registered by name: see _layer)
    input_bias: Tensor
    output_weight: Tensor
    output_bias: Tensor

    def __init__(
        self, net: ConditionalTransformer1D, horizon: int, steps: int, *, method: str = "euler", prediction: str = "velocity"
    ) -> None:
        super().__init__()
        if steps < 1:
            raise ValueError(f"steps must be >= 1 (got {steps})")
        integrators.check(method, steps)
        self.method, self.prediction = method, prediction
        self.times = integrators.eval_times(method, steps)  # flow time of each network evaluation (``steps`` = evaluations)
        if horizon > net.config.max_len:
            raise ValueError(f"chunk length {horizon} exceeds the positional embedding's max_len {net.config.max_len}")
        self.net = net  # for film() only
        self.horizon, self.steps = horizon, steps
        self.d, self.n_heads = net.config.d_model, net.config.n_heads
        w_in, b_in = _linear_weights(net.input)
        self.register_buffer("input_weight", w_in)
        self.register_buffer("input_bias", (net.pos.detach()[0, :horizon] + b_in).contiguous())  # positional embedding folded in
        names = ("qkv", "proj", "mlp0", "mlp1")
        self.n_layers = len(net.blocks)
        for i, blk in enumerate(net.adaln_blocks):
            mlp0, mlp1 = cast(nn.Linear, blk.mlp[0]), cast(nn.Linear, blk.mlp[3])  # nn.Sequential items: plain nn.Module
            for name, layer in zip(names, (blk.qkv, blk.proj, mlp0, mlp1)):
                w, b = _linear_weights(layer)
                self.register_buffer(f"b{i}_{name}_weight", w)
                self.register_buffer(f"b{i}_{name}_bias", b)
        w_out, b_out = _linear_weights(net.output)
        self.register_buffer("output_weight", w_out)
        self.register_buffer("output_bias", b_out)

    def _layer(self, i: int, name: str) -> tuple[Tensor, Tensor]:
        return getattr(self, f"b{i}_{name}_bias"), getattr(self, f"b{i}_{name}_weight")

    def _norm(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, (self.d,), eps=1e-6)

    def forward(self, x0: Tensor, cond: Tensor) -> Tensor:
        k_steps, n, d, heads = self.steps, self.horizon, self.d, self.n_heads
        times = torch.tensor(self.times, dtype=cond.dtype, device=cond.device)
        films = self.net.film(times, cond.expand(k_steps, -1))  # (K, 6, d) per block, (K, 2, d) for the output
        mods = []
        for f in films[:-1]:
            shift1, scale1, gate1, shift2, scale2, gate2 = f.unbind(1)
            mods.append([m.unbind(0) for m in (shift1, scale1 + 1.0, gate1, shift2, scale2 + 1.0, gate2)])
        out_shift, out_scale = films[-1].unbind(1)
        out_shift_k, out_scale_k = out_shift.unbind(0), (out_scale + 1.0).unbind(0)

        def velocity(x: Tensor, k: int) -> Tensor:
            h = torch.addmm(self.input_bias, x, self.input_weight)
            for i in range(self.n_layers):
                shift1, scale1, gate1, shift2, scale2, gate2 = (m[k] for m in mods[i])
                u = torch.addcmul(shift1, self._norm(h), scale1)
                bias, weight = self._layer(i, "qkv")
                qkv = torch.addmm(bias, u, weight)
                q, kk, v = qkv.view(n, 3, heads, d // heads).permute(1, 2, 0, 3).unsqueeze(1).unbind(0)
                a = F.scaled_dot_product_attention(q, kk, v)[0].transpose(0, 1).reshape(n, d)
                bias, weight = self._layer(i, "proj")
                h = torch.addcmul(h, gate1, torch.addmm(bias, a, weight))
                u = torch.addcmul(shift2, self._norm(h), scale2)
                bias, weight = self._layer(i, "mlp0")
                u = _gelu_tanh(torch.addmm(bias, u, weight))
                bias, weight = self._layer(i, "mlp1")
                h = torch.addcmul(h, gate2, torch.addmm(bias, u, weight))
            v = torch.addmm(self.output_bias, torch.addcmul(out_shift_k[k], self._norm(h), out_scale_k[k]), self.output_weight)
            return integrators.to_velocity(v, x, self.times[k], self.prediction)

        return integrators.integrate(x0[0], velocity, self.method, k_steps)[None]
