"""ODE integrators of the flow (noise at t=0 -> action chunk at t=1), counted in network evaluations (issue #17).

A sampler's cost is its number of network evaluations (NFE), so the methods are compared at equal NFE:

* ``euler``: ``nfe`` steps of ``1/nfe``, one evaluation each (the paper's and the previous default);
* ``midpoint``: ``nfe / 2`` steps, each ``v1 = v(x, t)``, ``v2 = v(x + h/2 v1, t + h/2)``, ``x += h v2``;
* ``heun``: ``nfe / 2`` steps, each ``v1 = v(x, t)``, ``v2 = v(x + h v1, t + h)``, ``x += h/2 (v1 + v2)``.

The second-order methods need an even ``nfe``. :func:`eval_times` gives the times of the evaluations in the order
:func:`integrate` asks for them, so a caller can precompute everything that depends on ``t`` only (the U-Net's FiLM,
the transformer's adaLN) in one batch; ``velocity(x, k)`` is then the ``k``-th evaluation. Plain Python over tensors:
``torch.jit.trace`` unrolls it (:class:`policy.flow.matching.FastSampler`).

Noise is Gaussian (``x0 ~ N(0, I)``, as in training). The authors' reference sampler starts from uniform noise, which
is not the distribution the flow was trained from (another spread, no tails), so the first steps start off the learned
paths: not copied.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor

METHODS = ("euler", "midpoint", "heun")
#: What the network outputs: the flow's velocity ``x1 - x0`` (the paper's), or the clean chunk ``x1`` itself, from which
#: the velocity is ``(x1_hat - x_t) / (1 - t)`` (the last Euler step then lands exactly on the network's prediction:
#: no residue of the noise passes through, see docs/policy.md "Smoothness").
PREDICTIONS = ("velocity", "sample")
#: Smallest ``1 - t`` used to turn a sample prediction into a velocity (Heun evaluates at t = 1).
T_EPS = 0.05

Velocity = Callable[[Tensor, int], Tensor]


def check(method: str, nfe: int) -> None:
    """Raises ValueError for an unknown method or an NFE it cannot use."""
    if method not in METHODS:
        raise ValueError(f"unknown integrator {method!r}; expected one of {', '.join(METHODS)}")
    if nfe < 1:
        raise ValueError(f"the number of network evaluations must be >= 1 (got {nfe})")
    if method != "euler" and nfe % 2:
        raise ValueError(f"{method} takes 2 network evaluations per step: nfe must be even (got {nfe})")


def to_velocity(out: Tensor, x: Tensor, t: float, prediction: str) -> Tensor:
    """The flow velocity at ``(x, t)`` from the network's output ``out`` of kind ``prediction``."""
    if prediction == "velocity":
        return out
    if prediction != "sample":
        raise ValueError(f"unknown prediction {prediction!r}; expected one of {', '.join(PREDICTIONS)}")
    return (out - x) * (1.0 / max(1.0 - t, T_EPS))


def eval_times(method: str, nfe: int) -> list[float]:
    """The flow time of each network evaluation, in the order :func:`integrate` makes them."""
    check(method, nfe)
    if method == "euler":
        return [k / nfe for k in range(nfe)]
    n = nfe // 2
    h = 1.0 / n
    second = 0.5 if method == "midpoint" else 1.0
    return [t for j in range(n) for t in (j * h, (j + second) * h)]


def integrate(x: Tensor, velocity: Velocity, method: str, nfe: int) -> Tensor:
    """Integrate ``dx/dt = velocity`` from t=0 to 1 with ``nfe`` evaluations (``velocity(x, k)``: the k-th, see :func:`eval_times`)."""
    check(method, nfe)
    if method == "euler":
        dt = 1.0 / nfe
        for k in range(nfe):
            x = x + dt * velocity(x, k)
        return x
    n = nfe // 2
    h = 1.0 / n
    for j in range(n):
        v1 = velocity(x, 2 * j)
        if method == "midpoint":
            x = x + h * velocity(x + (0.5 * h) * v1, 2 * j + 1)
        else:
            v2 = velocity(x + h * v1, 2 * j + 1)
            x = x + (0.5 * h) * (v1 + v2)
    return x
