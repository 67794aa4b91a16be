"""Conditional flow matching (linear path) and Euler sampling; the policy module with its normalisation.

Training (paper, "Flow Matching Model"): for a demonstrated chunk ``x1``
(normalised), ``x0 ~ N(0, I)``, ``t ~ U[0, 1]``,
``x_t = t x1 + (1 - t) x0``; the network regresses the velocity
``x1 - x0`` (mean squared error). Sampling integrates ``dx/dt = v(x, t | o)``
from ``t = 0`` (noise) to ``t = 1`` with ``steps`` Euler steps of
``1/steps``; deterministic for a given ``torch.Generator`` seed.

Normalisation: every action dimension and every observation dimension is
standardised with the training set's per-dimension mean and std (std floored
at :data:`STD_FLOOR` so near-constant dimensions, e.g. 6D components of a
barely turning hand, are not blown up). The statistics are buffers of
:class:`FlowPolicy`, so they travel in its ``state_dict`` (the checkpoint).

Real-time sampling (issue #7): :meth:`FlowPolicy.compile_for_inference` builds a
:class:`FastSampler`, the batch-1 Euler loop of one (horizon, steps) as a single
traced TorchScript graph (the backbone's ``euler_loop``), checked against the
eager path at build; same noise, same result within float rounding.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor, nn

from policy.flow import integrators
from policy.flow.basis import DctChunkBasis
from policy.flow.config import BACKBONES, TransformerConfig
from policy.flow.model import ConditionalUnet1D, UNetConfig

if TYPE_CHECKING:
    from policy.flow.transformer import ConditionalTransformer1D

#: Smallest std used for standardising (units of the dimension: m, 6D component, eye parameter).
STD_FLOOR = 1e-2
N_MOODS = 7
#: Representations of the chunk the flow runs on (``PolicyConfig.chunk_basis``).
CHUNK_BASES = ("time", "dct")


@dataclass(frozen=True)
class PolicyConfig:
    """What a policy is: history length, chunk length, sampling steps, network sizes.

    Attributes:
        history: observation frames in the condition (the paper tries 1, 2, 4, 16).
        horizon: Tp, action steps predicted per chunk (paper: 16 or 32).
        n_action_steps: Ta, steps of a chunk executed before re-planning.
        steps: network evaluations per chunk at inference (Euler: steps).
        sampler: the integrator at inference (:data:`policy.flow.integrators.METHODS`; default ``"euler"``).
        prediction: what the network outputs, ``"velocity"`` (the paper's, default) or ``"sample"`` (the clean chunk;
            issue #17: no noise residue passes through the last step). Fixed at training.
        obs_dim / action_dim: per-frame sizes (policy.flow.data's layouts).
        unet: U-Net sizes (``action_dim`` / ``cond_dim`` are derived and filled here).
        backbone: the velocity network, ``"unet"`` (:class:`ConditionalUnet1D`, default) or
            ``"transformer"`` (:class:`policy.flow.transformer.ConditionalTransformer1D`).
        transformer: transformer sizes (``action_dim`` / ``cond_dim`` derived and filled; only with that backbone).
        chunk_basis: what the flow runs on, ``"time"`` (the standardised chunk step by step; default) or ``"dct"``
            (its standardised temporal DCT coefficients, :mod:`policy.flow.basis`; issue #17). Fixed at training.
        dct_power: with ``"dct"``, each coefficient is divided by ``std ** dct_power`` (1: standardised; (0, 1): partial).

    ``as_dict`` of a U-Net config has no ``backbone`` / ``transformer`` keys (the same dict as before the
    transformer existed, so older checkpoints resume); ``from_dict`` without ``backbone`` means the U-Net.
    """

    history: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    steps: int = 10
    obs_dim: int = 33
    action_dim: int = 38
    unet: UNetConfig | None = field(default=None)
    backbone: str = "unet"
    transformer: TransformerConfig | None = field(default=None)
    sampler: str = "euler"
    prediction: str = "velocity"
    chunk_basis: str = "time"
    dct_power: float = 1.0

    def __post_init__(self) -> None:
        integrators.check(self.sampler, self.steps)
        if self.chunk_basis not in CHUNK_BASES:
            raise ValueError(f"chunk_basis must be one of {', '.join(CHUNK_BASES)} (got {self.chunk_basis!r})")
        if not 0.0 < self.dct_power <= 1.0 or (self.dct_power != 1.0 and self.chunk_basis != "dct"):
            raise ValueError(f"dct_power must be in (0, 1], and other than 1 only with chunk_basis='dct' (got {self.dct_power})")
        if self.prediction not in integrators.PREDICTIONS:
            raise ValueError(f"prediction must be one of {', '.join(integrators.PREDICTIONS)} (got {self.prediction!r})")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {', '.join(BACKBONES)} (got {self.backbone!r})")
        if self.history < 1 or self.horizon < 1 or self.steps < 1:
            raise ValueError(f"history, horizon and steps must be >= 1 (got {self.history}, {self.horizon}, {self.steps})")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(f"n_action_steps must be in [1, horizon={self.horizon}] (got {self.n_action_steps})")
        base = self.unet.as_dict() if self.unet is not None else {}
        base.update(action_dim=self.action_dim, cond_dim=self.cond_dim)
        unet = UNetConfig.from_dict(base) if "down_dims" in base else UNetConfig(**base)
        object.__setattr__(self, "unet", unet)
        if self.backbone == "transformer":
            tbase = self.transformer.as_dict() if self.transformer is not None else {}
            tbase.update(action_dim=self.action_dim, cond_dim=self.cond_dim)
            tf = TransformerConfig.from_dict(tbase)
            object.__setattr__(self, "transformer", tf)
            if self.horizon > tf.max_len:
                raise ValueError(f"horizon {self.horizon} exceeds the transformer's max_len {tf.max_len}")
            return
        object.__setattr__(self, "transformer", None)
        if self.horizon % unet.length_multiple:
            raise ValueError(f"horizon {self.horizon} must be a multiple of {unet.length_multiple} for down_dims {unet.down_dims}")

    @property
    def cond_dim(self) -> int:
        return N_MOODS + self.history * self.obs_dim

    def as_dict(self) -> dict[str, Any]:
        if self.unet is None:
            raise ValueError("a policy config without its U-Net sizes")
        d: dict[str, Any] = {
            "history": self.history,
            "horizon": self.horizon,
            "n_action_steps": self.n_action_steps,
            "steps": self.steps,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
        }
        if self.backbone == "transformer":
            if self.transformer is None:
                raise ValueError("a transformer policy config without its transformer sizes")
            d.update(backbone="transformer", transformer=self.transformer.as_dict())
        else:
            d["unet"] = self.unet.as_dict()
        # Only when not the default: the dict of an issue #7 config is unchanged (older checkpoints load and resume).
        if self.sampler != "euler":
            d["sampler"] = self.sampler
        if self.prediction != "velocity":
            d["prediction"] = self.prediction
        if self.chunk_basis != "time":
            d["chunk_basis"] = self.chunk_basis
        if self.dct_power != 1.0:
            d["dct_power"] = self.dct_power
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        d = dict(d)
        if d.get("unet") is not None:
            d["unet"] = UNetConfig.from_dict(d["unet"])
        if d.get("transformer") is not None:
            d["transformer"] = TransformerConfig.from_dict(d["transformer"])
        return cls(**d)

    def make_net(self) -> nn.Module:
        """A freshly initialised velocity network of this config's backbone."""
        if self.backbone == "transformer":
            from policy.flow.transformer import ConditionalTransformer1D

            if self.transformer is None:
                raise ValueError("a transformer policy config without its transformer sizes")
            return ConditionalTransformer1D(self.transformer)
        if self.unet is None:
            raise ValueError("a policy config without its U-Net sizes")
        return ConditionalUnet1D(self.unet)


class Normalizer(nn.Module):
    """Per-dimension standardisation; mean and std are buffers (saved with the model)."""

    mean: Tensor  # buffers
    std: Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, data: Tensor) -> None:
        """Set the statistics from samples (N, dim)."""
        x = data.reshape(-1, self.mean.shape[0]).double()
        self.mean.copy_(x.mean(0).float())
        self.std.copy_(x.std(0, unbiased=False).clamp_min(STD_FLOOR).float())

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean


#: Either backbone (``ConditionalUnet1D`` or ``ConditionalTransformer1D``): ``net(x, t, cond, film=None)``, ``net.film(t, cond)``, ``net.config.action_dim``.
VelocityNet = nn.Module


def _backbone(net: VelocityNet) -> ConditionalUnet1D | ConditionalTransformer1D:
    """``net`` typed as a backbone: typed as plain ``nn.Module``, its ``config`` and ``film`` read as ``Tensor | Module``."""
    return cast("ConditionalUnet1D | ConditionalTransformer1D", net)


def flow_matching_loss(
    net: VelocityNet, x1: Tensor, cond: Tensor, generator: torch.Generator | None = None, prediction: str = "velocity"
) -> Tensor:
    """Mean squared error of ``net(x_t, t | cond)`` against ``x1 - x0`` (``prediction="velocity"``) or ``x1`` (``"sample"``); x1 normalised."""
    x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype, device=x1.device)
    t = torch.rand(x1.shape[0], generator=generator, dtype=x1.dtype, device=x1.device)
    tb = t[:, None, None]
    xt = tb * x1 + (1.0 - tb) * x0
    out = net(xt, t, cond)
    target = x1 - x0 if prediction == "velocity" else x1
    return torch.mean((out - target) ** 2)


@torch.no_grad()
def euler_sample(
    net: VelocityNet,
    cond: Tensor,
    horizon: int,
    steps: int = 10,
    generator: torch.Generator | None = None,
    x0: Tensor | None = None,
) -> Tensor:
    """:func:`sample_chunk` with the Euler method (``steps`` evaluations)."""
    return sample_chunk(net, cond, horizon, steps, generator, x0, method="euler")


@torch.no_grad()
def sample_chunk(
    net: VelocityNet,
    cond: Tensor,
    horizon: int,
    nfe: int = 10,
    generator: torch.Generator | None = None,
    x0: Tensor | None = None,
    *,
    method: str = "euler",
    prediction: str = "velocity",
) -> Tensor:
    """Integrate from noise (t=0) to an action chunk (t=1): (B, horizon, action_dim), normalised.

    ``method`` / ``nfe``: :mod:`policy.flow.integrators` (network evaluations, not steps); ``prediction``: what the
    network outputs (:data:`policy.flow.integrators.PREDICTIONS`). The FiLM parameters (the
    transformer: its adaLN modulation) of all evaluations are computed in one batch before the loop.
    """
    times_list = integrators.eval_times(method, nfe)
    b = cond.shape[0]
    a = _backbone(net).config.action_dim
    x = torch.randn((b, horizon, a), generator=generator, dtype=cond.dtype, device=cond.device) if x0 is None else x0.clone()
    times = torch.tensor(times_list, dtype=cond.dtype, device=cond.device)  # (K,)
    t_all = times.repeat_interleave(b)  # (K*B,) evaluation-major
    films = _backbone(net).film(t_all, cond.repeat(nfe, 1))

    def velocity(xk: Tensor, k: int) -> Tensor:
        out: Tensor = net(xk, times[k], cond, film=[f[k * b : (k + 1) * b] for f in films])
        return integrators.to_velocity(out, xk, times_list[k], prediction)

    return integrators.integrate(x, velocity, method, nfe)


class FlowPolicy(nn.Module):
    """Network + normalisers: maps (mood index, raw history) to a raw action chunk."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.net = config.make_net()
        self.obs_norm = Normalizer(config.obs_dim)
        self.action_norm = Normalizer(config.action_dim)
        # Only with chunk_basis="dct": a "time" policy's state_dict is the one before the option existed.
        self.chunk_basis = DctChunkBasis(config.horizon, config.action_dim, config.dct_power) if config.chunk_basis == "dct" else None

    def fit_normalisers(self, obs: Tensor, actions: Tensor, chunks: Tensor) -> None:
        """Training statistics: frames ``obs`` (N, obs_dim), ``actions`` (N, action_dim), raw chunks (M, Tp, action_dim) (the basis's)."""
        self.obs_norm.fit(obs)
        self.action_norm.fit(actions)
        if self.chunk_basis is not None:
            self.chunk_basis.fit(self.action_norm(chunks))

    def encode(self, actions: Tensor) -> Tensor:
        """Raw chunks (B, Tp, action_dim) -> the space the flow runs in (standardised; DCT coefficients with ``"dct"``)."""
        x = self.action_norm(actions)
        return x if self.chunk_basis is None else self.chunk_basis(x)

    def decode(self, x: Tensor) -> Tensor:
        """The flow's space -> raw chunks (B, Tp, action_dim); inverse of :meth:`encode`."""
        if self.chunk_basis is not None:
            x = self.chunk_basis.inverse(x)
        return self.action_norm.inverse(x)

    def condition(self, mood: Tensor, obs: Tensor) -> Tensor:
        """(B, cond_dim): one-hot mood (B,) int, normalised history obs (B, history, obs_dim) flattened."""
        onehot = nn.functional.one_hot(mood.long(), N_MOODS).to(obs.dtype)
        return torch.cat([onehot, self.obs_norm(obs).flatten(1)], dim=1)

    def loss(self, mood: Tensor, obs: Tensor, actions: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Flow-matching loss of a batch (raw obs (B, H, obs_dim), raw actions (B, Tp, action_dim))."""
        return flow_matching_loss(self.net, self.encode(actions), self.condition(mood, obs), generator, self.config.prediction)

    @torch.no_grad()
    def sample(
        self, mood: Tensor, obs: Tensor, steps: int | None = None, generator: torch.Generator | None = None, method: str | None = None
    ) -> Tensor:
        """Raw action chunks (B, Tp, action_dim); ``steps`` network evaluations of ``method`` (default: the config's)."""
        c = self.config
        x = sample_chunk(
            self.net, self.condition(mood, obs), c.horizon, steps or c.steps, generator, method=method or c.sampler, prediction=c.prediction
        )
        return self.decode(x)

    def compile_for_inference(self, steps: int | None = None, warmup: int = 3, method: str | None = None) -> FastSampler:
        """The batch-1 real-time sampler of this policy (a weight snapshot): see :class:`FastSampler`.

        Raises:
            FastPathError: it cannot be built here, or its result differs from the eager path.
        """
        return FastSampler(self, steps or self.config.steps, warmup=warmup, method=method)


class FastPathError(RuntimeError):
    """The real-time sampler could not be built (no TorchScript, a backbone without ``euler_loop``) or failed its self-check."""


#: Largest accepted ``max |fast - eager| / max |eager|`` of the build-time self-check (observed: 1e-7 .. 7e-7).
FAST_PATH_TOLERANCE = 1e-4


class FastSampler:
    """:meth:`FlowPolicy.sample` for batch 1, one horizon and one number of Euler steps, as one traced TorchScript graph.

    Why: at batch 1 the eager sampler is dominated by per-operator cost (Python module calls, dispatch, ``thnn`` convolution
    set-up), not FLOPs. The backbone's ``euler_loop(horizon, steps)`` (:class:`policy.flow.model.UNetEulerLoop`,
    :class:`policy.flow.transformer.TransformerEulerLoop`) is the same computation with fewer, cheaper operators; it is
    traced with ``torch.jit.trace`` (the Euler steps unrolled, FiLM / adaLN of all steps in the graph), so no Python runs
    per operator. The condition (one-hot + normalised history) and the noise are made as in eager, from the same
    generator, so a seed gives the same chunk as :meth:`FlowPolicy.sample` within float rounding.

    Build (at load, not on the control path): trace (~0.2-1 s), a self-check against the eager path on two random inputs
    (:data:`FAST_PATH_TOLERANCE`), ``warmup`` calls (TorchScript's profiling executor optimises the graph on its first runs).
    :attr:`build_seconds` is what it took. Thread-safe for concurrent calls (no state between calls), but callers
    (``ChunkPolicy``) serialise anyway. TorchScript is deprecated in recent torch (its warning is silenced here); where
    it is gone, building raises :class:`FastPathError` and callers fall back to eager sampling.
    """

    def __init__(self, policy: FlowPolicy, steps: int, *, warmup: int = 3, method: str | None = None) -> None:
        self.method = method or policy.config.sampler
        integrators.check(self.method, steps)
        t0 = time.perf_counter()
        self.policy, self.steps, self.horizon = policy, steps, policy.config.horizon
        net = policy.net
        build = getattr(net, "euler_loop", None)
        if build is None:
            raise FastPathError(f"{type(net).__name__} has no euler_loop(horizon, steps)")
        was_training = policy.training
        policy.eval()
        try:
            with torch.no_grad():
                loop = build(self.horizon, steps, method=self.method, prediction=policy.config.prediction).eval()
                x0 = torch.zeros(1, self.horizon, _backbone(net).config.action_dim)
                cond = torch.zeros(1, policy.config.cond_dim)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # TracerWarning (shape checks in film()), torch.jit deprecation
                    self._graph = torch.jit.trace(loop, (x0, cond), check_trace=False)
            self.max_error = self._self_check()
            with torch.inference_mode():
                for _ in range(warmup):
                    self._graph(x0, cond)
        except FastPathError:
            raise
        except Exception as exc:  # anything the tracer / TorchScript raises: the caller falls back to eager
            raise FastPathError(f"tracing the {type(net).__name__} Euler loop failed: {type(exc).__name__}: {exc}") from exc
        finally:
            policy.train(was_training)
        self.build_seconds = time.perf_counter() - t0

    def _self_check(self) -> float:
        g = torch.Generator().manual_seed(12345)
        worst = 0.0
        a, d = _backbone(self.policy.net).config.action_dim, self.policy.config.cond_dim
        with torch.no_grad():
            for _ in range(2):
                x0, cond = torch.randn(1, self.horizon, a, generator=g), torch.randn(1, d, generator=g)
                ref = sample_chunk(
                    self.policy.net, cond, self.horizon, self.steps, x0=x0, method=self.method, prediction=self.policy.config.prediction
                )
                out = self._graph(x0, cond)
                err = float((out - ref).abs().max() / ref.abs().max().clamp_min(1e-12))
                if not err <= FAST_PATH_TOLERANCE:  # also NaN
                    raise FastPathError(f"fast path differs from eager: relative error {err:.3g} > {FAST_PATH_TOLERANCE}")
                worst = max(worst, err)
        return worst

    @torch.no_grad()
    def normalised(self, cond: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(1, horizon, action_dim) normalised chunk for a condition (1, cond_dim): :func:`euler_sample` at batch 1."""
        if cond.shape != (1, self.policy.config.cond_dim):
            raise ValueError(f"the fast sampler takes one condition of {self.policy.config.cond_dim} (got {tuple(cond.shape)})")
        x0 = torch.randn(
            (1, self.horizon, _backbone(self.policy.net).config.action_dim), generator=generator, dtype=cond.dtype, device=cond.device
        )
        return self._graph(x0, cond)

    @torch.no_grad()
    def sample(self, mood: Tensor, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Raw action chunk (1, Tp, action_dim): :meth:`FlowPolicy.sample` of this sampler's ``steps`` for one mood (1,) and history (1, H, obs_dim)."""
        return self.policy.decode(self.normalised(self.policy.condition(mood, obs), generator))
