"""`teleop-rt evaluate`: metrics on known arrays, the demonstration-trained mood classifier, roll-outs of the bundled checkpoint (issue #7)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kinematics.description import RobotDescription  # noqa: E402
from policy.dataset.features import MOODS  # noqa: E402
from policy.flow.errors import PolicyError  # noqa: E402
from policy.flow.evaluate import (  # noqa: E402
    ActionScale,
    MoodClassifier,
    boundary_jump,
    confusion_matrix,
    coverage,
    diversity,
    ease_in,
    mean_jerk,
    per_class_accuracy,
    window_features,
    windows,
)
from policy.flow.inference import ChunkPolicy  # noqa: E402
from teleop_rt.evaluate import EvalSettings, Evaluator, load_demonstrations, rollout  # noqa: E402
from teleop_rt.evaluate_study import StudyRecipe, curve_plot, learning_curve, run_study, steps_per_epoch, study_plot, study_table  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # every test here on one torch thread (the project's CPU setting)


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    # 12 s per episode instead of the default 60 s: a fifth of the generation (through the real IK), the same moods.
    return load_demonstrations(None, tmp_path_factory.mktemp("demos"), seconds=12.0)


# -- metrics with known answers ---------------------------------------------------------------------


def test_jerk_of_a_cubic_is_its_third_derivative() -> None:
    dt = 0.1
    t = np.arange(50) * dt
    a = np.stack([2.0 * t**3 - t, -0.5 * t**3 + 4 * t**2], axis=1)  # d3/dt3: 12 and -3
    assert mean_jerk(a, dt) == pytest.approx((12 + 3) / 2, rel=1e-6)
    assert mean_jerk(np.stack([t, t**2], axis=1), dt) == pytest.approx(0.0, abs=1e-6)
    assert np.isnan(mean_jerk(a[:3], dt))


def test_boundary_ratio_of_a_constructed_sequence() -> None:
    # Steps of 0.1 within chunks, 0.5 at the first step of each new chunk (every 8 steps).
    steps = np.full(39, 0.1)
    boundaries = [8, 16, 24, 32]
    for k in boundaries:
        steps[k - 1] = 0.5
    a = np.concatenate([[0.0], np.cumsum(steps)])[:, None] * np.ones((1, 3))
    bj = boundary_jump(a, boundaries)
    assert bj.n_boundaries == 4
    assert bj.boundary == pytest.approx(0.5) and bj.within == pytest.approx(0.1) and bj.ratio == pytest.approx(5.0)
    assert boundary_jump(a, []).n_boundaries == 0 and np.isnan(boundary_jump(a, []).ratio)


def test_diversity_and_coverage() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 4))
    assert diversity([x, x.copy(), x.copy()]) == pytest.approx(0.0, abs=1e-6)
    assert diversity([x, x + 1.0]) == pytest.approx(1.0)  # RMS distance of a constant offset of 1
    assert np.isnan(diversity([x]))
    w = windows(x, 10, 5)
    assert w.shape == (5, 10, 4)
    assert coverage(w, w) == pytest.approx(0.0, abs=1e-6)
    assert coverage(w, w + 2.0) == pytest.approx(2.0)
    assert coverage(w, np.concatenate([w + 2.0, w[:2]])) < 2.0


def test_ease_in_of_a_ramp_and_of_a_jump() -> None:
    fps, rest = 10, np.zeros(4)
    t = np.arange(40) / fps
    level = np.array([2.0, -2.0, 2.0, -2.0])  # RMS 2
    ramp = np.clip(t / 1.0, 0, 1)[:, None] * level  # eases in over 1 s, as the demonstrator does
    e = ease_in([ramp, ramp], rest, slice(0, 4), fps)
    assert e.level == pytest.approx(2.0) and e.first_fraction == pytest.approx(0.0) and e.half_rise_s == pytest.approx(0.5)
    assert len(e.profile) == 30
    jump = np.ones((40, 1)) * level  # at the mood's level from the first step
    j = ease_in([jump], rest, slice(0, 4), fps)
    assert j.first_fraction == pytest.approx(1.0) and j.half_rise_s == 0.0
    assert ease_in([ramp], rest, slice(0, 2), fps).level == pytest.approx(2.0)  # only the group's dimensions
    assert np.isnan(ease_in([np.zeros((40, 4))], rest, slice(0, 4), fps).first_fraction)  # never leaves rest
    with pytest.raises(ValueError, match="shorter"):
        ease_in([ramp[:20]], rest, slice(0, 4), fps)
    with pytest.raises(ValueError, match="2 s"):
        ease_in([], rest, slice(0, 4), fps)


def test_confusion_and_scale() -> None:
    c = confusion_matrix([0, 0, 1, 1, 2], [0, 1, 1, 1, 0], 4)
    assert c.tolist() == [[1, 1, 0, 0], [0, 2, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]]
    acc = per_class_accuracy(c)
    assert acc[:3].tolist() == [0.5, 1.0, 0.0] and np.isnan(acc[3])
    s = ActionScale.fit([np.array([[0.0, 1.0], [2.0, 1.0]])])
    assert s.mean.tolist() == [1.0, 1.0] and s.std.tolist() == [1.0, 0.01]
    assert window_features(np.zeros((2, 5, 3))).shape == (2, 18) and window_features(np.zeros((2, 5, 3)), "posture").shape == (2, 3)


# -- the classifier, trained on demonstrations ----------------------------------------------------------


def test_classifier_recognises_held_out_synthetic_demonstrations(demos) -> None:  # type: ignore[no-untyped-def]
    scale = ActionScale.fit([e.actions for e in demos.train])

    def data(eps):  # type: ignore[no-untyped-def]
        ws = [windows(scale(e.actions), 20, 5) for e in eps]
        return np.concatenate(ws), np.concatenate([np.full(len(w), e.mood) for w, e in zip(ws, eps)])

    w, y = data(demos.train)
    hw, hy = data(demos.held_out)  # other episodes (seed 1), never seen by the classifier
    assert set(hy.tolist()) == set(range(7))
    for kind in ("full", "posture"):
        acc = per_class_accuracy(confusion_matrix(hy, MoodClassifier(7, kind).fit(w, y).predict(hw), 7))
        assert acc.min() > 0.6, (kind, acc)  # chance: 1/7 = 14 %
        assert acc.mean() > 0.9, (kind, acc)


# -- roll-outs of the bundled checkpoint on the stand-in ------------------------------------------------


def test_rollout_records_actions_and_chunk_boundaries(description: RobotDescription, policy: ChunkPolicy) -> None:
    r = rollout(description, policy, "curious", 3.0, seed=0)
    assert r.actions.shape == (30, 38) and np.all(np.isfinite(r.actions))
    assert r.boundaries == [8, 16, 24]  # lock-step: Ta = 8 executed steps per chunk
    assert r.mouse is not None and r.mouse.shape == (30, 3) and np.all(np.isfinite(r.mouse))  # the condition, for demos along it
    assert np.ptp(r.mouse[:, :2], axis=0).max() > 0.01  # the mouse moves
    again = rollout(description, policy, "curious", 3.0, seed=0)
    assert np.allclose(r.actions, again.actions)  # same seed, same condition: same roll-out (diversity means something)
    other = rollout(description, policy, "curious", 3.0, seed=1000)
    assert diversity([r.actions, again.actions]) == pytest.approx(0.0, abs=1e-9)
    assert diversity([r.actions, other.actions]) > 0.01


def test_bundled_checkpoint_rollouts_metrics(description: RobotDescription, policy: ChunkPolicy, demos) -> None:  # type: ignore[no-untyped-def]
    ev = Evaluator(demos, EvalSettings(moods=MOODS, rollouts=1, seconds=5.0, cnn_epochs=3))
    m, rolls = ev.run(description, policy)
    assert len(rolls) == 7 and m["windows"] == 7 * 7
    for key in ("accuracy", "posture_accuracy", "coverage", "jerk", "boundary_step", "within_step", "boundary_ratio"):
        assert np.isfinite(m[key]), key
    assert sum(map(sum, m["confusion"]["rows_true_cols_predicted"])) == 49
    # Measured (issue #17's bundled clean-chunk transformer, 3 x 10 s roll-outs, mouse seed 1): on head and hands alone the
    # posture and full classifiers recognise the conditioned mood at 0.99 (chance 0.14), but the motion is still rougher
    # than the demonstrations' (head and hands jerk 3.7x, velocity energy above 2.5 Hz 4.6x), so the dynamics-only
    # recogniser calls every window "curious" (= chance).
    assert m["posture_accuracy"] > 2 * m["chance"]
    assert m["recognisers"]["logreg_posture_body"]["accuracy"] > 2 * m["chance"]
    assert m["body_jerk"] > m["demo_body_jerk"]  # honest: head and hands are rougher than the demonstrations'
    assert m["body_hf_share"] > m["demo_body_hf_share"]
    assert m["coverage"] > m["coverage_by_train_demos"]  # ... and cover the held-out demos worse than the training demos do
    # the demonstrator along the roll-outs' own mouse path: differently seeded demonstrations differ (a spread to compare to)
    assert m["demo_diversity"] is not None and m["demo_diversity"] > 0.05
    for g in ("body", "ears"):
        e = m["ease_in"][g]
        assert e["demo_first_fraction"] < 0.2 and e["demo_half_rise_s"] <= 1.5  # the demonstrations ease in from rest over ~1 s
        assert e["first_fraction"] is not None and e["half_rise_s"] is not None


def test_study_writes_each_cell_and_resumes(tmp_path: Path, description: RobotDescription, demos) -> None:  # type: ignore[no-untyped-def]
    ev = Evaluator(demos, EvalSettings(moods=("happy", "sad"), rollouts=2, seconds=2.0, cnn_epochs=1))
    work = tmp_path / "study"
    (first,) = run_study(ev, description, [1], [16], 3, work, 1)
    cell = work / "h1_tp16"
    assert {"plan.json", "last.pt", "train.json", "cell.json"} <= {p.name for p in cell.iterdir()}
    assert json.loads((cell / "cell.json").read_text()) == json.loads(json.dumps(first))
    assert first["steps"] == 3 and first["final_loss"] > 0 and first["final_val_loss"] > 0 and first["train_cpu_s"] >= 0
    m = first["metrics"]
    assert {f"{k}_{d}" for k in ("logreg_full", "logreg_posture", "logreg_dynamics", "cnn") for d in ("body", "all")} == set(
        m["recognisers"]
    )
    assert m["jerk_ratio"] > 0 and m["hf_ratio"] > 0 and m["boundary_ratio"] > 0 and m["body_jerk_ratio"] > 0

    # A second run over two cells: the finished one is read back (not trained, not rolled out again), the other is made.
    trained = {p: p.stat().st_mtime_ns for p in (cell / "last.pt", cell / "cell.json")}
    calls: list[dict[str, object]] = []
    rows = run_study(ev, description, [1], [16, 32], 3, work, 1, lambda d, t, **f: calls.append(f))
    assert {p: p.stat().st_mtime_ns for p in trained} == trained
    assert rows[0] == json.loads(json.dumps(first)) and {"cell": "H=1 Tp=16", "skipped": "finished before"} in calls
    assert (work / "h1_tp32" / "cell.json").exists() and rows[1]["horizon"] == 32

    # Killed after training, before its cell.json: only the evaluation runs again.
    (cell / "cell.json").unlink()
    run_study(ev, description, [1], [16], 3, work, 1)
    assert (cell / "last.pt").stat().st_mtime_ns == trained[cell / "last.pt"] and (cell / "cell.json").exists()
    # Killed during training (a checkpoint, no train.json): training resumes from the checkpoint.
    (cell / "cell.json").unlink()
    (cell / "train.json").unlink()
    (again,) = run_study(ev, description, [1], [16], 3, work, 1)
    assert again["steps"] == 3 and json.loads((cell / "train.json").read_text())["resumed"] is True

    table = study_table(rows)
    assert table.count("\n") == 3 and "| 1 | 32 | 3 |" in table and "CNN body / all" in table
    study_plot(rows, tmp_path / "study.png")
    assert (tmp_path / "study.png").read_bytes()[:4] == b"\x89PNG"

    with pytest.raises(PolicyError, match="planned for another study"):  # another budget in the same folder: refused
        run_study(ev, description, [1], [16], 4, work, 1)
    other = Evaluator(demos, EvalSettings(moods=("happy",), rollouts=1, seconds=2.0, cnn_epochs=1))
    with pytest.raises(PolicyError, match="evaluated with other settings"):
        run_study(other, description, [1], [16], 3, work, 1)


def test_learning_curve_is_the_cells_training(tmp_path: Path, description: RobotDescription, demos) -> None:  # type: ignore[no-untyped-def]
    ev = Evaluator(demos, EvalSettings(moods=("calm",), rollouts=1, seconds=2.0, cnn_epochs=1))
    work = tmp_path / "study"
    per_epoch = steps_per_epoch(demos.root, 2, 16, StudyRecipe().batch_size)
    steps = per_epoch + 3  # two epochs: a copy after the first, the last checkpoint
    c = learning_curve(ev, description, 2, 16, steps, 1, work, 1)
    assert [p["step"] for p in c["points"]] == [per_epoch, steps]
    assert [s for s, _ in c["val_losses"]] == [per_epoch, steps] and all(v > 0 for _, v in c["val_losses"])
    assert json.loads((work / "h2_tp16" / "curve.json").read_text())["points"] == json.loads(json.dumps(c["points"]))
    curve_plot([c], tmp_path / "curve.png")
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"
    ckpt = work / "h2_tp16" / "last.pt"
    stamp = ckpt.stat().st_mtime_ns
    (row,) = run_study(ev, description, [2], [16], steps, work, 1)  # the study evaluates the curve's model, trains nothing
    assert ckpt.stat().st_mtime_ns == stamp and row["steps"] == steps


# -- the command --------------------------------------------------------------------------------------


def test_evaluate_command(tmp_path: Path, demos) -> None:  # type: ignore[no-untyped-def]
    # --work: the module's synthetic demonstrations (generated once through the IK, ~2 min) instead of a second copy.
    out = tmp_path / "ev"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "evaluate",
            "--out",
            str(out),
            "--rollouts",
            "1",
            "--seconds",
            "3",
            "--work",
            str(demos.root.parent),
            "--cnn-epochs",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=1200,  # a hang guard only: a loaded 2-core machine takes minutes
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Recognisability" in (out / "report.md").read_text()
    m = json.loads((out / "metrics.json").read_text())
    assert m["demo_classifier"]["held_out_accuracy"] > 0.9 and set(m["rollouts"]["per_mood"]) == set(MOODS)
    assert set(m["rollouts"]["recognisers"]) == {
        f"{k}_{d}" for k in ("logreg_full", "logreg_posture", "logreg_dynamics", "cnn") for d in ("body", "all")
    }
    assert m["sampler"]["nfe"] == 10 and "cnn_body" in (out / "report.md").read_text()
    assert all((out / f).read_bytes()[:4] == b"\x89PNG" for f in ("recognisers.png", "spectrum.png"))


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--rollouts", "0"], "must be >= 1"),
        (["--seconds", "1"], "fewer than --window"),
        (["--moods", "joyful"], "--moods must be among"),
        (["--steps", "5"], "need --study"),
        (["--curve", "2"], "need --study"),
        (["--study", "--checkpoint", "x.pt"], "cannot be used with --study"),
        (["--study", "--horizons", "24"], "--horizons 16 or 32"),
        (["--sampler", "heun", "--nfe", "5"], "--nfe must be even"),
        (["--study", "--sampler", "midpoint"], "not --study"),
        (["--sampler", "rk4"], "invalid choice"),
    ],
)
def test_evaluate_flags_are_validated(tmp_path: Path, flags: list[str], message: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "evaluate", "--out", str(tmp_path), *flags], capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-1500:]
