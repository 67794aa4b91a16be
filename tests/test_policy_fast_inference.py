"""The real-time sampler (issue #7): same chunks as the eager path, deterministic, built at load, eager fallback.

No timing thresholds here: `teleop-rt measure policy` reports the speed.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.flow.config import TransformerConfig, UNetConfig
from policy.flow.data import ACTION_DIM, OBS_DIM
from policy.flow.errors import InvalidObservationError, UnknownMoodError
from policy.flow.inference import AsyncChunker, ChunkPolicy
from policy.flow.matching import FAST_PATH_TOLERANCE, FastPathError, FastSampler, FlowPolicy, PolicyConfig, euler_sample
from policy.flow.model import ConditionalUnet1D
from policy.flow.synthetic_demo import generate
from policy.flow.train import TrainConfig, load_policy, train
from policy.flow.transformer import ConditionalTransformer1D
from teleop_rt.measure.policy_stage import measure_policy, time_chunk_paths

BUNDLED = Path(__file__).resolve().parents[1] / "policy" / "checkpoints" / "expression_small.pt"
STATE = np.tile(np.r_[0, 0, 0, 1, 0.45, 0.25, 1.0, 0, 0, 0, 1, 0.45, -0.25, 1.0, 0, 0, 0, 1, np.zeros(14)], (3, 1))
TARGET = np.tile([0.7, 0.1, 0.77, 0, 0, 0, 1.0], (3, 1))
TINY_UNET = UNetConfig(down_dims=(16, 32), kernel_size=3, n_groups=8, time_embed_dim=16)
TINY_TF = TransformerConfig(d_model=32, n_layers=2, n_heads=2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # every test here on one torch thread (the project's CPU setting)


def _policy(backbone: str, horizon: int, net: UNetConfig | TransformerConfig | None = None, history: int = 2) -> FlowPolicy:
    """A policy whose every weight and statistic is non-trivial (adaLN-Zero / zero output layers would hide errors)."""
    if backbone == "transformer":
        pc = PolicyConfig(history=history, horizon=horizon, backbone="transformer", transformer=net)  # type: ignore[arg-type]
    else:
        pc = PolicyConfig(history=history, horizon=horizon, unet=net)  # type: ignore[arg-type]
    policy = FlowPolicy(pc).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in policy.parameters():
            fan_in = p.shape[1] * (p.shape[2] if p.dim() > 2 else 1) if p.dim() > 1 else 16
            p.copy_(torch.randn(p.shape, generator=g) / fan_in**0.5)
        policy.obs_norm.mean.copy_(torch.randn(OBS_DIM, generator=g))
        policy.action_norm.std.copy_(torch.rand(ACTION_DIM, generator=g) + 0.5)
    return policy


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


@pytest.mark.parametrize("backbone, net", [("unet", None), ("unet", TINY_UNET), ("transformer", None), ("transformer", TINY_TF)])
@pytest.mark.parametrize("horizon", [16, 32])
def test_fast_path_equals_eager(backbone, net, horizon):
    policy = _policy(backbone, horizon, net)
    mood, obs = torch.tensor([4]), torch.randn(1, 2, OBS_DIM)
    for steps in (1, 10):
        fast = policy.compile_for_inference(steps, warmup=1)
        assert fast.max_error < FAST_PATH_TOLERANCE and fast.build_seconds > 0
        a = fast.sample(mood, obs, torch.Generator().manual_seed(3))
        b = policy.sample(mood, obs, steps, torch.Generator().manual_seed(3))  # the eager path, same noise
        assert a.shape == b.shape == (1, horizon, ACTION_DIM)
        assert b.abs().max() > 0.5 and _rel(a, b) < 1e-5


@pytest.mark.parametrize("backbone", ["unet", "transformer"])
def test_fast_path_deterministic_under_seed(backbone):
    policy = _policy(backbone, 16)
    fast = FastSampler(policy, 10, warmup=1)
    mood, obs = torch.tensor([3]), torch.randn(1, 2, OBS_DIM)
    with torch.inference_mode():
        a = fast.sample(mood, obs, torch.Generator().manual_seed(7))
        b = fast.sample(mood, obs, torch.Generator().manual_seed(7))  # buffers reused across calls: nothing leaks between chunks
        c = fast.sample(mood, obs, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    with pytest.raises(ValueError, match="one condition"):
        fast.normalised(torch.zeros(2, policy.config.cond_dim))


def test_euler_loops_match_the_plain_per_step_forward():
    """The loops against net.forward (no precomputed FiLM), not only against euler_sample."""
    for net in (
        ConditionalUnet1D(UNetConfig(cond_dim=12)),
        ConditionalTransformer1D(TransformerConfig(cond_dim=12, d_model=32, n_heads=4)),
    ):
        policy_net = net.eval()
        with torch.no_grad():
            for p in policy_net.parameters():
                p.add_(torch.randn_like(p) * 0.05)
            x0, cond = torch.randn(1, 32, ACTION_DIM), torch.randn(1, 12)
            x = x0.clone()
            for k in range(5):
                x = x + 0.2 * policy_net(x, torch.tensor(k * 0.2), cond)
            assert _rel(policy_net.euler_loop(32, 5)(x0, cond), x) < 1e-5


def test_euler_loop_refuses_bad_sizes():
    with pytest.raises(ValueError, match="multiple of"):
        ConditionalUnet1D(UNetConfig(cond_dim=3)).euler_loop(18, 10)
    with pytest.raises(ValueError, match="max_len"):
        ConditionalTransformer1D(TransformerConfig(cond_dim=3, d_model=16, n_heads=2, max_len=16)).euler_loop(32, 10)
    with pytest.raises(ValueError, match="steps"):
        ConditionalUnet1D(UNetConfig(cond_dim=3)).euler_loop(16, 0)


def test_chunk_policy_uses_the_fast_path_and_keeps_the_bundled_chunk():
    fast, eager = ChunkPolicy.load(BUNDLED), ChunkPolicy.load(BUNDLED, fast=False)
    assert fast.path == "fast" and eager.path == "eager" and fast.fast_error is None and fast.fast_build_seconds > 0
    a = fast.predict("happy", STATE, TARGET, seed=1).actions
    b = eager.predict("happy", STATE, TARGET, seed=1).actions
    assert np.allclose(a, b, atol=1e-5, rtol=0)
    assert np.allclose(
        a[0, :5], [0.8288936, 0.26403689, -0.4387573, -0.08200759, 0.97289598], atol=1e-3
    )  # recorded with the eager path (issue #17's file)
    assert abs(a.sum() - 118.36337) < 1e-2
    # building the fast path leaves the policy (its state_dict: the checkpoint format) untouched
    reference = load_policy(BUNDLED).state_dict()
    state = fast.policy.state_dict()
    assert list(state) == list(reference) and all(torch.equal(state[k], reference[k]) for k in state)
    # bad input is still refused before the network runs
    with pytest.raises(UnknownMoodError, match="calm, angry, sad"):
        fast.predict("joyful", STATE, TARGET)
    bad = STATE.copy()
    bad[1, 5] = np.nan
    with pytest.raises(InvalidObservationError, match="NaN"):
        fast.predict("calm", bad, TARGET)


def test_async_chunker_on_the_fast_path_matches_eager():
    fast, eager = ChunkPolicy.load(BUNDLED), ChunkPolicy.load(BUNDLED, fast=False)
    runs = []
    for policy in (fast, eager):
        ch = AsyncChunker(policy, "curious", seed=0, threaded=False)
        runs.append(np.array([ch.next(STATE, TARGET).head_orientation for _ in range(20)]))
        ch.close()
    assert np.allclose(runs[0], runs[1], atol=1e-5)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("synth") / "ds"
    generate(root, episodes_per_mood=1, seconds=8.0, seed=3)
    out = {}
    for backbone, net in (("unet", TINY_UNET), ("transformer", TINY_TF)):
        pc = PolicyConfig(
            history=2,
            horizon=16,
            backbone=backbone,
            unet=net if backbone == "unet" else None,
            transformer=net if backbone == "transformer" else None,
        )  # type: ignore[arg-type]
        cfg = TrainConfig(
            str(root),
            str(tmp_path_factory.mktemp(backbone)),
            policy=pc,
            epochs=2,
            batch_size=64,
            lr=2e-3,
            warmup_steps=2,
            val_every=100,
            checkpoint_every=100,
        )
        out[backbone] = train(cfg).checkpoint
    return out


@pytest.mark.parametrize("backbone", ["unet", "transformer"])
def test_checkpoint_round_trip_on_the_fast_path(trained, backbone):
    loaded = ChunkPolicy.load(trained[backbone])
    assert loaded.path == "fast" and loaded.config.backbone == backbone
    a = loaded.predict("sad", STATE, TARGET, seed=4).actions
    b = ChunkPolicy(load_policy(trained[backbone]), fast=False).predict("sad", STATE, TARGET, seed=4).actions
    assert a.shape == (16, ACTION_DIM) and np.all(np.isfinite(a)) and np.allclose(a, b, atol=1e-5)


def test_fallback_when_the_fast_path_cannot_be_built(monkeypatch, caplog):
    def broken(self, horizon, steps, **kw):  # kw: method, prediction (issue #17)
        raise RuntimeError("no TorchScript here")

    monkeypatch.setattr(ConditionalUnet1D, "euler_loop", broken)
    monkeypatch.setattr(ConditionalTransformer1D, "euler_loop", broken)  # the bundled policy is a transformer
    with caplog.at_level(logging.WARNING, logger="policy.flow.inference"):
        policy = ChunkPolicy.load(BUNDLED)
        a = policy.predict("happy", STATE, TARGET, seed=1).actions
        policy.predict("happy", STATE, TARGET, seed=2)
    assert policy.path == "eager" and "no TorchScript here" in (policy.fast_error or "")
    assert len([r for r in caplog.records if "real-time sampler unavailable" in r.message]) == 1  # logged once, not per chunk
    b = ChunkPolicy.load(BUNDLED, fast=False).predict("happy", STATE, TARGET, seed=1).actions
    assert np.array_equal(a, b)
    with pytest.raises(FastPathError, match="no TorchScript here"):
        load_policy(BUNDLED).compile_for_inference()


def test_fallback_when_the_fast_path_fails_at_run_time(caplog):
    policy = ChunkPolicy.load(BUNDLED)
    assert policy.fast_sampler is not None

    def failing(*args):
        raise RuntimeError("graph broke")

    policy.fast_sampler._graph = failing  # type: ignore[assignment]
    with caplog.at_level(logging.WARNING, logger="policy.flow.inference"):
        a = policy.predict("happy", STATE, TARGET, seed=1).actions  # the chunk is redone eagerly, not lost
        policy.predict("happy", STATE, TARGET, seed=1)
    assert policy.path == "eager" and len([r for r in caplog.records if "graph broke" in r.message]) == 1
    assert np.array_equal(a, ChunkPolicy.load(BUNDLED, fast=False).predict("happy", STATE, TARGET, seed=1).actions)


def test_self_check_refuses_a_wrong_fast_path(monkeypatch):
    real = ConditionalUnet1D.euler_loop

    class Wrong(torch.nn.Module):
        def __init__(self, loop):
            super().__init__()
            self.loop = loop

        def forward(self, x0, cond):
            return self.loop(x0, cond) * 1.01

    monkeypatch.setattr(ConditionalUnet1D, "euler_loop", lambda self, h, s, **kw: Wrong(real(self, h, s, **kw)))
    with pytest.raises(FastPathError, match="differs from eager"):
        FastSampler(_policy("unet", 16, TINY_UNET), 10)
    policy = ChunkPolicy(_policy("unet", 16, TINY_UNET))
    assert policy.path == "eager" and "differs" in (policy.fast_error or "")


def test_euler_sample_unchanged_by_the_fast_path():
    policy = _policy("unet", 16, TINY_UNET)
    cond = policy.condition(torch.tensor([1]), torch.randn(1, 2, OBS_DIM))
    x0 = torch.randn(1, 16, ACTION_DIM)
    before = euler_sample(policy.net, cond, 16, 10, x0=x0)
    policy.compile_for_inference(10, warmup=1)
    assert torch.equal(euler_sample(policy.net, cond, 16, 10, x0=x0), before) and not policy.training


def test_measure_reports_fast_beside_eager():
    times = time_chunk_paths(TINY_UNET, 16, 2, repeats=2)
    assert times.fast is not None and len(times.fast) == len(times.eager) == 2 and times.runtime is times.fast
    report = measure_policy(repeats=1, reference_repeats=1, unet=TINY_UNET, transformer=TINY_TF).as_dict()
    for horizon in (16, 32):
        for steps in (1, 2, 5, 10):
            name = f"chunk_tp{horizon}_steps{steps}"
            assert name in report["figures"] and f"eager_{name}" in report["baselines"] and f"{name}/eager_{name}" in report["ratios"]
    assert "transformer_chunk_tp32_steps10" in report["figures"] and "transformer_eager_chunk_tp32_steps10" in report["baselines"]
    assert "reference_chunk_tp32_steps10" in report["baselines"] and "chunk_tp32_steps10/reference_chunk_tp32_steps10" in report["ratios"]
    assert set(report["budgets"]) == {"chunk_tp32_steps10.median", "chunk_tp32_steps10.p99"}
