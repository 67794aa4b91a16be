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
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from policy.flow.config import REFERENCE_UNET, UNetConfig  # noqa: F401  (re-exported)


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of a scalar per batch element."""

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
        self.mid = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cond_dim, k, g), ConditionalResidualBlock1D(mid, mid, cond_dim, k, g)])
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
            raise ValueError(f"chunk length {x.shape[1]} must be a multiple of {self.config.length_multiple} for down_dims {self.config.down_dims}")
        if film is None:
            if t.dim() == 0:
                t = t.expand(x.shape[0])
            film = self.film(t, cond)
        films = iter(film)
        h = x.transpose(1, 2)
        skips = []
        for res0, res1, downsample in self.down:  # type: ignore[misc]
            h = res0(h, next(films))
            h = res1(h, next(films))
            skips.append(h)
            h = downsample(h)
        for blk in self.mid:
            h = blk(h, next(films))
        for res0, res1, upsample in self.up:  # type: ignore[misc]
            h = torch.cat([h, skips.pop()], dim=1)
            h = res0(h, next(films))
            h = res1(h, next(films))
            h = upsample(h)
        return self.final(h).transpose(1, 2)
