"""Sizes of the flow-matching U-Net, kept free of torch so the CLI can read defaults without loading it."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class UNetConfig:
    """Sizes of :class:`ConditionalUnet1D`.

    Attributes:
        action_dim: channels of the action chunk (38 for the policy's action vector).
        cond_dim: length of the global condition vector.
        down_dims: channels of each U-Net level; the chunk length must be a
            multiple of ``2 ** (len(down_dims) - 1)``.
        kernel_size: temporal kernel of the residual blocks' convolutions (odd).
        n_groups: GroupNorm groups (divides every entry of ``down_dims``).
        time_embed_dim: size of the flow-time embedding.
        time_scale: ``t`` in [0, 1] is multiplied by this before the sinusoidal embedding.
    """

    action_dim: int = 38
    cond_dim: int = 0
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 32
    time_scale: float = 1000.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "down_dims", tuple(int(d) for d in self.down_dims))
        if self.action_dim < 1 or self.cond_dim < 0:
            raise ValueError(f"action_dim must be >= 1 and cond_dim >= 0 (got {self.action_dim}, {self.cond_dim})")
        if not self.down_dims or any(d < 1 or d % self.n_groups for d in self.down_dims):
            raise ValueError(f"down_dims {self.down_dims} must be non-empty multiples of n_groups={self.n_groups}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd (got {self.kernel_size})")
        if self.time_embed_dim < 4 or self.time_embed_dim % 2:
            raise ValueError(f"time_embed_dim must be even and >= 4 (got {self.time_embed_dim})")

    @property
    def length_multiple(self) -> int:
        """The chunk length must be a multiple of this."""
        return 2 ** (len(self.down_dims) - 1)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["down_dims"] = list(self.down_dims)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> UNetConfig:
        return cls(**{**d, "down_dims": tuple(d["down_dims"])})


#: Diffusion Policy's low-dim U-Net sizes (the reference the benchmark measures beside ours).
REFERENCE_UNET = {"down_dims": (256, 512, 1024), "kernel_size": 5, "n_groups": 8, "time_embed_dim": 256}


@dataclass(frozen=True)
class TransformerConfig:
    """Sizes of :class:`policy.flow.transformer.ConditionalTransformer1D` (the alternative backbone, issue #7).

    Attributes:
        action_dim: size of an action token (38 for the policy's action vector).
        cond_dim: length of the global condition vector.
        d_model: token width.
        n_layers: pre-norm transformer blocks.
        n_heads: attention heads (divide ``d_model``).
        ff_mult: hidden width of the blocks' MLP = ``ff_mult * d_model``.
        dropout: in attention and MLP (training only).
        max_len: length of the learned positional embedding (the longest chunk).
        time_scale: ``t`` in [0, 1] is multiplied by this before the sinusoidal embedding.
    """

    action_dim: int = 38
    cond_dim: int = 0
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    ff_mult: int = 4
    dropout: float = 0.0
    max_len: int = 64
    time_scale: float = 1000.0

    def __post_init__(self) -> None:
        if self.action_dim < 1 or self.cond_dim < 0:
            raise ValueError(f"action_dim must be >= 1 and cond_dim >= 0 (got {self.action_dim}, {self.cond_dim})")
        if self.d_model < 4 or self.d_model % 2 or self.n_heads < 1 or self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be even, >= 4 and a multiple of n_heads={self.n_heads}")
        if self.n_layers < 1 or self.ff_mult < 1 or self.max_len < 1:
            raise ValueError(f"n_layers, ff_mult and max_len must be >= 1 (got {self.n_layers}, {self.ff_mult}, {self.max_len})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1) (got {self.dropout})")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TransformerConfig:
        return cls(**d)


#: Backbones of the velocity network (``PolicyConfig.backbone``).
BACKBONES = ("unet", "transformer")
