"""The transformer backbone (issue #7): same interface as the U-Net, config switch, training, checkpoints, backward compatibility."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policy.flow.data import ACTION_DIM, OBS_DIM
from policy.flow.inference import ChunkPolicy
from policy.flow.matching import FlowPolicy, PolicyConfig
from policy.flow.model import ConditionalUnet1D
from policy.flow.synthetic_demo import generate
from policy.flow.train import TrainConfig, load_policy, read_checkpoint, train
from policy.flow.transformer import ConditionalTransformer1D, TransformerConfig

TINY = TransformerConfig(d_model=32, n_layers=2, n_heads=2)
BUNDLED = Path(__file__).resolve().parents[1] / "policy" / "checkpoints" / "expression_small.pt"
STATE = np.tile(np.r_[0, 0, 0, 1, 0.45, 0.25, 1.0, 0, 0, 0, 1, 0.45, -0.25, 1.0, 0, 0, 0, 1, np.zeros(14)], (3, 1))
TARGET = np.tile([0.7, 0.1, 0.77, 0, 0, 0, 1.0], (3, 1))


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # every test here on one torch thread (the project's CPU setting)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("synth") / "ds"
    generate(root, episodes_per_mood=1, seconds=12.0, seed=3)
    out = tmp_path_factory.mktemp("train")
    pc = PolicyConfig(history=2, horizon=16, backbone="transformer", transformer=TINY)
    cfg = TrainConfig(str(root), str(out), policy=pc, epochs=12, batch_size=64, lr=2e-3, warmup_steps=5, val_every=4, checkpoint_every=100)
    return cfg, train(cfg)


def _randomise(net: torch.nn.Module) -> None:
    """adaLN-Zero starts at zero output; give every weight a value so the checks see a non-trivial network."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.05)


@pytest.mark.parametrize("horizon", [16, 32])
@pytest.mark.parametrize("history", [1, 2, 4, 16])
def test_output_shape(horizon, history):
    pc = PolicyConfig(history=history, horizon=horizon, backbone="transformer", transformer=TINY)
    policy = FlowPolicy(pc)
    assert isinstance(policy.net, ConditionalTransformer1D) and policy.net.config.cond_dim == 7 + history * OBS_DIM
    v = policy.net(torch.randn(3, horizon, ACTION_DIM), torch.rand(3), torch.randn(3, pc.cond_dim))
    assert v.shape == (3, horizon, ACTION_DIM)
    assert policy.net(torch.randn(1, horizon, ACTION_DIM), torch.tensor(0.5), torch.randn(1, pc.cond_dim)).shape == (1, horizon, ACTION_DIM)
    chunk = policy.sample(torch.tensor([0, 6]), torch.randn(2, history, OBS_DIM), steps=2)
    assert chunk.shape == (2, horizon, ACTION_DIM)


def test_config_switch_and_limits():
    pc = PolicyConfig(backbone="transformer")
    assert pc.transformer == TransformerConfig(cond_dim=pc.cond_dim) and pc.transformer.d_model == 128
    assert PolicyConfig.from_dict(pc.as_dict()) == pc and pc.as_dict()["backbone"] == "transformer"
    assert PolicyConfig(backbone="transformer", horizon=18).horizon == 18  # no U-Net length multiple
    assert isinstance(FlowPolicy(PolicyConfig()).net, ConditionalUnet1D) and "backbone" not in PolicyConfig().as_dict()
    with pytest.raises(ValueError, match="backbone"):
        PolicyConfig(backbone="lstm")
    with pytest.raises(ValueError, match="max_len"):
        PolicyConfig(backbone="transformer", horizon=80)
    with pytest.raises(ValueError, match="n_heads"):
        TransformerConfig(d_model=30, n_heads=4)
    net = ConditionalTransformer1D(TransformerConfig(cond_dim=5, d_model=16, n_heads=2, max_len=16))
    with pytest.raises(ValueError, match="max_len"):
        net(torch.randn(1, 32, 38), torch.tensor(0.5), torch.randn(1, 5))


def test_precomputed_film_matches_plain_forward():
    net = ConditionalTransformer1D(TransformerConfig(cond_dim=5, d_model=32, n_layers=2, n_heads=4)).eval()
    _randomise(net)
    x, t, c = torch.randn(2, 16, 38), torch.rand(2), torch.randn(2, 5)
    with torch.no_grad():
        v = net(x, t, c)
        assert v.abs().mean() > 1e-3
        assert torch.allclose(v, net(x, None, None, film=net.film(t, c)), atol=1e-6)  # type: ignore[arg-type]


def test_sampling_deterministic_under_seed():
    policy = FlowPolicy(PolicyConfig(history=2, horizon=16, backbone="transformer", transformer=TINY)).eval()
    _randomise(policy.net)
    mood, obs = torch.tensor([3]), torch.randn(1, 2, OBS_DIM)
    a = policy.sample(mood, obs, 10, torch.Generator().manual_seed(7))
    b = policy.sample(mood, obs, 10, torch.Generator().manual_seed(7))
    c = policy.sample(mood, obs, 10, torch.Generator().manual_seed(8))
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_training_drives_loss_down(trained):
    _, r = trained
    assert len(r.train_losses) == 12
    assert r.train_losses[-1] < 0.85 * r.train_losses[0]
    assert r.val_losses and all(np.isfinite(v) for _, v in r.val_losses)


def test_checkpoint_roundtrip(trained, tmp_path):
    cfg, r = trained
    ck = read_checkpoint(r.checkpoint)
    assert ck["policy_config"]["backbone"] == "transformer" and ck["policy_config"]["transformer"]["d_model"] == 32
    loaded = load_policy(r.checkpoint)
    assert loaded.config == cfg.policy and isinstance(loaded.net, ConditionalTransformer1D)
    a = ChunkPolicy.load(r.checkpoint).predict("happy", STATE, TARGET, seed=1)
    b = ChunkPolicy(load_policy(r.checkpoint)).predict("happy", STATE, TARGET, seed=1)
    assert np.array_equal(a.actions, b.actions) and a.actions.shape == (16, ACTION_DIM) and np.all(np.isfinite(a.actions))
    a.targets(0)
    import dataclasses
    import shutil

    shutil.copytree(r.checkpoint.parent, tmp_path / "ck")
    more = train(dataclasses.replace(cfg, out_dir=str(tmp_path / "ck"), epochs=13, resume=True))
    assert more.epochs == 13 and more.train_losses[:12] == r.train_losses


def test_bundled_checkpoint_is_the_transformer_and_gives_its_recorded_chunk():
    ck = read_checkpoint(BUNDLED)
    assert ck["policy_config"]["backbone"] == "transformer"
    policy = ChunkPolicy.load(BUNDLED, fast=False)
    assert isinstance(policy.policy.net, ConditionalTransformer1D)
    a = policy.predict("happy", STATE, TARGET, seed=1).actions
    assert a.shape == (16, ACTION_DIM)
    # recorded when this checkpoint was bundled (issue #17, same seed / history): a change of sampling shows here
    assert ck["policy_config"]["prediction"] == "sample"
    assert np.allclose(a[0, :5], [0.8288936, 0.26403689, -0.4387573, -0.08200759, 0.97289598], atol=1e-3)
    assert abs(a.sum() - 118.36337) < 1e-2


def test_unet_checkpoint_without_backbone_key_still_loads(tmp_path: Path):
    """Checkpoints written before the transformer existed carry no ``backbone``: they load as the U-Net, resumable."""
    config = PolicyConfig(history=2, horizon=16)
    torch.manual_seed(0)
    unet = FlowPolicy(config)
    ck = read_checkpoint(BUNDLED)
    old = {**ck, "policy_config": config.as_dict(), "ema": unet.state_dict(), "model": unet.state_dict()}
    assert "backbone" not in old["policy_config"]  # the U-Net's dict is the one written before the transformer existed
    path = tmp_path / "old_unet.pt"
    torch.save(old, path)
    policy = ChunkPolicy.load(path)
    assert policy.config.backbone == "unet" and isinstance(policy.policy.net, ConditionalUnet1D)
    assert policy.config.as_dict() == old["policy_config"]  # still resumable as the same config
    a = policy.predict("happy", STATE, TARGET, seed=1).actions
    # the sampling path (precomputed FiLM, fast graph) is the plain per-step forward
    p = policy.policy
    obs = torch.from_numpy(policy.observation(STATE, TARGET)).float()[None]
    cond = p.condition(torch.tensor([3]), obs)
    g = torch.Generator().manual_seed(1)
    x = torch.randn((1, 16, ACTION_DIM), generator=g)
    with torch.no_grad():
        for k in range(10):
            x = x + 0.1 * p.net(x, torch.tensor(k * 0.1), cond)
    assert np.allclose(p.action_norm.inverse(x)[0].double().numpy(), a, atol=1e-4)
