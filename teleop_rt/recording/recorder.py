"""Demonstration recording at 10 Hz on the loop's clock.

:class:`Recorder` is driven from the control-loop thread once per tick
(:meth:`Recorder.observe`, via :class:`~teleop_rt.recording.source.RecordingSource`
or a direct call). It costs a few comparisons on most ticks: only when a
10 Hz slot is due does it take a :class:`TickSnapshot` (references to the
newest joint state, targets, operator sample, mouse pose: no copies, no
math) and hand it to the :class:`~teleop_rt.recording.writer.EpisodeWriter`'s
bounded queue. Forward kinematics and formatting happen on the writer
thread (:class:`RowBuilder`). The writer may also be a
:class:`~teleop_rt.recording.writer_link.WriterProcess` (the writer in a
process of its own): then the snapshot is serialised at the slot and the
row is built there, with the same :class:`RowBuilder`.

Resampling: slot ``k`` of an episode is due at ``t0 + k * 100 ms`` on the
loop clock (``t0`` = the tick the episode started on). The first tick at or
after a slot takes it, with the values current at that tick (zero-order
hold). A stall that skips whole slots repeats the snapshot for each missed
slot (counted in ``repeated_rows``), so ``timestamp = frame_index / fps``
holds exactly, as LeRobot expects; ``time.loop_ns`` keeps the real tick time.

Brackets: operator events ``episode_start`` / ``episode_stop`` (the authors'
``start_transmit`` / ``stop_transmit``, v1 ``episode`` messages), the v1
controller trigger (press starts, release stops, with hysteresis), or
:meth:`Recorder.start` / :meth:`Recorder.stop` (CLI). The label comes from
the event's mood, else the sample's mood (``ActionName``), else
``RecorderConfig.default_mood`` (``--mood``); with none, the start is refused
with a notice. Every start, stop and refusal is announced through
``on_change`` (a dict for ``OperatorLinkServer.publish_status``) so the
headset can flash its border.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from kinematics.description import RobotDescription
from kinematics.fk import ForwardKinematics
from kinematics.robot_interface import Expression, JointState
from kinematics.rotations import matrix_to_quaternion, quaternion_angle
from kinematics.targets import BodyTargets, EyeParams, Pose
from policy.dataset.features import MOODS, build_features, mood_index
from policy.dataset.targets import action_vector, pose_vector, task_vector
from teleop_rt.operator.sample import BLEND_SHAPES, ControllerInput, OperatorSample, TrackedPose
from teleop_rt.telemetry import LatestHops

if TYPE_CHECKING:
    from teleop_rt.recording.writer import EpisodeWriter
    from teleop_rt.recording.writer_link import WriterProcess

log = logging.getLogger(__name__)

IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


@dataclass(frozen=True)
class TickSnapshot:
    """What one row is made of: references taken on the loop thread, converted on the writer thread."""

    now_ns: int  # loop clock of the tick
    state: JointState | None
    targets: BodyTargets | None  # what the loop sends to IK this tick
    sample: OperatorSample | None  # the operator sample behind them
    target_pose: Pose | None = None  # the mouse, base frame
    expression: Expression | None = None  # eye parameters last shown
    latency: LatestHops | None = None  # the loop's newest per-hop latencies (None: not measured)


@dataclass(frozen=True)
class RecorderConfig:
    """Settings of :class:`Recorder`."""

    fps: int = 10
    default_mood: str | None = None  # the CLI's --mood: label when neither event nor sample has one
    trigger_brackets: bool = True  # v1: the controller trigger records while pressed
    trigger_hand: str = "right"
    trigger_press: float = 0.6
    trigger_release: float = 0.4


def _seconds(ns: int | None) -> float:
    return -1.0 if ns is None else ns / 1e9


def _tracked_pose(p: TrackedPose | None) -> np.ndarray:
    return IDENTITY_POSE.copy() if p is None else np.concatenate([p.position, p.orientation])


def _controller(c: ControllerInput | None) -> np.ndarray:
    if c is None:
        return np.concatenate([IDENTITY_POSE, [0.0, 0.0]])
    return np.concatenate([c.pose.position, c.pose.orientation, [c.trigger, c.grip]])


class RowBuilder:
    """Turns a :class:`TickSnapshot` into a dataset row (writer thread only: owns a ForwardKinematics)."""

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self.features = build_features(description.joint_names)
        self._fk = ForwardKinematics(description)
        self._ears = description.group_indices("ears")

    def row(self, snap: TickSnapshot) -> dict[str, Any]:
        d = self.description
        f = d.frames
        if snap.state is not None:
            q, qd = np.asarray(snap.state.position, float), np.asarray(snap.state.velocity, float)
        else:
            q, qd = d.rest.copy(), np.zeros(d.n_joints)
        self._fk.update(q)
        head_q = matrix_to_quaternion(self._fk.transform(f.head)[:3, :3])
        measured = {}
        for side in ("left", "right"):
            T = self._fk.transform(getattr(f, f"{side}_end_effector"))
            measured[side] = Pose.make(T[:3, 3], matrix_to_quaternion(T[:3, :3]), f"{side}_ee")
        t = snap.targets
        if snap.expression is not None:
            eyes = (snap.expression.left_eye, snap.expression.right_eye)
        elif t is not None:
            eyes = (t.left_eye, t.right_eye)
        else:
            eyes = (EyeParams(), EyeParams())
        ears = (float(q[self._ears[0]]), float(q[self._ears[1]]))
        obs = task_vector(head_q, measured["left"], measured["right"], ears, eyes[0], eyes[1])
        if t is not None:
            action, active = action_vector(t, measured["left"], measured["right"])
            mismatch = quaternion_angle(t.head_orientation, head_q)
        else:  # nothing commanded yet: the robot holds where it is
            action, active, mismatch = obs.copy(), np.array([False, False]), 0.0
        s = snap.sample
        face = s.face if s is not None else {}
        row: dict[str, Any] = {
            "observation.state": obs,
            "observation.joint_position": q,
            "observation.joint_velocity": qd,
            "observation.target_pose": IDENTITY_POSE if snap.target_pose is None else pose_vector(snap.target_pose),
            "observation.target_valid": snap.target_pose is not None,
            "action": action,
            "action.hand_active": active,
            "operator.head": _tracked_pose(s.head if s is not None else None),
            "operator.left_controller": _controller(s.left if s is not None else None),
            "operator.right_controller": _controller(s.right if s is not None else None),
            "operator.blend_shapes": [float(face.get(n, 0.0)) for n in BLEND_SHAPES],
            "operator.gaze": IDENTITY_POSE[3:] if s is None or s.gaze is None else s.gaze,
            "operator.target_object": _tracked_pose(s.target_object if s is not None else None),
            "operator.present": [
                s is not None and s.head.tracked,
                s is not None and s.left is not None,
                s is not None and s.right is not None,
                s is not None and s.left is not None and s.left.pose.tracked,
                s is not None and s.right is not None and s.right.pose.tracked,
                s is not None and s.gaze is not None,
                s is not None and len(face) == len(BLEND_SHAPES),
                s is not None and s.target_object is not None,
            ],
            "operator.mood_index": mood_index(s.mood) if s is not None else -1,
            "operator.seq": s.seq if s is not None else -1,
            "latency.sample_age_s": (snap.now_ns - s.receive_ns) / 1e9 if s is not None else -1.0,
            "latency.head_mismatch_rad": mismatch,
            "latency.arrival_to_command_s": _seconds(None if snap.latency is None else snap.latency.arrival_to_command_ns),
            "latency.command_to_state_s": _seconds(None if snap.latency is None else snap.latency.command_to_state_ns),
            "time.loop_ns": snap.now_ns,
            "time.sample_receive_ns": s.receive_ns if s is not None else -1,
            "time.sample_sent_ns": s.sent_ns if s is not None and s.sent_ns is not None else -1,
        }
        return row


class _PendingRow:
    """A queued snapshot; converted by the writer thread."""

    __slots__ = ("builder", "snap")

    def __init__(self, builder: RowBuilder, snap: TickSnapshot) -> None:
        self.builder = builder
        self.snap = snap

    def to_row(self) -> dict[str, Any]:
        return self.builder.row(self.snap)


StatusCallback = Callable[[dict[str, Any]], None]


class Recorder:
    """Brackets episodes and samples the loop at 10 Hz into an :class:`EpisodeWriter`."""

    def __init__(
        self,
        writer: EpisodeWriter | WriterProcess,
        description: RobotDescription,
        config: RecorderConfig | None = None,
        on_change: StatusCallback | None = None,
    ) -> None:
        self.writer = writer
        self.config = config or RecorderConfig()
        if self.config.default_mood is not None:
            mood_index(self.config.default_mood)  # refuse a bad --mood at once
        self.builder = RowBuilder(description)
        self.on_change = on_change
        self.period_ns = round(1e9 / self.config.fps)
        self._lock = threading.Lock()  # guards the pending request from another thread (CLI)
        self._request: tuple[str, str | None, str] | None = None  # ("start", mood, source) | ("stop", None, source)
        self._t0: int | None = None
        self._k = 0
        self._mood: str | None = None
        self._by: str | None = None
        self._trigger_down = False
        self.rows_queued = 0
        self.repeated_rows = 0
        self.refusals = 0
        self.notices: deque[dict[str, Any]] = deque(maxlen=32)

    # -- requests from any thread (CLI) -------------------------------------------

    def start(self, mood: str | None = None, source: str = "cli") -> None:
        """Ask to start an episode at the next tick.

        Raises:
            ValueError: unknown mood, or no mood and no ``default_mood``.
        """
        label = mood if mood is not None else self.config.default_mood
        if label is None:
            raise ValueError(f"cannot record without a mood: pass one of {', '.join(MOODS)}")
        mood_index(label)
        with self._lock:
            self._request = ("start", label.strip().lower(), source)

    def stop(self, source: str = "cli") -> None:
        """Ask to stop the running episode at the next tick."""
        with self._lock:
            self._request = ("stop", None, source)

    @property
    def recording(self) -> bool:
        return self._t0 is not None

    # -- the loop thread --------------------------------------------------------------

    def observe(
        self, now_ns: int, snapshot: Callable[[], TickSnapshot], sample: OperatorSample | None = None, events: Sequence[Any] = ()
    ) -> None:
        """Once per tick. ``snapshot`` is called only when a row is due. Never blocks."""
        with self._lock:
            request, self._request = self._request, None
        if self._t0 is not None and self.writer.failed is not None:  # the writer process died: the take is over
            self._lost(self.writer.failed)
        for event in events:
            kind = getattr(event, "kind", None)
            if kind == "episode_start":
                self._begin(now_ns, getattr(event, "mood", None) or (sample.mood if sample else None), "operator")
            elif kind == "episode_stop":
                self._end("operator")
        if self.config.trigger_brackets and sample is not None and sample.protocol == "v1":
            c = getattr(sample, self.config.trigger_hand)
            trigger = 0.0 if c is None else c.trigger
            if not self._trigger_down and trigger >= self.config.trigger_press:
                self._trigger_down = True
                if not self.recording:
                    self._begin(now_ns, sample.mood, "trigger")
            elif self._trigger_down and trigger <= self.config.trigger_release:
                self._trigger_down = False
                if self._by == "trigger":
                    self._end("trigger")
        if request is not None:
            if request[0] == "start":
                self._begin(now_ns, request[1], request[2])
            else:
                self._end(request[2])
        if self._t0 is None or now_ns < self._t0 + self._k * self.period_ns:
            return
        snap = snapshot()
        item = _PendingRow(self.builder, snap)
        first = True
        while now_ns >= self._t0 + self._k * self.period_ns:
            if not first:
                self.repeated_rows += 1
            if self.writer.put(item, repeated=not first):
                self.rows_queued += 1
            first = False
            self._k += 1

    def _begin(self, now_ns: int, mood: str | None, source: str) -> None:
        label = mood or self.config.default_mood
        if self.recording:
            self._end(source)  # a new start closes the running episode first
        try:
            rid = self.writer.begin(label, source=source) if label is not None else None
        except ValueError as exc:
            rid, why = None, str(exc)
        else:
            why = f"no mood: the operator sent none and no --mood was given (one of {', '.join(MOODS)})"
        if rid is None:
            self.refusals += 1
            log.warning("recording refused: %s", why)
            self._notify({"event": "refused", "reason": why})
            return
        self._t0, self._k, self._mood, self._by = now_ns, 0, label, source
        log.info("recording started: %s (%s, by %s)", rid, label, source)
        self._notify({"event": "started", "recording_id": rid, "mood": label})

    def _end(self, source: str) -> None:
        if not self.recording:
            return
        rid = self.writer.recording_id
        self.writer.end()
        rows = self._k
        self._t0, self._by = None, None
        log.info("recording stopped: %s (%d rows, by %s)", rid, rows, source)
        self._notify({"event": "stopped", "recording_id": rid, "mood": self._mood, "rows": rows})

    def _lost(self, why: str) -> None:
        """The writer is gone mid-take: stop without an ``end`` (its journal is recovered at the next start)."""
        rid, rows = self.writer.recording_id, self._k
        self.writer.end()  # the link only forgets the take: nobody is there to hear an end
        self._t0, self._by = None, None
        log.error("recording stopped: %s (%d rows): %s", rid, rows, why)
        self._notify({"event": "stopped", "recording_id": rid, "mood": self._mood, "rows": rows, "reason": why})

    def _notify(self, notice: dict[str, Any]) -> None:
        self.notices.append(notice)
        if self.on_change is not None:
            self.on_change({"recording": self.status(), "recording_event": notice})

    def status(self) -> dict[str, Any]:
        """The ``recording`` block of the headset's status message."""
        ws = self.writer.status()
        block = {
            "active": self.recording,
            "mood": self._mood if self.recording else None,
            "rows": self._k if self.recording else 0,
            "elapsed_s": round(self._k / self.config.fps, 1) if self.recording else 0.0,
            "episodes": ws["episodes"],
            "overflows": ws["overflows"],
            "rejected_rows": ws["rejected_rows"],
            "repeated_rows": self.repeated_rows,
            "pending_commits": ws["pending_commits"],
            # None, or why the disk refuses the journal / the commit (retried), or why the writer process is gone (docs/dataset.md)
            "error": ws["error"],
        }
        if "process" in ws:  # the writer process's own view: alive, exit code, messages refused on its key
            block["writer_process"] = ws["process"]
        return block
