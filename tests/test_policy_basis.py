"""The chunk in a standardised temporal DCT basis (``chunk_basis="dct"``, issue #17) and the open-loop motion figures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy.flow.basis import DctChunkBasis, dct_matrix  # noqa: E402
from policy.flow.config import TransformerConfig  # noqa: E402
from policy.flow.data import Episode  # noqa: E402
from policy.flow.matching import FastSampler, FlowPolicy, PolicyConfig  # noqa: E402
from policy.flow.open_loop import chunk_starts, motion_figures, sample_open_loop  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():  # type: ignore[no-untyped-def]
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _small(**kw: object) -> PolicyConfig:
    return PolicyConfig(backbone="transformer", transformer=TransformerConfig(d_model=32, n_heads=4, n_layers=2), **kw)  # type: ignore[arg-type]


def _smooth_chunks(n: int, horizon: int, dim: int, seed: int = 0) -> torch.Tensor:
    """Slow sinusoids (below 1 Hz at 10 Hz) with random phases, offsets and amplitudes: little high-frequency content."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(horizon, dtype=torch.float64)[None, :, None] / 10.0
    f = 0.2 + 0.6 * torch.rand(n, 1, dim, generator=g, dtype=torch.float64)
    ph = 2 * math.pi * torch.rand(n, 1, dim, generator=g, dtype=torch.float64)
    amp = 0.5 + torch.rand(n, 1, dim, generator=g, dtype=torch.float64)
    return (amp * torch.sin(2 * math.pi * f * t + ph) + torch.randn(n, 1, dim, generator=g, dtype=torch.float64)).float()


def test_dct_matrix_is_orthonormal_and_matches_the_definition() -> None:
    for n in (1, 16, 32):
        d = dct_matrix(n).double()
        assert torch.allclose(d @ d.T, torch.eye(n, dtype=torch.float64), atol=1e-6)
    d = dct_matrix(8).double()
    x = torch.randn(8, dtype=torch.float64)
    k = 3
    want = math.sqrt(2 / 8) * sum(float(x[i]) * math.cos(math.pi * (i + 0.5) * k / 8) for i in range(8))
    assert float(d[k] @ x) == pytest.approx(want, abs=1e-6)
    assert float(d[0] @ torch.ones(8, dtype=torch.float64)) == pytest.approx(math.sqrt(8), abs=1e-6)  # DC of a constant
    with pytest.raises(ValueError, match=">= 1"):
        dct_matrix(0)


def test_basis_roundtrip_and_standardised_coefficients() -> None:
    chunks = _smooth_chunks(400, 16, 5)
    basis = DctChunkBasis(16, 5)
    basis.fit(chunks)
    z = basis(chunks)
    assert torch.allclose(basis.inverse(z), chunks, atol=1e-4)
    assert torch.allclose(z.mean(0), torch.zeros(16, 5), atol=1e-4)
    assert torch.allclose(z.std(0, unbiased=False), torch.ones(16, 5), atol=1e-3)
    # smooth data: the top coefficients are far smaller than the low ones, which is what shapes the error
    assert float(basis.std[-4:].mean()) < 0.05 * float(basis.std[1:3].mean())
    with pytest.raises(ValueError, match="expected chunks"):
        basis.fit(torch.zeros(3, 8, 5))


def test_white_error_in_the_basis_comes_back_smooth() -> None:
    """The same unit-variance error is far less rough in time when it is made on the standardised coefficients."""
    chunks = _smooth_chunks(400, 16, 5)
    basis = DctChunkBasis(16, 5)
    basis.fit(chunks)
    err = torch.randn(200, 16, 5, generator=torch.Generator().manual_seed(1))
    z = basis(chunks[:200])
    in_basis = basis.inverse(z + 0.3 * err) - chunks[:200]
    in_time = 0.3 * err * chunks.std(0, unbiased=False)  # the same relative error made per time step
    rough = [float(torch.diff(e, n=3, dim=1).abs().mean()) for e in (in_basis, in_time)]
    assert rough[0] < 0.2 * rough[1]


def test_partial_whitening_scales_by_a_power_of_the_spread() -> None:
    chunks = _smooth_chunks(400, 16, 5)
    full, half = DctChunkBasis(16, 5), DctChunkBasis(16, 5, power=0.5)
    full.fit(chunks)
    half.fit(chunks)
    assert torch.allclose(half.std, full.std.sqrt(), rtol=1e-5)
    assert torch.allclose(half.inverse(half(chunks)), chunks, atol=1e-4)
    with pytest.raises(ValueError, match="power"):
        DctChunkBasis(16, 5, power=0.0)
    d = _small(chunk_basis="dct", dct_power=0.5).as_dict()
    assert d["dct_power"] == 0.5 and "dct_power" not in _small(chunk_basis="dct").as_dict()
    basis = FlowPolicy(PolicyConfig.from_dict(d)).chunk_basis
    assert basis is not None and basis.power == 0.5
    with pytest.raises(ValueError, match="dct_power"):
        PolicyConfig(dct_power=0.5)  # only with the DCT basis


def test_config_option_is_recorded_and_time_basis_unchanged() -> None:
    assert "chunk_basis" not in PolicyConfig().as_dict()
    d = _small(chunk_basis="dct", prediction="sample").as_dict()
    assert d["chunk_basis"] == "dct"
    assert PolicyConfig.from_dict(d) == _small(chunk_basis="dct", prediction="sample")
    with pytest.raises(ValueError, match="chunk_basis"):
        PolicyConfig(chunk_basis="fourier")
    # a "time" policy's state_dict has no basis buffers (the checkpoints before the option load strictly)
    assert not any("chunk_basis" in k for k in FlowPolicy(_small()).state_dict())
    assert {"chunk_basis.mean", "chunk_basis.std"} <= set(FlowPolicy(_small(chunk_basis="dct")).state_dict())


def test_dct_policy_trains_samples_and_fast_path_matches() -> None:
    torch.manual_seed(0)
    policy = FlowPolicy(_small(chunk_basis="dct", prediction="sample"))
    chunks = _smooth_chunks(64, 16, 38)
    obs = torch.randn(64 * 16, 33)
    policy.fit_normalisers(obs, chunks.reshape(-1, 38), chunks)
    assert torch.allclose(policy.decode(policy.encode(chunks)), chunks, atol=1e-4)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    mood, hist = torch.zeros(64, dtype=torch.long), torch.randn(64, 2, 33)
    first = None
    for _ in range(30):
        loss = policy.loss(mood, hist, chunks, torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = float(loss.detach()) if first is None else first
    assert float(loss.detach()) < first
    policy.eval()
    fast = FastSampler(policy, 10, warmup=1)
    a = fast.sample(mood[:1], hist[:1], torch.Generator().manual_seed(3))
    b = policy.sample(mood[:1], hist[:1], 10, torch.Generator().manual_seed(3))
    assert a.shape == (1, 16, 38) and torch.allclose(a, b, atol=1e-4, rtol=1e-4)


def test_open_loop_figures_of_a_perfect_and_a_jittery_policy() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(120)[:, None] / 10.0
    actions = np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6, 38)).astype(np.float32)
    ep = Episode(mood=1, obs=rng.normal(size=(120, 33)).astype(np.float32), actions=actions)
    policy = FlowPolicy(_small()).eval()
    policy.fit_normalisers(torch.from_numpy(ep.obs), torch.from_numpy(actions), torch.zeros(1, 16, 38))
    starts = chunk_starts([ep], 2, 16, 25)
    assert starts == [(0, 1), (0, 26), (0, 51), (0, 76), (0, 101)]
    sampled, demo = sample_open_loop(policy, [ep], every=25)
    assert sampled.shape == demo.shape == (5, 16, 38)
    assert np.allclose(demo[1], actions[26:42])
    same = motion_figures(policy, demo, demo)
    assert same["body_rms"] == 0 and same["body_jerk_ratio"] == pytest.approx(1.0)
    noisy = motion_figures(policy, demo + 0.2 * rng.normal(size=demo.shape), demo)
    assert noisy["body_jerk_ratio"] > 3 and noisy["all_hf_ratio"] > 2 and noisy["body_rms"] > 0.05
    with pytest.raises(ValueError, match="every"):
        chunk_starts([ep], 2, 16, 0)


@pytest.mark.parametrize(
    "flags", [["--dct-power", "0.5"], ["--chunk-basis", "dct", "--dct-power", "nan"], ["--chunk-basis", "dct", "--dct-power", "2"]]
)
def test_train_cli_refuses_bad_basis_options(tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str]) -> None:
    from policy.flow.cli import main

    assert main(["train", str(tmp_path / "no-dataset"), "--out", str(tmp_path / "out"), *flags]) == 2
    assert "dct_power" in capsys.readouterr().err and not (tmp_path / "out").exists()
