"""The flow-matching policy: shapes, sampling determinism, training, checkpoints, refusals, the synthetic demonstrator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kinematics.rotations import quaternion_to_rotation_6d
from policy.dataset.features import MOODS
from policy.dataset.lerobot import LeRobotReader, validate
from policy.flow.data import ACTION_DIM, OBS_DIM, WindowSet, action_row, action_vectors, body_targets, load_episodes, quat_to_6d
from policy.flow.errors import InvalidObservationError, PolicyError, TrainError, UnknownMoodError
from policy.flow.inference import AsyncChunker, ChunkPolicy
from policy.flow.matching import FlowPolicy, PolicyConfig
from policy.flow.model import ConditionalUnet1D, UNetConfig
from policy.flow.synthetic_demo import generate
from policy.flow.train import TrainConfig, load_policy, train

TINY = UNetConfig(down_dims=(16, 32), kernel_size=5, n_groups=8, time_embed_dim=16)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # every test here on one torch thread (the project's CPU setting)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "ds"
    generate(root, episodes_per_mood=1, seconds=12.0, seed=3)
    return root


@pytest.fixture(scope="module")
def trained(synth, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("train")
    pc = PolicyConfig(history=2, horizon=16, unet=TINY)
    cfg = TrainConfig(str(synth), str(out), policy=pc, epochs=12, batch_size=64, lr=2e-3, warmup_steps=5, val_every=4, checkpoint_every=100)
    return cfg, train(cfg)


@pytest.mark.parametrize("horizon", [16, 32])
@pytest.mark.parametrize("history", [1, 2, 4, 16])
def test_output_shape(horizon, history):
    pc = PolicyConfig(history=history, horizon=horizon, unet=TINY)
    policy = FlowPolicy(pc)
    assert pc.cond_dim == 7 + history * OBS_DIM
    v = policy.net(torch.randn(3, horizon, ACTION_DIM), torch.rand(3), torch.randn(3, pc.cond_dim))
    assert v.shape == (3, horizon, ACTION_DIM)
    chunk = policy.sample(torch.tensor([0, 6]), torch.randn(2, history, OBS_DIM), steps=2)
    assert chunk.shape == (2, horizon, ACTION_DIM)


def test_default_net_shape_and_bad_length():
    net = ConditionalUnet1D(UNetConfig(cond_dim=10))  # the default size
    assert net(torch.randn(1, 32, 38), torch.tensor(0.5), torch.randn(1, 10)).shape == (1, 32, 38)
    with pytest.raises(ValueError, match="multiple of"):
        net(torch.randn(1, 18, 38), torch.tensor(0.5), torch.randn(1, 10))
    with pytest.raises(ValueError, match="multiple of"):
        PolicyConfig(horizon=18, unet=UNetConfig())


def test_precomputed_film_matches_plain_forward():
    net = ConditionalUnet1D(UNetConfig(down_dims=(16, 32), time_embed_dim=16, cond_dim=5)).eval()
    x, t, c = torch.randn(2, 16, 38), torch.rand(2), torch.randn(2, 5)
    with torch.no_grad():
        assert torch.allclose(net(x, t, c), net(x, None, None, film=net.film(t, c)), atol=1e-6)  # type: ignore[arg-type]


def test_sampling_deterministic_under_seed():
    policy = FlowPolicy(PolicyConfig(history=2, horizon=16, unet=TINY)).eval()
    mood, obs = torch.tensor([3]), torch.randn(1, 2, OBS_DIM)
    a = policy.sample(mood, obs, 10, torch.Generator().manual_seed(7))
    b = policy.sample(mood, obs, 10, torch.Generator().manual_seed(7))
    c = policy.sample(mood, obs, 10, torch.Generator().manual_seed(8))
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_6d_conversion_matches_kinematics():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    assert np.allclose(quat_to_6d(q), [quaternion_to_rotation_6d(x) for x in q], atol=1e-12)


def test_synthetic_dataset_valid_all_moods(synth):
    assert validate(synth) == []
    reader = LeRobotReader(synth)
    assert sorted(t for e in reader.episodes for t in e["tasks"]) == sorted(MOODS)
    for e in reader.episodes:
        a = reader.episode_arrays(e["episode_index"])["action"]
        assert np.all(np.abs(a[:, 4] - 0.45) < 0.4) and np.all(a[:, 5] > 0) and np.all(a[:, 12] < 0)
        assert np.all(np.abs(a[:, 6] - 1.0) < 0.3) and np.all(a[:, 3] > 0.75)  # hands near rest height, head near identity
        v = action_vectors(a)
        back = np.array([action_row(x) for x in v])
        assert np.allclose(np.abs(np.sum(back[:, 0:4] * a[:, 0:4], axis=1)), 1.0, atol=1e-5)  # 6D round trip of the head
        body_targets(v[0])


def test_styles_are_distinct(synth):
    eps = {MOODS[e.mood]: e.actions for e in load_episodes(synth)}
    pitch_proxy = {m: float(-a[:, 2].mean()) for m, a in eps.items()}  # -R[2,0] = sin(pitch): > 0 looking down
    assert pitch_proxy["sad"] > max(pitch_proxy[m] for m in ("fear", "bored", "happy", "calm"))  # droops
    assert pitch_proxy["fear"] < pitch_proxy["calm"] and eps["sad"][:, 24].mean() < eps["happy"][:, 24].mean()
    assert eps["fear"][:, 6].mean() < eps["calm"][:, 6].mean() - 0.05  # hands withdrawn
    assert eps["sad"][:, 29].mean() < eps["happy"][:, 29].mean()  # eye scale: half closed
    assert eps["angry"][:, 6:9].std(0).max() > 3 * eps["calm"][:, 6:9].std(0).max()  # jabs


def test_windows(synth):
    eps = load_episodes(synth)
    w = WindowSet(eps, history=4, horizon=16, val_fraction=0.2)
    assert w.size("train") > 0 and w.size("val") > 0
    mood, obs, act = w.batch(torch.arange(5))
    assert obs.shape == (5, 4, OBS_DIM) and act.shape == (5, 16, ACTION_DIM)
    assert torch.equal(obs[0, 0], obs[0, 3])  # the episode's first frame, padded back in time
    assert torch.equal(obs[0, -1], torch.from_numpy(eps[0].obs[0]))


def test_training_drives_loss_down(trained):
    _, r = trained
    assert len(r.train_losses) == 12
    assert r.train_losses[-1] < 0.85 * r.train_losses[0]
    assert r.val_losses and all(np.isfinite(v) for _, v in r.val_losses)
    assert r.checkpoint.exists() and len(r.fingerprint) == 64


def test_checkpoint_roundtrip_and_resume(trained, tmp_path):
    cfg, r = trained
    policy = ChunkPolicy.load(r.checkpoint)
    again = ChunkPolicy(load_policy(r.checkpoint))
    s = np.tile(np.r_[0, 0, 0, 1, 0.45, 0.25, 1.0, 0, 0, 0, 1, 0.45, -0.25, 1.0, 0, 0, 0, 1, np.zeros(14)], (3, 1))
    tp = np.tile([0.7, 0.1, 0.77, 0, 0, 0, 1.0], (3, 1))
    a = policy.predict("happy", s, tp, seed=1)
    b = again.predict("happy", s, tp, seed=1)
    assert np.array_equal(a.actions, b.actions) and len(a) == 16
    a.targets(0)
    # resume: two more epochs from the checkpoint continue the loss history
    import dataclasses
    import shutil

    shutil.copytree(r.checkpoint.parent, tmp_path / "ck")
    more = train(dataclasses.replace(cfg, out_dir=str(tmp_path / "ck"), epochs=14, resume=True))
    assert more.epochs == 14 and more.train_losses[:12] == r.train_losses and len(more.train_losses) == 14
    with pytest.raises(TrainError, match="policy config"):
        train(dataclasses.replace(cfg, out_dir=str(tmp_path / "ck"), policy=PolicyConfig(history=4, horizon=16, unet=TINY), resume=True))


def test_inference_refuses_bad_input(trained):
    _, r = trained
    policy = ChunkPolicy.load(r.checkpoint)
    s = np.tile(np.r_[0, 0, 0, 1, 0.45, 0.25, 1.0, 0, 0, 0, 1, 0.45, -0.25, 1.0, 0, 0, 0, 1, np.zeros(14)], (2, 1))
    tp = np.tile([0.7, 0.1, 0.77, 0, 0, 0, 1.0], (2, 1))
    for mood in (None, "", "joyful"):
        with pytest.raises(UnknownMoodError, match="calm, angry, sad"):
            policy.predict(mood, s, tp)  # type: ignore[arg-type]
    bad = s.copy()
    bad[1, 5] = np.nan
    with pytest.raises(InvalidObservationError, match="NaN"):
        policy.predict("calm", bad, tp)
    with pytest.raises(InvalidObservationError, match="NaN"):
        policy.predict("calm", s, np.full((2, 7), np.inf))
    with pytest.raises(InvalidObservationError, match="expected"):
        policy.predict("calm", s[:, :10], tp)
    assert issubclass(UnknownMoodError, PolicyError) and issubclass(InvalidObservationError, PolicyError)
    one = policy.predict("Calm", s[:1], tp[:1], seed=0)  # fewer frames than the history: padded
    assert one.actions.shape == (16, ACTION_DIM)


def test_async_chunker_blends_and_switches(trained):
    _, r = trained
    policy = ChunkPolicy.load(r.checkpoint)
    s = np.tile(np.r_[0, 0, 0, 1, 0.45, 0.25, 1.0, 0, 0, 0, 1, 0.45, -0.25, 1.0, 0, 0, 0, 1, np.zeros(14)], (2, 1))
    tp = np.tile([0.7, 0.1, 0.77, 0, 0, 0, 1.0], (2, 1))
    for threaded in (False, True):
        ch = AsyncChunker(policy, "curious", seed=0, threaded=threaded)
        out = [ch.next(s, tp) for _ in range(30)]
        ch.close()
        assert ch.chunks >= 3 and len(out) == 30
        if not threaded:
            assert ch.late == 0
    with pytest.raises(UnknownMoodError):
        AsyncChunker(policy, "nope")
    with pytest.raises(InvalidObservationError):
        AsyncChunker(policy, "calm").next(np.full_like(s, np.nan), tp)
