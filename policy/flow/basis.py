"""The chunk in a temporal DCT basis with per-coefficient standardisation (issue #17, ``PolicyConfig(chunk_basis="dct")``).

Why: trained at this budget, the network's error is about the same in every normalised number it outputs. With the
chunk represented step by step (``chunk_basis="time"``) that error is white in time: the roll-outs jitter where the
demonstrations' velocity spectrum falls ~10x above 1.5 Hz. Here the (per-dimension standardised) chunk ``(Tp, A)`` is
taken to its orthonormal DCT-II coefficients along time (per action channel), and each coefficient ``(k, a)`` is
standardised with the training chunks' own mean / std. The high-frequency coefficients are small in the
demonstrations, so the same normalised error maps back to little high-frequency motion: the roll-outs get the
demonstrations' spectrum without any content being cut off (every coefficient is still there, unlike a low-pass).
Flow matching (its noise included) runs in that standardised coefficient space; the sampler maps back with the
inverse DCT. Linear and invertible, so nothing is lost.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

#: Smallest coefficient std (units of the per-dimension standardised action): only guards an exactly constant
#: coefficient (a dimension constant over every chunk); a small std is what makes the basis work, so no larger floor.
COEF_STD_FLOOR = 1e-4


def dct_matrix(n: int) -> Tensor:
    """Orthonormal DCT-II matrix ``D`` (n, n): coefficients ``c = D @ x`` of a length-n signal ``x``; ``x = D.T @ c``."""
    if n < 1:
        raise ValueError(f"the DCT length must be >= 1 (got {n})")
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    d = torch.cos(math.pi * (i + 0.5) * k / n) * math.sqrt(2.0 / n)
    d[0] /= math.sqrt(2.0)
    return d.float()


class DctChunkBasis(nn.Module):
    """Standardised DCT coefficients of a standardised chunk ``(B, Tp, A)`` and back; statistics are saved buffers.

    ``power`` < 1 divides each coefficient by ``std ** power`` only (a partial whitening: the high-frequency coefficients
    still shrink, by less, and the low ones, the posture, are not scaled up by their own large spread as much).
    """

    mean: Tensor  # (Tp, A) buffers, saved with the model
    std: Tensor
    dct: Tensor  # (Tp, Tp), rebuilt from Tp (not saved)

    def __init__(self, horizon: int, dim: int, power: float = 1.0) -> None:
        super().__init__()
        if not 0.0 < power <= 1.0:
            raise ValueError(f"the coefficient scale's power must be in (0, 1] (got {power})")
        self.power = power
        self.register_buffer("mean", torch.zeros(horizon, dim))
        self.register_buffer("std", torch.ones(horizon, dim))
        self.register_buffer("dct", dct_matrix(horizon), persistent=False)

    def coefficients(self, x: Tensor) -> Tensor:
        """Raw DCT coefficients (B, Tp, A) of chunks (B, Tp, A), along the time axis."""
        return torch.matmul(self.dct, x)

    def fit(self, chunks: Tensor) -> None:
        """Set the per-coefficient statistics from standardised training chunks (N, Tp, A)."""
        if chunks.ndim != 3 or chunks.shape[1:] != self.mean.shape:
            raise ValueError(f"expected chunks (N, {tuple(self.mean.shape)}), got {tuple(chunks.shape)}")
        c = torch.matmul(self.dct.double(), chunks.double())
        self.mean.copy_(c.mean(0).float())
        self.std.copy_(c.std(0, unbiased=False).clamp_min(COEF_STD_FLOOR).pow(self.power).float())

    def forward(self, x: Tensor) -> Tensor:
        """Standardised coefficients of standardised chunks (B, Tp, A)."""
        return (self.coefficients(x) - self.mean) / self.std

    def inverse(self, z: Tensor) -> Tensor:
        """Standardised chunks (B, Tp, A) of standardised coefficients."""
        return torch.matmul(self.dct.t(), z * self.std + self.mean)
