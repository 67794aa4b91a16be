"""The flow's integrators at equal network evaluations, the sample parameterisation, and their fast paths (issue #17)."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from policy.flow import integrators  # noqa: E402
from policy.flow.config import TransformerConfig, UNetConfig  # noqa: E402
from policy.flow.matching import FastSampler, FlowPolicy, PolicyConfig, sample_chunk  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():  # type: ignore[no-untyped-def]
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads on a busy 2-core machine wait on each other (docs/policy.md)
    yield
    torch.set_num_threads(n)


def test_eval_times_and_exactness_on_known_flows() -> None:
    assert integrators.eval_times("euler", 4) == [0.0, 0.25, 0.5, 0.75]
    assert integrators.eval_times("midpoint", 4) == [0.0, 0.25, 0.5, 0.75]
    assert integrators.eval_times("heun", 4) == [0.0, 0.5, 0.5, 1.0]
    # dx/dt = 2t: x(1) = x(0) + 1. Euler is off by 1/nfe; the second-order methods are exact for a linear velocity.
    x0 = torch.zeros(3)
    for method, nfe, want in (("euler", 4, 0.75), ("midpoint", 4, 1.0), ("heun", 4, 1.0)):
        times = integrators.eval_times(method, nfe)
        x = integrators.integrate(x0, lambda x, k: torch.full_like(x, 2 * times[k]), method, nfe)  # noqa: B023
        assert torch.allclose(x, torch.full((3,), want)), method
    # dx/dt = x: second order beats first order at the same number of evaluations.
    errs = {}
    for method in integrators.METHODS:
        x = integrators.integrate(torch.ones(1), lambda x, k: x, method, 10)
        errs[method] = abs(float(x) - math.e)
    assert errs["midpoint"] < errs["euler"] / 5 and errs["heun"] < errs["euler"] / 5


def test_bad_methods_and_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown integrator"):
        integrators.check("rk4", 10)
    with pytest.raises(ValueError, match="even"):
        integrators.check("midpoint", 5)
    with pytest.raises(ValueError, match=">= 1"):
        integrators.check("euler", 0)
    with pytest.raises(ValueError, match="even"):
        PolicyConfig(sampler="heun", steps=7)
    with pytest.raises(ValueError, match="prediction"):
        PolicyConfig(prediction="noise")


def test_sample_prediction_lands_on_the_network_output() -> None:
    """With the clean-chunk parameterisation, the last Euler step returns exactly what the network predicts there."""
    target = torch.randn(1, 16, 4)

    class Constant(torch.nn.Module):
        config = type("C", (), {"action_dim": 4})()

        def film(self, t, cond):  # type: ignore[no-untyped-def]
            return []

        def forward(self, x, t, cond, film=None):  # type: ignore[no-untyped-def]
            return target.expand_as(x)

    out = sample_chunk(Constant(), torch.zeros(1, 3), 16, 10, torch.Generator().manual_seed(0), prediction="sample")
    assert torch.allclose(out, target, atol=1e-5)


@pytest.mark.parametrize(
    ("backbone", "method", "prediction"),
    [("transformer", m, p) for m, p in (("midpoint", "velocity"), ("heun", "velocity"), ("euler", "sample"), ("midpoint", "sample"))]
    + [("unet", "midpoint", "sample")],  # the U-Net's trace is slow on a busy machine: one case covers its loop's changes
)
def test_fast_path_matches_eager_for_every_integrator(backbone: str, method: str, prediction: str) -> None:
    torch.manual_seed(0)
    small = (
        {"backbone": "transformer", "transformer": TransformerConfig(d_model=32, n_heads=4, n_layers=2)}
        if backbone == "transformer"
        else {"unet": UNetConfig(down_dims=(16, 32))}
    )
    kw: dict[str, object] = dict(small)
    policy = FlowPolicy(PolicyConfig(sampler=method, prediction=prediction, **kw)).eval()
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.05)  # the transformer's zero-initialised output would make every path 0
    fast = FastSampler(policy, 10, warmup=1)
    mood, obs = torch.tensor([2]), torch.randn(1, 2, policy.config.obs_dim)
    a = fast.sample(mood, obs, torch.Generator().manual_seed(3))
    b = policy.sample(mood, obs, 10, torch.Generator().manual_seed(3))
    assert fast.method == method and torch.allclose(a, b, atol=1e-4, rtol=1e-4)
    euler = policy.sample(mood, obs, 10, torch.Generator().manual_seed(3), method="euler")
    assert method == "euler" or not torch.allclose(b, euler, atol=1e-6)  # the method really changes the path


def test_config_dict_keeps_issue7_checkpoints() -> None:
    assert "sampler" not in PolicyConfig().as_dict() and "prediction" not in PolicyConfig().as_dict()
    d = PolicyConfig(sampler="midpoint", prediction="sample").as_dict()
    assert d["sampler"] == "midpoint" and d["prediction"] == "sample"
    assert PolicyConfig.from_dict(d) == PolicyConfig(sampler="midpoint", prediction="sample")
