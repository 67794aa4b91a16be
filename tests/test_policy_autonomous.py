"""Autonomous mode: the bundled policy drives the lock-step stand-in through the normal control loop (issue #7)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kinematics.description import RobotDescription  # noqa: E402
from kinematics.ik import WholeBodyIK, hand_pose_of  # noqa: E402
from kinematics.rotations import quaternion_angle  # noqa: E402
from kinematics.targets import BodyTargets  # noqa: E402
from policy.flow.bundle import bundled_checkpoint  # noqa: E402
from policy.flow.errors import UnknownMoodError  # noqa: E402
from policy.flow.inference import ChunkPolicy  # noqa: E402
from sim_backend import SimBackend  # noqa: E402
from teleop_rt.loop import ControlLoop, LoopConfig  # noqa: E402
from teleop_rt.loop_factory import build_loop  # noqa: E402
from teleop_rt.operator.legacy import legacy_frame_of  # noqa: E402
from teleop_rt.policy_source import PolicySource, PolicySourceConfig  # noqa: E402
from teleop_rt.supervisor import Mode  # noqa: E402
from teleop_rt.timing import SyntheticClock  # noqa: E402

RATE = 120.0
PERIOD_NS = round(1e9 / RATE)
START_NS = 5_000_000_000
LOCKSTEP = PolicySourceConfig(threaded=False, seed=0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # every test here on one torch thread (the project's CPU setting)


def source_of(
    description: RobotDescription, backend: SimBackend, policy: ChunkPolicy, mood: str, config: PolicySourceConfig = LOCKSTEP
) -> PolicySource:
    from policy.flow.inference import AsyncChunker

    chunker = AsyncChunker(policy, mood, lead=config.lead, blend=config.blend, seed=config.seed, threaded=config.threaded)
    return PolicySource(description, backend, chunker, config)


def run_loop(loop: ControlLoop, backend: SimBackend, clock: SyntheticClock, ticks: int, after_tick=None) -> list[Mode]:
    modes = []
    for _ in range(ticks):
        modes.append(loop.tick(clock.t_ns).mode)
        if after_tick is not None:
            after_tick()
        backend.step(1.0 / RATE)
        clock.t_ns += PERIOD_NS
    return modes


def test_the_bundled_checkpoint_is_small_and_loads(policy: ChunkPolicy) -> None:
    assert bundled_checkpoint().stat().st_size < 10 * 2**20
    assert policy.config.horizon == 16 and policy.config.n_action_steps == 8


def test_policy_drives_the_lockstep_stand_in_within_limits(description: RobotDescription, backend: SimBackend, policy: ChunkPolicy) -> None:
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    source = source_of(description, backend, policy, "curious")
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE), clock=clock)
    neck = [description.index(n) for n in description.joint_names if n.startswith("neck")]
    q0 = backend.read_state().position.copy()
    heads = []

    def check() -> None:
        cmd = loop.last_command
        assert cmd is not None and description.within_limits(cmd.position)
        assert np.all(np.abs(cmd.velocity) <= description.velocity + 1e-9)
        if source.latest_targets is not None:
            heads.append(source.latest_targets.head_orientation)

    modes = run_loop(loop, backend, clock, 360, check)  # 3 s: 30 policy steps, several chunks
    assert all(m is Mode.ACTIVE for m in modes)
    assert loop.counters.engagements == 1 and loop.supervisor.holds == 0
    assert source.steps == 30 and source.error is None
    assert source.chunker.chunks >= 4  # type: ignore[attr-defined]
    assert max(quaternion_angle(heads[0], h) for h in heads) > np.radians(2)  # the policy turns the head
    assert np.max(np.abs(backend.read_state().position[neck] - q0[neck])) > np.radians(1)  # and the neck follows


def targets_of(
    description: RobotDescription, backend: SimBackend, policy: ChunkPolicy, mood: str, steps: int, switch: tuple[int, str] | None = None
) -> list[BodyTargets]:
    source = source_of(description, backend, policy, mood, PolicySourceConfig(threaded=False, seed=0, interpolate=False))
    out = []
    for k in range(steps):
        if switch is not None and k == switch[0]:
            source.set_mood(switch[1])
        update = source.poll(START_NS + k * 100_000_000)
        assert update.targets is not None and update.sample_ns == START_NS + k * 100_000_000
        assert update.engage_requested  # asked on every step until a loop engages (anchor), so a fault at start-up does not lose it
        out.append(update.targets)
    source.anchor({})
    assert not source.poll(START_NS + steps * 100_000_000).engage_requested
    return out


def _diff(a: BodyTargets, b: BodyTargets) -> float:
    assert a.left_hand is not None and b.left_hand is not None and a.right_hand is not None and b.right_hand is not None
    return float(
        quaternion_angle(a.head_orientation, b.head_orientation)
        + np.linalg.norm(a.left_hand.position - b.left_hand.position)
        + np.linalg.norm(a.right_hand.position - b.right_hand.position)
        + np.abs(a.left_eye.as_array() - b.left_eye.as_array()).sum()
    )


def test_changing_the_mood_changes_the_targets(description: RobotDescription, backend: SimBackend, policy: ChunkPolicy) -> None:
    curious = targets_of(description, backend, policy, "curious", 20)
    again = targets_of(description, backend, policy, "curious", 20)
    assert max(_diff(a, b) for a, b in zip(curious, again)) < 1e-9  # deterministic for a seed: the comparison means something
    fear = targets_of(description, backend, policy, "fear", 20)
    assert np.mean([_diff(a, b) for a, b in zip(curious, fear)]) > 0.05
    # Live switch at step 2: the current chunk plays on, the next requested chunk (at step Ta - lead = 6) is fear's.
    live = targets_of(description, backend, policy, "curious", 20, switch=(2, "fear"))
    assert max(_diff(a, b) for a, b in zip(curious[:8], live[:8])) < 1e-9
    assert np.mean([_diff(a, b) for a, b in zip(curious[10:], live[10:])]) > 0.05


def test_an_unknown_mood_is_refused(description: RobotDescription, backend: SimBackend, policy: ChunkPolicy) -> None:
    source = source_of(description, backend, policy, "calm")
    for bad in ("joyful", "", None):
        with pytest.raises(UnknownMoodError, match="calm, angry, sad, happy, curious, fear, bored"):
            source.set_mood(bad)  # type: ignore[arg-type]
    assert source.mood == "calm"
    source.set_mood("Happy")  # labels are case-insensitive, like the authors' ActionName
    assert source.mood == "happy"
    with pytest.raises(UnknownMoodError):
        PolicySource.from_checkpoint(description, backend, bundled_checkpoint(), "joyful", LOCKSTEP)


class StallingChunker:
    """Delivers ``good`` steps, then blocks its caller (a policy that fell behind) until released."""

    def __init__(self, first: BodyTargets, good: int) -> None:
        self.mood, self.first, self.good, self.calls = "calm", first, good, 0
        self.release = threading.Event()

    def set_mood(self, mood: str) -> None:
        self.mood = mood

    def next(self, state: object, target: object, stamp_ns: int = 0) -> BodyTargets:
        self.calls += 1
        if self.calls > self.good:
            self.release.wait()
        return self.first

    def close(self) -> None:
        self.release.set()


def test_a_stalled_policy_makes_the_loop_hold(description: RobotDescription, backend: SimBackend) -> None:
    ik = WholeBodyIK(description)
    rest = BodyTargets(
        head_orientation=np.array([0.0, 0.0, 0.0, 1.0]), left_hand=hand_pose_of(ik, "left"), right_hand=hand_pose_of(ik, "right")
    )
    chunker = StallingChunker(rest, good=5)
    source = PolicySource(description, backend, chunker, PolicySourceConfig(threaded=True)).start()  # steps on the worker thread
    clock = SyntheticClock(start_ns=START_NS, read_ns=1)
    loop = build_loop(description, backend, source, LoopConfig(rate_hz=RATE), clock=clock)
    try:
        # Lock-step: after each tick give the worker its step (a stalled one times out at once).
        modes = run_loop(loop, backend, clock, 240, lambda: source.wait_idle(0.5 if chunker.calls < chunker.good else 0.001))
        published = source.steps
    finally:
        chunker.release.set()
        source.close()
    first_active = modes.index(Mode.ACTIVE)
    assert first_active <= 1  # the first step engages once it is published
    hold = modes.index(Mode.HOLD)
    # Step 4 (the last delivered) is due at 400 ms; stale after 250 ms more: the hold comes at ~650 ms, not before.
    assert hold * PERIOD_NS > 400_000_000 + 250_000_000 - PERIOD_NS
    assert all(m is Mode.HOLD for m in modes[hold:])  # a stuck policy never re-engages by itself
    assert loop.supervisor.holds == 1 and published == 5
    assert source.skipped > 0  # due steps were not queued behind the stuck one


def test_the_autonomous_frame_for_the_authors_app(description: RobotDescription, backend: SimBackend, policy: ChunkPolicy) -> None:
    t = targets_of(description, backend, policy, "happy", 1)[0]
    frame = legacy_frame_of(t, "happy")
    assert set(frame) == {"Head", "Eye", "LeftHand", "RightHand", "FacialExpression", "ActionName"}
    assert all(0.0 <= v <= 1.0 for v in frame["FacialExpression"].values())
    json.dumps(frame, allow_nan=False)


def test_demo_autonomous_runs_as_a_command(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "demo",
            "--autonomous",
            "--mood",
            "curious",
            "--duration",
            "3",
            "--no-video",
            "--out",
            str(tmp_path),
            "--no-realtime",
            "--floor-s",  # no machine-floor or IK probes before the run (tests/test_cli_runtime.py runs them)
            "0",
            "--ik-probe-ticks",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=600,  # a hang guard
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    counts = json.loads((tmp_path / "summary.json").read_text())["counts"]
    # Engaged at least once (a late policy step on a loaded machine may hold it and engage again: safety, not a fault).
    assert counts["mood"] == "curious" and counts["engagements"] >= 1 and counts["policy_error"] is None
    assert counts["policy_steps"] > 0 and counts["robot_frames_received"] > 0  # the passive app saw the virtual robot's frames
    bad = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "autonomous", "--mood", "joyful", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "--mood must be one of" in bad.stderr and "Traceback" not in bad.stderr
