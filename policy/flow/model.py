"""The velocity network: a 1D temporal U-Net with FiLM conditioning.

Architecture as Diffusion Policy's ``ConditionalUnet1D`` (Chi et al. 2023):
the action chunk ``(B, Tp, action_dim)`` is treated as a 1D signal over time
with ``action_dim`` channels; residual blocks of two ``Conv1d -> GroupNorm ->
Mish`` layers, each block modulated (FiLM: per-channel scale and bias) by a
condition vector = [sinusoidal embedding of the flow time t (through a small
MLP), global condition (mood one-hot + observation history)]; strided-conv
down-sampling, transposed-conv up-sampling, skip connections between the
levels. Output: the velocity field, same shape as the input.

Flow time ``t`` lies in [0, 1]; it is multiplied by ``time_scale`` before the
sinusoidal embedding (the embedding's frequencies were designed for integer
diffusion steps up to ~1000).

Default size (:class:`UNetConfig`): ``down_dims=(64, 128, 256)``, kernel 5,
GroupNorm 8 groups, time embedding 64: about 1/16 of the reference network's
parameters (Diffusion Policy's low-dim U-Net, ``down_dims=(256, 512, 1024)``,
~66 M parameters, :data:`REFERENCE_UNET`). Reason: the budget is one chunk
(Tp=32) with 10 Euler steps, i.e. 10 network evaluations, in < 10 ms on a
CPU; the reference network takes far longer per evaluation (see
``teleop-rt measure policy``), while the policy's signal (38 action
channels, 10 Hz, a few seconds) is small. Channel counts stay multiples of
the GroupNorm groups.

Speed: :meth:`ConditionalUnet1D.film` computes every block's FiLM scale and
bias once for all Euler steps of a chunk (they depend only on t and the
condition), so the integration loop runs only the convolution path.
:meth:`ConditionalUnet1D.euler_loop` builds the batch-1 real-time form of the
whole Euler loop (:class:`UNetEulerLoop`: same weights, same arithmetic up to
float rounding, convolutions as single GEMMs) that
:class:`policy.flow.matching.FastSampler` traces into one TorchScript graph.
"""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import Tensor, nn

from policy.flow import integrators
from policy.flow.config import REFERENCE_UNET, UNetConfig  # noqa: F401  (re-exported)


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of a scalar per batch element."""

    freqs: Tensor  # buffer

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        arg = x.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2), nn.GroupNorm(n_groups, c_out), nn.Mish())

    @property
    def conv(self) -> nn.Conv1d:
        return cast(nn.Conv1d, self[0])  # nn.Sequential items are typed as plain nn.Module

    @property
    def norm(self) -> nn.GroupNorm:
        return cast(nn.GroupNorm, self[1])  # as conv


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale, bias from the condition) between them; residual connection."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.c_out = c_out
        self.block0 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.block1 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def film(self, cond: Tensor) -> Tensor:
        """(B, 2, c_out, 1): scale and bias."""
        return self.cond_encoder(cond).reshape(cond.shape[0], 2, self.c_out, 1)

    def forward(self, x: Tensor, film: Tensor) -> Tensor:
        out = self.block0(x)
        out = film[:, 0] * out + film[:, 1]
        out = self.block1(out)
        return out + self.residual(x)


def _fast_pair(level: nn.Module) -> tuple[_FastResidualBlock, _FastResidualBlock]:
    """The two blocks of a :class:`UNetEulerLoop` level (an ``nn.ModuleList``; its items are typed as plain ``nn.Module``)."""
    res0, res1 = _items(level)
    return cast(_FastResidualBlock, res0), cast(_FastResidualBlock, res1)


def _items(level: nn.Module) -> list[nn.Module]:
    """The modules of a U-Net level: an ``nn.ModuleList``, typed as plain ``nn.Module`` as an item of the outer one."""
    return list(cast(nn.ModuleList, level))


class ConditionalUnet1D(nn.Module):
    """Velocity field ``v(x_t, t | cond)`` over an action chunk."""

    def __init__(self, config: UNetConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        dsed = c.time_embed_dim
        self.time_encoder = nn.Sequential(SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed))
        cond_dim = dsed + c.cond_dim
        dims = [c.action_dim, *c.down_dims]
        in_out = list(zip(dims[:-1], dims[1:]))
        k, g = c.kernel_size, c.n_groups

        self.down = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(d_in, d_out, cond_dim, k, g),
                        ConditionalResidualBlock1D(d_out, d_out, cond_dim, k, g),
                        nn.Conv1d(d_out, d_out, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = c.down_dims[-1]
        self.mid = nn.ModuleList(
            [ConditionalResidualBlock1D(mid, mid, cond_dim, k, g), ConditionalResidualBlock1D(mid, mid, cond_dim, k, g)]
        )
        self.up = nn.ModuleList()
        for d_in, d_out in reversed(in_out[1:]):  # as Diffusion Policy: every up level up-samples; the top level's skip is unused
            self.up.append(
                nn.ModuleList(
                    [
                        ConditionalResidualBlock1D(2 * d_out, d_in, cond_dim, k, g),
                        ConditionalResidualBlock1D(d_in, d_in, cond_dim, k, g),
                        nn.ConvTranspose1d(d_in, d_in, 4, stride=2, padding=1),
                    ]
                )
            )
        start = c.down_dims[0]
        self.final = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, c.action_dim, 1))
        self._blocks: list[ConditionalResidualBlock1D] = [m for m in self.modules() if isinstance(m, ConditionalResidualBlock1D)]

    # Typed views of the nn.ModuleLists (their items are typed as plain nn.Module): the modules built above, in order.
    @property
    def down_levels(self) -> list[tuple[ConditionalResidualBlock1D, ConditionalResidualBlock1D, nn.Module]]:
        """(res0, res1, downsample) of every down level; downsample: a strided Conv1d, or Identity on the last level."""
        return [(cast(ConditionalResidualBlock1D, r0), cast(ConditionalResidualBlock1D, r1), d) for r0, r1, d in map(_items, self.down)]

    @property
    def mid_blocks(self) -> list[ConditionalResidualBlock1D]:
        return [cast(ConditionalResidualBlock1D, blk) for blk in self.mid]

    @property
    def up_levels(self) -> list[tuple[ConditionalResidualBlock1D, ConditionalResidualBlock1D, nn.ConvTranspose1d]]:
        """(res0, res1, upsample) of every up level."""
        return [
            (cast(ConditionalResidualBlock1D, r0), cast(ConditionalResidualBlock1D, r1), cast(nn.ConvTranspose1d, u))
            for r0, r1, u in map(_items, self.up)
        ]

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def film(self, t: Tensor, cond: Tensor) -> list[Tensor]:
        """FiLM parameters of every residual block for flow times ``t`` (B,) and conditions ``cond`` (B, cond_dim)."""
        emb = self.time_encoder(t * self.config.time_scale)
        full = torch.cat([emb, cond], dim=-1) if cond.shape[-1] else emb
        return [blk.film(full) for blk in self._blocks]

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, film: list[Tensor] | None = None) -> Tensor:
        """Velocity (B, Tp, action_dim) at ``x`` (B, Tp, action_dim), flow time ``t`` (B,) or scalar, condition (B, cond_dim).

        ``film``: precomputed :meth:`film` of ``(t, cond)`` (then ``t`` and ``cond`` are not used).

        Raises:
            ValueError: a chunk length that is not a multiple of ``config.length_multiple``.
        """
        if x.shape[1] % self.config.length_multiple:
            raise ValueError(
                f"chunk length {x.shape[1]} must be a multiple of {self.config.length_multiple} for down_dims {self.config.down_dims}"
            )
        if film is None:
            if t.dim() == 0:
                t = t.expand(x.shape[0])
            film = self.film(t, cond)
        films = iter(film)
        h = x.transpose(1, 2)
        skips = []
        for res0, res1, downsample in self.down_levels:
            h = res0(h, next(films))
            h = res1(h, next(films))
            skips.append(h)
            h = downsample(h)
        for blk in self.mid:
            h = blk(h, next(films))
        for res0, res1, upsample in self.up_levels:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res0(h, next(films))
            h = res1(h, next(films))
            h = upsample(h)
        return self.final(h).transpose(1, 2)

    def euler_loop(self, horizon: int, steps: int, *, method: str = "euler", prediction: str = "velocity") -> UNetEulerLoop:
        """The batch-1 Euler loop of this network for chunks of ``horizon`` steps and ``steps`` Euler steps (a weight snapshot).

        Raises:
            ValueError: a horizon that is not a multiple of ``config.length_multiple``, or ``steps < 1``.
        """
        return UNetEulerLoop(self, horizon, steps, method=method, prediction=prediction)


# --- batch-1 real-time form (issue #7) ------------------------------------------------------------------------------
# At batch 1 the eager U-Net costs ~25-40 us per Conv1d (``thnn`` im2col + GEMM + dispatch), ~10x its FLOPs, and ~100 small
# view / add / module-call operations per evaluation besides. The classes below compute the same function with fewer,
# cheaper operators. Activations are time-major (L, C) matrices. Every convolution is ONE ``addmm`` of the input with the
# weights of all k taps side by side (C_in, k * C_out), written into a buffer with zero rows for the padding, then ONE
# strided sum over the taps (no pad copy, no im2col copy; the sum runs along contiguous channels); a residual block's
# 1x1 shortcut shares its first convolution's GEMM (same input, extra columns). GroupNorm reads the
# (L, C) matrix as a channels-last (1, C, 1, L) tensor (its channels-last kernel: no transposing copy either way). Only
# the summation order inside the convolutions differs from eager (float rounding, ~1e-7 relative). The module is meant
# to be traced (``torch.jit.trace``) with the Euler loop unrolled, so that no Python runs per operator.


def _tap_weight(w: Tensor) -> Tensor:
    """(C_out, C_in, k) Conv1d weight -> (C_in, k * C_out): column ``j * C_out + o`` is tap j of output channel o."""
    c_out, c_in, k = w.shape
    return w.detach().permute(1, 2, 0).reshape(c_in, k * c_out).contiguous()


class _TapConv(nn.Module):
    """``nn.Conv1d`` (any kernel and stride, zero padding) of a time-major (L, C_in) input -> (L_out, C_out).

    ``side``: a 1x1 convolution of the same input (a residual block's shortcut), computed by the same GEMM: its output
    is the third view of :meth:`buffer`, valid after :meth:`forward` until the next call.
    """

    weight: Tensor  # buffers
    bias: Tensor

    def __init__(self, conv: nn.Conv1d, length: int, side: nn.Conv1d | None = None) -> None:
        super().__init__()
        (k,), (s,), pad = conv.kernel_size, conv.stride, conv.padding
        if conv.groups != 1 or conv.dilation != (1,) or not isinstance(pad, tuple) or conv.padding_mode != "zeros":
            raise ValueError("only plain zero-padded Conv1d layers have a tap form")
        (p,) = pad
        self.k, self.s, self.p, self.length, self.c_out = k, s, p, length, conv.out_channels
        self.l_out = (length + 2 * p - k) // s + 1
        bias = torch.zeros(k, self.c_out)
        if conv.bias is not None:
            bias[min(p, k - 1)] = conv.bias.detach()  # on the centre tap: its input row is never a padding row
        weight, bias = _tap_weight(conv.weight), bias.reshape(-1)
        self.c_side = 0
        if side is not None:
            if side.kernel_size != (1,) or side.stride != (1,) or s != 1 or side.bias is None:
                raise ValueError("the side convolution must be 1x1 with a bias, beside a stride-1 convolution")
            self.c_side = side.out_channels
            weight = torch.cat([weight, side.weight.detach()[:, :, 0].t()], dim=1).contiguous()
            bias = torch.cat([bias, side.bias.detach()])
        self.register_buffer("weight", weight)
        self.register_buffer("bias", bias)

    def buffer(self) -> tuple[Tensor, Tensor, Tensor]:
        """Views of a new tap buffer (rows: padding, input steps, padding): the rows the GEMM writes, the taps to sum, the side output.

        Made once per chunk and reused by every Euler step (the padding rows are never written, so they stay zero).
        """
        kc = self.k * self.c_out
        row = kc + self.c_side
        buf = torch.zeros(self.length + 2 * self.p, row)
        # out[t, o] = sum_j buf[t * s + j, j * C_out + o]
        taps = buf.as_strided((self.l_out, self.k, self.c_out), (self.s * row, row + self.c_out, 1))
        rows = buf[self.p : self.p + self.length]
        return rows, taps, rows[:, kc:]

    def forward(self, x: Tensor, buf: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        torch.addmm(self.bias, x, self.weight, out=buf[0])
        return buf[1].sum(1)


class _TapConvTranspose(nn.Module):
    """``nn.ConvTranspose1d(C, C', 4, stride=2, padding=1)`` (the U-Net's up-sampling) of a time-major (L, C) input -> (2L, C').

    out[2m] = x[m] W1 + x[m-1] W3 and out[2m+1] = x[m+1] W0 + x[m] W2 (W_j: tap j); bias on taps 1 and 2 (never padding).
    """

    weight: Tensor  # buffers
    bias: Tensor

    def __init__(self, conv: nn.ConvTranspose1d, length: int) -> None:
        super().__init__()
        if conv.kernel_size != (4,) or conv.stride != (2,) or conv.padding != (1,) or conv.output_padding != (0,) or conv.groups != 1:
            raise ValueError("only ConvTranspose1d(kernel 4, stride 2, padding 1) has a tap form")
        self.length, self.c_out = length, conv.out_channels
        self.register_buffer("weight", conv.weight.detach().permute(0, 2, 1).reshape(conv.in_channels, 4 * self.c_out).contiguous())
        bias = torch.zeros(4, self.c_out)
        if conv.bias is not None:
            bias[1] = bias[2] = conv.bias.detach()
        self.register_buffer("bias", bias.reshape(-1))

    def buffer(self) -> tuple[Tensor, Tensor, Tensor]:
        """As :meth:`_TapConv.buffer` (no side output: the third view is the second)."""
        c = self.c_out
        buf = torch.zeros(self.length + 2, 4 * c)
        # [m, parity, o, term]: term 0 = tap 3 - parity of buffer row m + parity, term 1 = tap 1 - parity of row m + 1 + parity
        taps = buf.as_strided((self.length, 2, c, 2), (4 * c, 3 * c, 1, 2 * c), 3 * c)
        return buf[1 : 1 + self.length], taps, taps

    def forward(self, x: Tensor, buf: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        torch.addmm(self.bias, x, self.weight, out=buf[0])
        return buf[1].sum(-1).view(2 * self.length, self.c_out)


class _FastConvBlock(nn.Module):
    """:class:`Conv1dBlock` on time-major (L, C) matrices."""

    norm_weight: Tensor  # buffers
    norm_bias: Tensor

    def __init__(self, block: Conv1dBlock, length: int, side: nn.Conv1d | None = None) -> None:
        super().__init__()
        conv, norm = block.conv, block.norm
        self.conv = _TapConv(conv, length, side)
        self.groups, self.eps, self.length, self.c_out = norm.num_groups, norm.eps, length, conv.out_channels
        self.register_buffer("norm_weight", norm.weight.detach().clone())
        self.register_buffer("norm_bias", norm.bias.detach().clone())

    def forward(self, x: Tensor, buf: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        y = self.conv(x, buf)  # (L, C)
        n, c = self.length, self.c_out
        y = nn.functional.group_norm(
            y.as_strided((1, c, 1, n), (n * c, 1, n * c, c)), self.groups, self.norm_weight, self.norm_bias, self.eps
        )
        # channels-last in, channels-last out: back to (L, C) as a view (reshape would copy, correctly, if it were not)
        return nn.functional.mish(y).permute(0, 2, 3, 1).reshape(n, c)


class _FastResidualBlock(nn.Module):
    """:class:`ConditionalResidualBlock1D` on time-major (L, C) matrices; FiLM scale and bias are (C,) vectors.

    A 1x1 shortcut convolution rides on the first convolution's GEMM (same input).
    """

    def __init__(self, block: ConditionalResidualBlock1D, length: int) -> None:
        super().__init__()
        side = block.residual if isinstance(block.residual, nn.Conv1d) else None
        self.has_residual_conv = side is not None
        self.block0 = _FastConvBlock(block.block0, length, side)
        self.block1 = _FastConvBlock(block.block1, length)

    def buffers_for_chunk(self) -> list[tuple[Tensor, Tensor, Tensor]]:
        return [self.block0.conv.buffer(), self.block1.conv.buffer()]

    def forward(self, x: Tensor, scale: Tensor, bias: Tensor, bufs: list[tuple[Tensor, Tensor, Tensor]]) -> Tensor:
        out = torch.addcmul(bias, self.block0(x, bufs[0]), scale)  # FiLM: scale * out + bias
        out = self.block1(out, bufs[1])
        return out + (bufs[0][2] if self.has_residual_conv else x)


class UNetEulerLoop(nn.Module):
    """``euler_sample`` of a :class:`ConditionalUnet1D` at batch 1 for a fixed horizon and number of steps, in traceable form.

    ``forward(x0, cond)``: the noise (1, horizon, action_dim) and the condition (1, cond_dim) -> the integrated chunk
    (1, horizon, action_dim), normalised, as :func:`policy.flow.matching.euler_sample` with ``x0``. The FiLM parameters of
    all steps are computed in one batch first (as eager); the weights are copied at construction (rebuild after changing them).
    """

    final_weight: Tensor  # buffers
    final_bias: Tensor

    def __init__(self, net: ConditionalUnet1D, horizon: int, steps: int, *, method: str = "euler", prediction: str = "velocity") -> None:
        super().__init__()
        if steps < 1:
            raise ValueError(f"steps must be >= 1 (got {steps})")
        integrators.check(method, steps)
        self.method, self.prediction = method, prediction
        self.times = integrators.eval_times(method, steps)  # flow time of each network evaluation (``steps`` = evaluations)
        if horizon % net.config.length_multiple:
            raise ValueError(
                f"chunk length {horizon} must be a multiple of {net.config.length_multiple} for down_dims {net.config.down_dims}"
            )
        self.net = net  # for film() only: the condition path runs as in eager
        self.horizon, self.steps = horizon, steps
        lengths = [horizon // 2**i for i in range(len(net.down))]
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        for i, (res0, res1, downsample) in enumerate(net.down_levels):
            self.down.append(nn.ModuleList([_FastResidualBlock(res0, lengths[i]), _FastResidualBlock(res1, lengths[i])]))
            if isinstance(downsample, nn.Conv1d):
                self.downsample.append(_TapConv(downsample, lengths[i]))
        self.mid = nn.ModuleList([_FastResidualBlock(blk, lengths[-1]) for blk in net.mid_blocks])
        self.up = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for i, (res0, res1, upsample) in enumerate(net.up_levels):
            length = lengths[len(lengths) - 1 - i]
            self.up.append(nn.ModuleList([_FastResidualBlock(res0, length), _FastResidualBlock(res1, length)]))
            self.upsample.append(_TapConvTranspose(upsample, length))
        self.final_block = _FastConvBlock(cast(Conv1dBlock, net.final[0]), horizon)  # nn.Sequential items: plain nn.Module
        final_conv = cast(nn.Conv1d, net.final[1])
        self.register_buffer("final_weight", final_conv.weight.detach()[:, :, 0].t().contiguous())  # (C, action_dim)
        final_bias = cast(Tensor, final_conv.bias)  # not None: the final Conv1d is built with a bias
        self.register_buffer("final_bias", final_bias.detach().clone())

    # Typed views of the nn.ModuleLists built above (their items are typed as plain nn.Module).
    @property
    def _down_pairs(self) -> list[tuple[_FastResidualBlock, _FastResidualBlock]]:
        return [_fast_pair(level) for level in self.down]

    @property
    def _mid_blocks(self) -> list[_FastResidualBlock]:
        return [cast(_FastResidualBlock, blk) for blk in self.mid]

    @property
    def _up_pairs(self) -> list[tuple[_FastResidualBlock, _FastResidualBlock]]:
        return [_fast_pair(level) for level in self.up]

    @property
    def _downsamples(self) -> list[_TapConv]:
        return [cast(_TapConv, d) for d in self.downsample]

    @property
    def _upsamples(self) -> list[_TapConvTranspose]:
        return [cast(_TapConvTranspose, u) for u in self.upsample]

    def _buffers_for_chunk(self) -> tuple[list[list[tuple[Tensor, Tensor, Tensor]]], list[tuple[Tensor, Tensor, Tensor]]]:
        blocks: list[list[tuple[Tensor, Tensor, Tensor]]] = []
        for res0, res1 in self._down_pairs:
            blocks += [res0.buffers_for_chunk(), res1.buffers_for_chunk()]
        blocks += [blk.buffers_for_chunk() for blk in self._mid_blocks]
        for res0, res1 in self._up_pairs:
            blocks += [res0.buffers_for_chunk(), res1.buffers_for_chunk()]
        other = [d.buffer() for d in self._downsamples] + [u.buffer() for u in self._upsamples] + [self.final_block.conv.buffer()]
        return blocks, other

    def velocity(
        self,
        x: Tensor,
        film: list[tuple[Tensor, Tensor]],
        bufs: list[list[tuple[Tensor, Tensor, Tensor]]],
        other: list[tuple[Tensor, Tensor, Tensor]],
    ) -> Tensor:
        """The network at one Euler step: ``x`` (horizon, action_dim) -> velocity (horizon, action_dim), both time-major.

        ``film``: (scale, bias) of every residual block at this step.
        """
        i, skips = 0, []
        h = x
        n_down = len(self.downsample)
        for level, (res0, res1) in enumerate(self._down_pairs):
            h = res0(h, film[i][0], film[i][1], bufs[i])
            h = res1(h, film[i + 1][0], film[i + 1][1], bufs[i + 1])
            i += 2
            skips.append(h)
            if level < n_down:
                h = self.downsample[level](h, other[level])
        for blk in self._mid_blocks:
            h = blk(h, film[i][0], film[i][1], bufs[i])
            i += 1
        for j, ((res0, res1), upsample) in enumerate(zip(self._up_pairs, self._upsamples)):
            h = torch.cat([h, skips.pop()], dim=1)  # channels: as eager's cat along dim 1 of (B, C, L)
            h = res0(h, film[i][0], film[i][1], bufs[i])
            h = res1(h, film[i + 1][0], film[i + 1][1], bufs[i + 1])
            i += 2
            h = upsample(h, other[n_down + j])
        h = self.final_block(h, other[-1])
        return torch.addmm(self.final_bias, h, self.final_weight)

    def forward(self, x0: Tensor, cond: Tensor) -> Tensor:
        k_steps = self.steps
        times = torch.tensor(self.times, dtype=cond.dtype, device=cond.device)
        films = self.net.film(times, cond.expand(k_steps, -1))  # (K, 2, C, 1) per block, evaluation-major as in sample_chunk
        per_block = []
        for f in films:
            scale, bias = f[..., 0].unbind(1)  # (K, C) each
            per_block.append((scale.unbind(0), bias.unbind(0)))
        bufs, other = self._buffers_for_chunk()

        def velocity(x: Tensor, k: int) -> Tensor:
            out = self.velocity(x, [(s[k], b[k]) for s, b in per_block], bufs, other)
            return integrators.to_velocity(out, x, self.times[k], self.prediction)

        return integrators.integrate(x0[0], velocity, self.method, k_steps)[None]
