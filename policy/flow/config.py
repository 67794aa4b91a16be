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
