"""The evaluation's recognisers and motion figures on constructed sequences with known answers (issue #17)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy.flow.evaluate import dynamics_features, high_frequency_share, select, velocity_spectrum, window_features  # noqa: E402
from policy.flow.recognisers import CnnMoodClassifier, RecogniserBank, RecogniserSpec, default_specs  # noqa: E402

FPS = 10.0


@pytest.fixture(autouse=True)
def _one_thread():  # type: ignore[no-untyped-def]
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads on a busy 2-core machine wait on each other (docs/policy.md)
    yield
    torch.set_num_threads(n)


def _sines(freq: float, n: int = 200, dims: int = 38, level: float = 0.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    phase = rng.uniform(0, 2 * np.pi, dims)
    return level + np.sin(2 * np.pi * freq * t[:, None] + phase[None]) + 0.02 * rng.normal(size=(n, dims))


def test_high_frequency_share_of_known_signals() -> None:
    assert high_frequency_share(_sines(0.5), FPS) < 0.05
    assert high_frequency_share(_sines(4.0), FPS) > 0.95
    white = np.cumsum(np.random.default_rng(1).normal(size=(4000, 3)), axis=0)  # a random walk: white velocity
    assert high_frequency_share(white, FPS) == pytest.approx(0.5, abs=0.05)  # half the band lies above 2.5 Hz
    assert np.isnan(high_frequency_share(np.zeros((3, 2)), FPS))
    f, p = velocity_spectrum([_sines(3.0)], FPS, n=32)
    assert abs(f[np.argmax(p[1:]) + 1] - 3.0) < 0.35


def test_dynamics_features_are_blind_to_where_the_body_is() -> None:
    w = _sines(1.0, n=20, dims=5)[None]
    a, b = dynamics_features(w), dynamics_features(w + 3.0)
    assert np.allclose(a, b) and a.shape == (1, 5 * (4 + 4 + 1))
    assert not np.allclose(a, dynamics_features(_sines(3.0, n=20, dims=5)[None]))
    assert np.array_equal(window_features(w, "dynamics"), a)


def test_select_and_bad_input() -> None:
    x = np.zeros((2, 20, 38))
    assert select(x, "body").shape == (2, 20, 24) and select(x, "all").shape == (2, 20, 38)
    with pytest.raises(ValueError, match="dimension set"):
        select(x, "face")
    with pytest.raises(ValueError, match="kind"):
        RecogniserBank([RecogniserSpec("svm", "body", 20)], 3)
    with pytest.raises(ValueError, match="labels"):
        CnnMoodClassifier(2, epochs=1).fit(np.zeros((4, 10, 3)), [0, 1, 2, 0])


def test_cnn_learns_rhythm_and_level_and_is_deterministic() -> None:
    def data(seed: int) -> tuple[np.ndarray, np.ndarray]:
        ws, ys = [], []
        for label, (freq, level) in enumerate(((0.5, 0.0), (2.0, 0.0), (0.5, 2.0))):  # 0 vs 1: rhythm only; 0 vs 2: level only
            for i in range(30):
                ws.append(_sines(freq, n=30, dims=4, level=level, seed=seed * 100 + 10 * label + i))
                ys.append(label)
        return np.stack(ws), np.array(ys)

    w, y = data(0)
    hw, hy = data(1)
    a = CnnMoodClassifier(3, epochs=30, seed=0).fit(w, y)
    assert (a.predict(hw) == hy).mean() > 0.9
    b = CnnMoodClassifier(3, epochs=30, seed=0).fit(w, y)
    assert np.array_equal(a.predict(hw), b.predict(hw))
    with pytest.raises(ValueError, match="windows"):
        a.predict(hw[:, :20])


def test_bank_judges_held_out_sequences_per_class() -> None:
    train = [(_sines(f, level=lv, seed=s), c) for c, (f, lv) in enumerate(((0.5, 0.0), (2.0, 0.0), (0.5, 1.5))) for s in range(3)]
    held = [(_sines(f, level=lv, seed=10 + c), c) for c, (f, lv) in enumerate(((0.5, 0.0), (2.0, 0.0), (0.5, 1.5)))]
    specs = [s for s in default_specs() if s.dims == "body"]
    judged = RecogniserBank(specs, 3, cnn_epochs=10).fit(train).judge(held)
    assert set(judged) == {"logreg_full_body", "logreg_posture_body", "logreg_dynamics_body", "cnn_body"}
    assert judged["logreg_full_body"].accuracy == 1.0 and judged["cnn_body"].accuracy > 0.9
    dyn = judged["logreg_dynamics_body"]  # rhythm, not level: classes 0 and 2 differ only in level
    assert dyn.per_class[1] == 1.0 and dyn.confusion[0][1] == 0 and dyn.confusion[2][1] == 0
    assert sum(map(sum, dyn.confusion)) == dyn.windows == 3 * len(range(0, 200 - 20 + 1, 5))
