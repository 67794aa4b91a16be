"""Replay of a recorded episode's actions through the normal control loop.

The ``action`` rows become :class:`~kinematics.targets.BodyTargets`
(:func:`policy.dataset.targets.targets_from_action`) played by a
:class:`~teleop_rt.sources.ReplaySource` at the dataset's rate into a
:class:`~teleop_rt.loop.ControlLoop`: IK, smoothing, supervisor, backend,
exactly as teleoperation drives them. On the stand-in in lock-step (fast,
deterministic: the default) or in real time on any connected backend.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.robot_interface import BackendError, RobotBackend
from kinematics.rotations import matrix_to_quaternion, quaternion_angle
from kinematics.support.progress import ProgressCallback, no_progress
from kinematics.targets import BodyTargets
from policy.dataset.lerobot import LeRobotReader
from policy.dataset.targets import targets_from_action
from teleop_rt.loop import ControlLoop, LoopConfig
from teleop_rt.loop_factory import build_loop
from teleop_rt.sources import ReplaySource, SourceUpdate
from teleop_rt.timing import SyntheticClock


def dataset_fps(reader: LeRobotReader) -> float:
    """The dataset's frame rate [Hz] (``fps`` of meta/info.json; the reader refused a dataset without a usable one)."""
    return float(reader.fps)


def episode_targets(reader: LeRobotReader, episode_index: int) -> list[BodyTargets]:
    """The episode's actions as targets, ``stamp_ns`` = frame time since the episode start."""
    period = 1e9 / dataset_fps(reader)
    arr = reader.episode_arrays(episode_index)
    active = arr.get("action.hand_active", np.ones((len(arr["action"]), 2), dtype=bool))
    return [targets_from_action(a, h, stamp_ns=int(round(k * period))) for k, (a, h) in enumerate(zip(arr["action"], active))]


class DatasetReplaySource(ReplaySource):
    """:class:`ReplaySource` with a staleness bound of three frame periods (10 Hz rows would sit at the loop's 100 ms bound)."""

    def __init__(self, targets: list[BodyTargets], start_ns: int, fps: float) -> None:
        super().__init__(targets, start_ns)
        self._stale = 3.0 / fps

    def poll(self, now_ns: int) -> SourceUpdate:
        return replace(super().poll(now_ns), stale_after_s=self._stale)


@dataclass(frozen=True)
class ReplayResult:
    """How the replay went."""

    frames: int
    ticks: int
    head_error_rad: list[float]  # per frame: commanded head vs measured head at the next frame's time
    ik_failures: int

    @property
    def head_error_median_deg(self) -> float:
        return math.degrees(float(np.median(self.head_error_rad))) if self.head_error_rad else 0.0


def replay_lockstep(
    root: Path,
    episode_index: int,
    description: RobotDescription,
    rate_hz: float = 120.0,
    settle_s: float = 0.5,
    progress: ProgressCallback = no_progress,
) -> ReplayResult:
    """Replay an episode on the in-process MuJoCo stand-in, stepped tick by tick; ``progress(tick, ticks)`` every 60 ticks.

    Raises:
        DatasetError: the dataset cannot be opened (:class:`LeRobotReader`: e.g. no usable ``fps``).
    """
    from sim_backend import SimBackend, SimConfig

    reader = LeRobotReader(root)
    targets = episode_targets(reader, episode_index)
    fps = dataset_fps(reader)
    start_ns = 5_000_000_000
    period_ns = round(1e9 / rate_hz)
    clock = SyntheticClock(start_ns=start_ns, read_ns=1)
    fk = ForwardKinematics(description)
    errors = []
    with SimBackend(description, SimConfig(realtime=False)) as backend:
        loop = build_loop(description, backend, DatasetReplaySource(targets, start_ns, fps), LoopConfig(rate_hz=rate_hz), clock=clock)
        frame_ns = 1e9 / fps
        n_ticks = int((len(targets) * frame_ns / 1e9 + settle_s) * rate_hz)
        next_frame = 1
        for i in range(n_ticks):
            if i % 60 == 0:
                progress(i, n_ticks)
            now = clock.t_ns
            loop.tick(now)
            state = backend.step(1.0 / rate_hz)
            clock.t_ns += period_ns
            while next_frame <= len(targets) and clock.t_ns >= start_ns + next_frame * frame_ns:
                R = fk.frame_transform(state.position, description.frames.head)[:3, :3]
                errors.append(quaternion_angle(targets[next_frame - 1].head_orientation, matrix_to_quaternion(R)))
                next_frame += 1
        progress(n_ticks, n_ticks)
    return ReplayResult(frames=len(targets), ticks=n_ticks, head_error_rad=errors, ik_failures=loop.counters.ik_failures)


def replay_realtime(
    root: Path,
    episode_index: int,
    description: RobotDescription,
    backend: RobotBackend,
    config: LoopConfig | None = None,
    progress: ProgressCallback = no_progress,
) -> ControlLoop:
    """Replay on a connected backend in real time (the loop thread is the caller's); returns the loop after it finished.

    ``progress(tick, ticks)`` twice a second from a watcher thread (it only reads the loop's tick count).

    Raises:
        DatasetError: the dataset cannot be opened (:class:`LeRobotReader`: e.g. no usable ``fps``).
        BackendError: the backend has no state or a dead component after 10 s.
    """
    import time

    reader = LeRobotReader(root)
    targets = episode_targets(reader, episode_index)
    fps = dataset_fps(reader)
    # Drivers over Zenoh take a moment to be seen: replaying into a faulted backend would hold throughout.
    deadline = time.monotonic() + 10.0
    while not (backend.read_state() is not None and all(h.alive for h in backend.health())):
        if time.monotonic() > deadline:
            dead = [h.name for h in backend.health() if not h.alive]
            raise BackendError(f"backend not ready after 10 s (state: {backend.read_state() is not None}, dead: {dead})")
        time.sleep(0.02)
    start = time.monotonic_ns() + 200_000_000
    loop = build_loop(description, backend, DatasetReplaySource(targets, start, fps), config or LoopConfig(realtime=False))
    duration = (start - time.monotonic_ns()) / 1e9 + len(targets) / fps + 0.5
    ticks = max(1, round(duration * loop.config.rate_hz))
    finished = threading.Event()

    def watch() -> None:
        while not finished.wait(0.5):
            progress(min(loop.counters.ticks, ticks), ticks)

    watcher = threading.Thread(target=watch, name="replay-progress", daemon=True)
    watcher.start()
    try:
        loop.run(duration_s=duration)
    finally:
        finished.set()
        watcher.join()
    progress(ticks, ticks)
    return loop
