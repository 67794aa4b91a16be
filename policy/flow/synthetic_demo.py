"""The synthetic demonstrator: SYNTHETIC LeRobot episodes of the seven emotions reacting to a moving mouse.

**Synthetic, not human data.** Hand-written, kinematic motion styles that stand
in for teleoperated demonstrations so the whole policy pipeline (dataset ->
training -> inference) runs and is tested without a headset. They are
caricatures chosen to be distinct and varied, not a model of how people
express emotions; a policy trained on them is a pipeline check, not a result.

What it writes (the layout of ``docs/dataset.md``, via
:class:`~policy.dataset.lerobot.LeRobotWriter`, source ``"synthetic"``):

Every frame is what the robot on the MuJoCo stand-in would produce (issue #7: the old demonstrator's hand frames were
~90 deg off the robot's FK frames, its head never at rest and its mouse 2 cm too high, so closed-loop roll-outs started
5.6 std outside the demonstrations; ``tests/test_policy_synthetic_demo.py`` checks the stand-in's rest observation):

* the mouse: a seeded kinematic path on the stand-in's table top (its bounds, 6 cm edge margin, height 0.75 m:
  :data:`STANDIN_TABLE_HEIGHT` etc., restated from ``sim_backend`` which ``policy`` must not import, checked by the
  test); waypoints, smooth cosine-eased moves at 0.08-0.25 m/s (the stand-in's top speed), pauses that keep the
  heading; :func:`mouse_path` makes one, or pass positions in (``mouse=``);
* ``action``: the style's targets (robot base frame), relative to the robot's own rest frames (:class:`Rig`, FK of
  ``description.rest``): head orientation ``rpy @ R_head_rest`` (looking at / away from the mouse from the head
  frame's origin), hands as offsets from the rest end-effector positions, their orientations the rest end-effector
  frames pitched about the base y axis, ears, eyes; every episode starts at the rest pose and eases into the style
  over :data:`RAMP_S` (the robot is at rest when a recording starts, and so is the stand-in when a roll-out starts);
* ``observation.state`` / ``observation.joint_position`` / ``observation.joint_velocity``: the targets executed by
  :func:`execute`: the runtime's own :class:`~kinematics.ik.WholeBodyIK` and
  :class:`~kinematics.smoothing.JointSmoother` at the loop's 120 Hz, in lock-step, from the rest pose, targets
  interpolated between the 10 Hz frames as :class:`teleop_rt.policy_source.PolicySource` does; the state is the
  recorder's layout of the reached joints (FK of the head frame and both end-effectors, ears, last eyes), as a real
  recording's would be (no physics: the smoothed command stands for the measured joints);
* ``operator.*``: plausible values derived from the targets (head, hands as
  controllers, eyes as blend-shapes, the mouse as target object).

Styles (each episode draws its own amplitudes, rates, phases, preferred hand):
fear withdraws (hands pulled back up in front of the chest, head turned away
and back, wide eyes watching, trembling, ears flat), curious approaches and
pokes (the nearer hand reaches above the mouse and dips, head tilts,
ears forward), angry lunges (fast hand jabs at the mouse, glaring narrowed
slanted eyes, ears back), sad droops (head down, hands low, eyes half closed,
ears down), bored looks away (slow, head away with rare glances, sleepy eyes),
happy bounces (periodic bobbing of head and hands, smiling lower lids, ear
wiggle), calm follows gently (smooth head tracking, relaxed eyes, breathing).

Run: ``python -m policy.flow.synthetic_demo OUT_DIR [--episodes-per-mood N] [--seconds S] [--seed K]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.description import RobotDescription
from kinematics.rotations import matrix_to_quaternion, quaternion_slerp, rpy_to_matrix
from kinematics.support.progress import ProgressCallback, no_progress
from policy.dataset.features import FPS, MOODS, build_features
from policy.dataset.lerobot import EpisodeMeta, LeRobotWriter

FloatArray = NDArray[np.float64]

# The MuJoCo stand-in's table and mouse (``sim_backend.SceneConfig`` / ``MouseConfig``; ``policy`` must not import
# ``sim_backend``, so they are restated here and ``tests/test_policy_synthetic_demo.py`` checks them against it):
# table centre (0.75, 0) m, 0.6 x 1.0 m, top at 0.75 m (the mouse's origin), 6 cm kept free along the edges.
STANDIN_TABLE_CENTER = (0.75, 0.0)
STANDIN_TABLE_SIZE = (0.6, 1.0)
STANDIN_TABLE_HEIGHT = 0.75
STANDIN_MOUSE_MARGIN = 0.06
STANDIN_MOUSE_MAX_SPEED = 0.25  # [m/s]
TABLE_X = (
    STANDIN_TABLE_CENTER[0] - STANDIN_TABLE_SIZE[0] / 2 + STANDIN_MOUSE_MARGIN,
    STANDIN_TABLE_CENTER[0] + STANDIN_TABLE_SIZE[0] / 2 - STANDIN_MOUSE_MARGIN,
)
TABLE_Y = (
    STANDIN_TABLE_CENTER[1] - STANDIN_TABLE_SIZE[1] / 2 + STANDIN_MOUSE_MARGIN,
    STANDIN_TABLE_CENTER[1] + STANDIN_TABLE_SIZE[1] / 2 - STANDIN_MOUSE_MARGIN,
)
TABLE_Z = STANDIN_TABLE_HEIGHT  # [m] mouse origin height (on the table top, as on the stand-in)
HAND_BOX = ((0.2, 0.85), (-0.6, 0.6), (0.78, 1.33))
RAMP_S = 1.0  # [s] every episode starts at the rest pose and eases into the style over this long
LOOP_HZ = 120.0  # the control loop's rate: IK + smoother ticks per second when executing the targets


@dataclass(frozen=True)
class Rig:
    """The robot's own frames at its rest pose (FK of ``description.rest``), the reference of every style's targets."""

    head_position: FloatArray  # (3,) head frame origin [m] (look-at geometry)
    head_rotation: FloatArray  # (3, 3) R_base_head at rest
    left: FloatArray  # (3,) left end-effector position at rest [m]
    right: FloatArray
    left_rotation: FloatArray  # (3, 3) R_base_left_ee at rest
    right_rotation: FloatArray

    @classmethod
    def of(cls, description: RobotDescription) -> Rig:
        from kinematics.fk import ForwardKinematics

        fk = ForwardKinematics(description)
        fk.update(description.rest)
        f = description.frames
        H, L, R = (fk.transform(n) for n in (f.head, f.left_end_effector, f.right_end_effector))
        return cls(H[:3, 3].copy(), H[:3, :3].copy(), L[:3, 3].copy(), R[:3, 3].copy(), L[:3, :3].copy(), R[:3, :3].copy())


def default_rig() -> Rig:
    from kinematics.description import load_description

    return Rig.of(load_description())


def mouse_path(n: int, rng: np.random.Generator, fps: int = FPS) -> FloatArray:
    """(n, 7) mouse poses (position + yaw quaternion) on the table: eased waypoint moves with pauses."""
    out = np.empty((n, 3))
    pos = np.array([rng.uniform(*TABLE_X), rng.uniform(*TABLE_Y)])
    k = 0
    while k < n:
        if rng.random() < 0.25:  # pause
            m = int(rng.uniform(0.5, 2.5) * fps)
            seg = np.repeat(pos[None], m, axis=0)
        else:
            goal = np.array([rng.uniform(*TABLE_X), rng.uniform(*TABLE_Y)])
            dist = float(np.linalg.norm(goal - pos))
            m = max(2, int(dist / rng.uniform(0.08, 0.25) * fps))
            s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, m + 1) / m)
            seg = pos[None] + s[:, None] * (goal - pos)[None]
            pos = goal
        take = min(m, n - k)
        out[k : k + take, :2] = seg[:take]
        k += take
    out[:, 2] = TABLE_Z
    vel = np.gradient(out[:, :2], axis=0)
    moving = np.hypot(vel[:, 0], vel[:, 1]) > 1e-6
    raw = np.arctan2(vel[:, 1], vel[:, 0])
    yaw = np.empty(n)  # the heading is kept through a pause (as the stand-in's mouse keeps it)
    last = float(raw[np.argmax(moving)]) if moving.any() else 0.0
    for k in range(n):
        last = float(raw[k]) if moving[k] else last
        yaw[k] = last
    half = np.unwrap(yaw) / 2
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1)
    return np.concatenate([out, quat], axis=1)


def _lowpass(x: FloatArray, alpha: float) -> FloatArray:
    y = np.empty_like(x)
    y[0] = x[0]
    for k in range(1, len(x)):
        y[k] = y[k - 1] + alpha * (x[k] - y[k - 1])
    return y


def _pulse(t: FloatArray, period: float, phase: float, rise: float, hold: float, fall: float) -> FloatArray:
    """Periodic 0..1 profile: quick rise, hold, slower return (a jab or a poke)."""
    u = np.mod(t + phase, period)
    y = np.zeros_like(t)
    r = u < rise
    y[r] = np.sin(0.5 * np.pi * u[r] / rise)
    h = (u >= rise) & (u < rise + hold)
    y[h] = 1.0
    f = (u >= rise + hold) & (u < rise + hold + fall)
    y[f] = 0.5 + 0.5 * np.cos(np.pi * (u[f] - rise - hold) / fall)
    return y


#: How the lids follow a mood's expression signal (``expr``, 0..1): added (upper_lid, lower_lid, rotation, scale) at full
#: expression (happy: smiling eyes squint at the top of a bounce; angry: narrowed at a jab; fear: wide as the mouse
#: comes near; curious: opening at a poke; bored: waking up for a glance; calm / sad: with the breath / the head's sway).
FACE_GAINS: dict[str, tuple[float, float, float, float]] = {
    "calm": (0.05, 0.05, 0.0, -0.08),
    "angry": (-0.25, 0.1, -0.2, -0.2),
    "sad": (-0.15, 0.05, 0.1, -0.1),
    "happy": (0.05, 0.15, -0.05, -0.15),
    "curious": (0.12, -0.05, 0.1, 0.15),
    "fear": (0.15, 0.0, 0.1, 0.15),
    "bored": (0.3, 0.0, 0.0, 0.3),
}
FACE_DRIFT = (0.04, 0.04, 0.05, 0.03)  # std of the slow wandering of (upper_lid, lower_lid, rotation, scale)


def _drift(n: int, rng: np.random.Generator) -> FloatArray:
    """(n, 4) slow wandering of the lid parameters (low-passed noise, ~0.3 Hz), std :data:`FACE_DRIFT`."""
    raw = np.stack([_lowpass(rng.normal(0, 1, n), 0.15) for _ in FACE_DRIFT], axis=1)
    return raw / max(float(raw.std()), 1e-9) * np.asarray(FACE_DRIFT)


def _saccades(gx: FloatArray, gy: FloatArray, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """The gaze as a person's: it holds a fixation and jumps to the target when off by > 0.12, plus rare micro-saccades."""
    out_x, out_y = np.empty_like(gx), np.empty_like(gy)
    fx, fy = float(gx[0]), float(gy[0])
    for k in range(len(gx)):
        if math.hypot(gx[k] - fx, gy[k] - fy) > 0.12:
            fx, fy = float(gx[k]), float(gy[k])
        elif rng.random() < 0.08:  # ~0.8 a second at 10 Hz
            fx, fy = fx + rng.normal(0, 0.03), fy + rng.normal(0, 0.03)
        out_x[k], out_y[k] = fx, fy
    return np.clip(out_x, -1, 1), np.clip(out_y, -1, 1)


def demonstrate(mood: str, mouse: FloatArray, rng: np.random.Generator, fps: int = FPS, rig: Rig | None = None) -> FloatArray:
    """(n, 32) ``action`` rows of one synthetic episode of ``mood`` reacting to ``mouse`` (n, >=3 positions).

    Targets are relative to the robot's rest frames ``rig`` (default: the bundled description's): hand positions are
    offsets from the rest end-effector positions, hand orientations the rest end-effector frames pitched about the
    base y axis, the head orientation ``rpy @ R_head_rest``. The first :data:`RAMP_S` ease from the rest pose.

    Raises:
        ValueError: an unknown mood.
    """
    if mood not in MOODS:
        raise ValueError(f"unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
    rig = rig or default_rig()
    left_rest, right_rest = rig.left, rig.right
    head_pos = rig.head_position
    mp = np.asarray(mouse, dtype=np.float64)[:, :3]
    n = len(mp)
    t = np.arange(n) / fps
    amp = rng.uniform(0.8, 1.2)
    rate = rng.uniform(0.85, 1.15)
    phase = rng.uniform(0, 10)
    d = mp - head_pos
    look_yaw = np.arctan2(d[:, 1], d[:, 0])
    look_pitch = np.arctan2(-d[:, 2], np.hypot(d[:, 0], d[:, 1]))  # > 0: looking down
    head_pitch = 0.7 * look_pitch  # the head turns part of the way down, the eyes the rest
    side = np.where(mp[:, 1] >= 0, 1.0, -1.0)  # +1: mouse on the left
    dist = np.hypot(mp[:, 0] - 0.3, mp[:, 1])
    yaw = np.zeros(n)
    pitch = np.zeros(n)
    roll = np.zeros(n)
    left = np.repeat(left_rest[None], n, axis=0)
    right = np.repeat(right_rest[None], n, axis=0)
    hand_pitch = np.zeros((n, 2))
    ears = np.zeros((n, 2))
    eye = np.zeros((n, 6))  # upper_lid, lower_lid, rotation, scale, gaze_x, gaze_y
    blink_rate = 0.25
    noise = rng.normal(0, 1, (n, 3))
    # The face's own variation draws from its own generator (seeded by a value already drawn), so the body targets and
    # every later draw of ``rng`` (the next episodes' mouse paths and styles) are those of the issue #7 demonstrator.
    face_rng = np.random.default_rng(int(phase * 1e9))
    expr = np.zeros(n)  # 0..1: how strongly the mood's expression shows at each frame (lids follow it, see FACE_GAINS)

    if mood == "calm":
        yaw = _lowpass(look_yaw, 0.12 * rate)
        pitch = _lowpass(head_pitch, 0.12 * rate)
        breath = 0.012 * amp * np.sin(2 * np.pi * 0.25 * rate * t + phase)
        left[:, 2] += breath
        right[:, 2] += breath
        ears[:] = 0.1 * amp
        eye[:] = [-0.1, 0.1, 0.0, 0.9, 0, 0]
        expr = 0.5 + 0.5 * np.sin(2 * np.pi * 0.25 * rate * t + phase)  # with the breath
    elif mood == "happy":
        f = 1.2 * rate
        bob = np.abs(np.sin(np.pi * f * t + phase))
        yaw = _lowpass(look_yaw, 0.3)
        pitch = _lowpass(head_pitch, 0.3) - 0.15 * amp * bob + 0.05
        roll = 0.12 * amp * np.sin(np.pi * f * t / 2 + phase)
        left[:, 2] += 0.07 * amp * bob
        right[:, 2] += 0.07 * amp * bob
        left[:, 1] += 0.04 * amp * np.sin(2 * np.pi * 0.5 * f * t)
        right[:, 1] -= 0.04 * amp * np.sin(2 * np.pi * 0.5 * f * t)
        ears[:, 0] = 0.45 + 0.25 * amp * np.sin(2 * np.pi * f * t + phase)
        ears[:, 1] = 0.45 - 0.25 * amp * np.sin(2 * np.pi * f * t + phase)
        eye[:] = [-0.05, 0.6, -0.1, 0.7, 0, 0]
        eye[:, 1] += 0.1 * amp * bob
        expr = bob
    elif mood == "sad":
        yaw = _lowpass(0.3 * look_yaw, 0.04 * rate) + 0.05 * np.sin(2 * np.pi * 0.1 * t + phase)
        pitch = 0.72 + 0.08 * amp + 0.04 * np.sin(2 * np.pi * 0.15 * t + phase)
        roll = 0.08 * np.sin(2 * np.pi * 0.07 * t + phase)
        left[:] = left_rest + [-0.04, -0.07, -0.12]
        right[:] = right_rest + [-0.04, 0.07, -0.12]
        left[:, 2] += 0.01 * np.sin(2 * np.pi * 0.2 * t)
        right[:, 2] += 0.01 * np.sin(2 * np.pi * 0.2 * t)
        ears[:] = -0.6 * amp
        eye[:] = [-0.5, 0.05, 0.35, 0.45, 0, -0.4]
        blink_rate = 0.1
        expr = 0.5 + 0.5 * np.sin(2 * np.pi * 0.15 * t + phase)  # with the head's slow sway
    elif mood == "angry":
        yaw = _lowpass(look_yaw, 0.5)
        pitch = _lowpass(head_pitch, 0.5) + 0.1
        period = rng.uniform(1.4, 2.4) / rate
        jab = _pulse(t, period, phase, 0.25, 0.15, 0.5)
        aim = mp + np.array([-0.08, 0.0, 0.18])
        for h, hand, rest, sgn in ((0, left, left_rest, 1.0), (1, right, right_rest, -1.0)):
            mine = (side == sgn).astype(float)
            w = (jab * mine * amp)[:, None]
            hand[:] = rest[None] + np.array([0.0, 0.0, 0.06]) + w * (aim - rest[None])
            hand_pitch[:, h] = 0.4 * w[:, 0]
        ears[:] = -0.8 * amp
        eye[:] = [-0.4, 0.25, -0.45, 0.6, 0, 0]
        blink_rate = 0.05
        expr = jab
    elif mood == "fear":
        near = np.clip(1.2 - dist / 0.6, 0.3, 1.0)
        yaw = _lowpass(-0.6 * look_yaw - 0.25 * side, 0.35) + 0.02 * noise[:, 0]
        pitch = _lowpass(-0.18 * near, 0.3) + 0.02 * noise[:, 1]
        guard = near[:, None] * amp
        left[:] = left_rest + guard * np.array([-0.14, -0.13, 0.22])
        right[:] = right_rest + guard * np.array([-0.14, 0.13, 0.22])
        left += 0.006 * rng.normal(0, 1, (n, 3))
        right += 0.006 * rng.normal(0, 1, (n, 3))
        hand_pitch[:] = -0.5 * near[:, None]
        ears[:] = -1.0 + 0.05 * noise[:, 2:3]
        eye[:] = [-0.15, 0.0, 0.25, 0.85, 0, 0]
        blink_rate = 0.05
        expr = _lowpass(near, 0.3)
    elif mood == "curious":
        yaw = _lowpass(look_yaw, 0.25)
        pitch = _lowpass(head_pitch, 0.25) + 0.1
        tilt_period = rng.uniform(3.0, 5.0) / rate
        roll = 0.32 * amp * np.sin(2 * np.pi * t / tilt_period + phase)
        poke = _pulse(t, rng.uniform(1.8, 2.8) / rate, phase, 0.4, 0.2, 0.6)
        for h, hand, rest, sgn in ((0, left, left_rest, 1.0), (1, right, right_rest, -1.0)):
            mine = _lowpass((side == sgn).astype(float), 0.15)[:, None]
            above = mp + np.array([-0.1, 0.0, 0.16]) - np.array([0.0, 0.0, 0.1]) * poke[:, None]
            hand[:] = rest[None] + mine * 0.85 * amp * (above - rest[None])
            hand_pitch[:, h] = 0.6 * mine[:, 0]
        ears[:, 0] = 0.6 * amp + 0.3 * np.sin(2 * np.pi * t / tilt_period + phase)
        ears[:, 1] = 0.6 * amp - 0.3 * np.sin(2 * np.pi * t / tilt_period + phase)
        eye[:] = [-0.15, 0.1, 0.1, 0.85, 0, 0]
        expr = poke
    elif mood == "bored":
        glance = _pulse(t, rng.uniform(7.0, 11.0), phase, 1.0, 0.8, 1.5)
        away = 0.9 * amp * np.where(rng.random() < 0.5, 1.0, -1.0) + 0.2 * np.sin(2 * np.pi * 0.05 * t + phase)
        yaw = _lowpass((1 - glance) * away + glance * look_yaw, 0.03 * rate + 0.02)
        pitch = _lowpass(0.15 + 0.1 * np.sin(2 * np.pi * 0.04 * t + phase), 0.05)
        roll = _lowpass(0.15 * np.sin(2 * np.pi * 0.03 * t + phase), 0.05)
        drift = 0.02 * np.sin(2 * np.pi * 0.05 * t + phase)
        left[:] = left_rest + [0.0, -0.01, -0.06]
        right[:] = right_rest + [0.0, 0.01, -0.06]
        left[:, 0] += drift
        right[:, 0] -= drift
        ears[:] = -0.3 + 0.1 * np.sin(2 * np.pi * 0.05 * t)[:, None]
        eye[:] = [-0.6, 0.1, 0.0, 0.35, 0, 0]
        eye[:, 3] -= 0.2 * _pulse(t, 6.0 / rate, phase, 0.8, 0.8, 0.8)  # slow, heavy blinks
        blink_rate = 0.0
        expr = glance

    yaw = np.clip(yaw, -1.2, 1.2)
    pitch = np.clip(pitch, -0.5, 0.85)
    roll = np.clip(roll, -0.45, 0.45)
    # Gaze: the eyes point at the mouse relative to where the head looks (bored: mostly not), in saccades.
    gaze_x = np.clip((look_yaw - yaw) / 0.8, -1, 1) * (0.3 if mood == "bored" else 1.0)
    gaze_y = np.clip(eye[:, 5] + (pitch - look_pitch) / 0.6, -1, 1)
    eye[:, 4], eye[:, 5] = _saccades(gaze_x, gaze_y, face_rng)
    eye[:, :4] += expr[:, None] * np.asarray(FACE_GAINS[mood]) + _drift(n, face_rng)
    if blink_rate > 0:
        blink = np.zeros(n)
        for k in np.flatnonzero(rng.random(n) < blink_rate / fps):
            blink[k : k + 2] = 1.0
        eye[:, 3] = np.where(blink > 0, 0.1, eye[:, 3])
        eye[:, 0] = np.where(blink > 0, np.minimum(eye[:, 0], -0.8), eye[:, 0])  # the upper lid comes down with it
    eye[:, 3] = np.clip(eye[:, 3], 0.1, 1.0)
    eye[:, 0] = np.clip(eye[:, 0], -1, 0)
    eye[:, 1] = np.clip(eye[:, 1], 0, 1)
    eye[:, 2] = np.clip(eye[:, 2], -1.5, 1.5)

    # Start at rest: ease every body target in from the rest pose (the robot is there when a recording starts).
    u = np.clip(t / RAMP_S, 0.0, 1.0) if RAMP_S > 0 else np.ones(n)
    w = u * u * (3 - 2 * u)
    yaw, pitch, roll = w * yaw, w * pitch, w * roll
    hand_pitch = w[:, None] * hand_pitch
    left[:] = left_rest + w[:, None] * (left - left_rest)
    right[:] = right_rest + w[:, None] * (right - right_rest)
    ears = w[:, None] * ears

    act = np.empty((n, 32))
    for k in range(n):
        act[k, 0:4] = matrix_to_quaternion(rpy_to_matrix(roll[k], pitch[k], yaw[k]) @ rig.head_rotation)
        act[k, 7:11] = matrix_to_quaternion(rpy_to_matrix(0.0, hand_pitch[k, 0], 0.0) @ rig.left_rotation)
        act[k, 14:18] = matrix_to_quaternion(rpy_to_matrix(0.0, hand_pitch[k, 1], 0.0) @ rig.right_rotation)
    for hand in (left, right):
        for axis, (lo, hi) in enumerate(HAND_BOX):
            hand[:, axis] = np.clip(hand[:, axis], lo, hi)
    left[:, 1] = np.maximum(left[:, 1], 0.02)
    right[:, 1] = np.minimum(right[:, 1], -0.02)
    act[:, 4:7] = left
    act[:, 11:14] = right
    act[:, 18:20] = np.clip(ears, -math.pi, math.pi)
    act[:, 20:26] = eye
    act[:, 26:32] = eye
    act[:, 26 + 4] = np.clip(eye[:, 4] + 0.05, -1, 1)  # slight vergence
    return act


@dataclass
class Execution:
    """What the robot did with an episode's targets: one row per 10 Hz frame, measured before the frame's target is sent."""

    state: FloatArray  # (n, 32) ``observation.state``: FK of the achieved joints (head, end-effectors), measured ears, last eyes
    joint_position: FloatArray  # (n, n_joints)
    joint_velocity: FloatArray  # (n, n_joints)


def execute(description: RobotDescription, action: FloatArray, fps: int = FPS, rate_hz: float = LOOP_HZ) -> Execution:
    """Run ``action`` (n, 32) through the runtime's own whole-body IK and joint smoother, in lock-step, from the rest pose.

    As the control loop does with the policy as its source (:class:`teleop_rt.policy_source.PolicySource`): frame
    ``k``'s observation is read first (FK of the joints reached so far, the recorder's layout), then for one frame
    period the loop's ticks (``rate_hz``) interpolate from target ``k-1`` to target ``k`` (slerp / lerp), solve the IK
    (``IKConfig(dt=1/rate_hz)``) and smooth (``SmootherConfig(dt=1/rate_hz)``). The commanded (smoothed) joints
    stand for the measured ones (the stand-in's servos track them closely; no physics here).
    """
    from kinematics.fk import ForwardKinematics
    from kinematics.ik import IKConfig, WholeBodyIK
    from kinematics.smoothing import JointSmoother, SmootherConfig
    from kinematics.targets import BodyTargets, EyeParams, Pose

    act = np.asarray(action, dtype=np.float64)
    n = len(act)
    dt = 1.0 / rate_hz
    ticks = max(1, round(rate_hz / fps))
    ik = WholeBodyIK(description, IKConfig(dt=dt))
    smoother = JointSmoother(description, SmootherConfig(dt=dt))
    q0 = np.asarray(description.rest, dtype=np.float64)
    ik.reset(q0)
    smoother.reset(q0)
    fk = ForwardKinematics(description)
    f = description.frames
    ear_idx = description.group_indices("ears")
    state = np.empty((n, 32))
    qs = np.empty((n, description.n_joints))
    qds = np.empty((n, description.n_joints))
    q, qd = q0.copy(), np.zeros(description.n_joints)
    prev = act[0]
    for k in range(n):
        fk.update(q)
        T = [fk.transform(name) for name in (f.head, f.left_end_effector, f.right_end_effector)]
        state[k, 0:4] = matrix_to_quaternion(T[0][:3, :3])
        state[k, 4:7], state[k, 7:11] = T[1][:3, 3], matrix_to_quaternion(T[1][:3, :3])
        state[k, 11:14], state[k, 14:18] = T[2][:3, 3], matrix_to_quaternion(T[2][:3, :3])
        state[k, 18:20] = q[ear_idx]
        state[k, 20:32] = prev[20:32]  # the eye parameters last commanded
        qs[k], qds[k] = q, qd
        cur = act[k]
        eyes = [
            EyeParams(**{name: float(np.clip(v, *EyeParams.RANGES[name])) for name, v in zip(EyeParams.RANGES, cur[sl])})
            for sl in (slice(20, 26), slice(26, 32))
        ]
        for j in range(1, ticks + 1):
            wgt = j / ticks
            tgt = BodyTargets(
                head_orientation=quaternion_slerp(prev[0:4], cur[0:4], wgt),
                left_hand=Pose.make((1 - wgt) * prev[4:7] + wgt * cur[4:7], quaternion_slerp(prev[7:11], cur[7:11], wgt), "left_hand"),
                right_hand=Pose.make(
                    (1 - wgt) * prev[11:14] + wgt * cur[11:14], quaternion_slerp(prev[14:18], cur[14:18], wgt), "right_hand"
                ),
                ears=(float((1 - wgt) * prev[18] + wgt * cur[18]), float((1 - wgt) * prev[19] + wgt * cur[19])),
                left_eye=eyes[0],
                right_eye=eyes[1],
            )
            out = smoother.update(ik.solve(tgt).q)
        q, qd = np.asarray(out.position, dtype=np.float64).copy(), np.asarray(out.velocity, dtype=np.float64).copy()
        prev = cur
    return Execution(state, qs, qds)


def episode_rows(
    features: dict[str, dict[str, Any]], mood: str, action: FloatArray, mouse: FloatArray, executed: Execution, rig: Rig, fps: int = FPS
) -> list[dict[str, Any]]:
    """The rows of one episode (see the module docstring for what each field holds)."""
    n = len(action)
    mood_idx = MOODS.index(mood)
    head_operator = rig.head_position + [0.1, 0.0, 0.2]
    rows = []
    for k in range(n):
        a = action[k]
        eye_l = a[20:26]
        closed = 1.0 - (eye_l[3] - 0.1) / 0.9
        rows.append(
            {
                "observation.state": executed.state[k],
                "observation.joint_position": executed.joint_position[k],
                "observation.joint_velocity": executed.joint_velocity[k],
                "observation.target_pose": mouse[k],
                "observation.target_valid": True,
                "action": a,
                "action.hand_active": np.array([True, True]),
                "operator.head": np.concatenate([head_operator, a[0:4]]),
                "operator.left_controller": np.concatenate([a[4:11], [0.0, 1.0]]),
                "operator.right_controller": np.concatenate([a[11:18], [0.0, 1.0]]),
                "operator.blend_shapes": np.array([closed, closed, eye_l[1], eye_l[1], 0.0, -eye_l[0], -eye_l[0]]),
                "operator.gaze": a[0:4],
                "operator.target_object": mouse[k],
                "operator.present": np.ones(8, dtype=bool),
                "operator.mood_index": mood_idx,
                "operator.seq": k,
                "latency.sample_age_s": 0.0,
                "latency.head_mismatch_rad": 0.0,
                "latency.arrival_to_command_s": -1.0,  # synthetic: no runtime measured it
                "latency.command_to_state_s": -1.0,
                "time.loop_ns": k * (1_000_000_000 // fps),
                "time.sample_receive_ns": k * (1_000_000_000 // fps),
                "time.sample_sent_ns": -1,
            }
        )
    return rows


def generate(
    root: str | Path,
    *,
    episodes_per_mood: int = 1,
    seconds: float = 60.0,
    seed: int = 0,
    moods: Sequence[str] = MOODS,
    mouse: FloatArray | None = None,
    progress: ProgressCallback = no_progress,
) -> list[EpisodeMeta]:
    """Write synthetic episodes (every mood x ``episodes_per_mood``) into the dataset at ``root``.

    ``progress(episodes_done, episodes, mood=...)`` before each episode (each runs the IK at 120 Hz) and at the end.

    ``mouse``: (n, 7) or (n, 3) mouse positions used for every episode (default: a fresh seeded path per episode).
    ``progress``: called after each episode (episodes written, episodes in all, its mood).

    Raises:
        ValueError: an unknown mood, or no frames.
    """
    from kinematics.description import load_description

    desc = load_description()
    rig = Rig.of(desc)
    features = build_features(desc.joint_names)
    writer = LeRobotWriter(root, features)
    rng = np.random.default_rng(seed)
    out: list[EpisodeMeta] = []
    total = episodes_per_mood * len(moods)
    for rep in range(episodes_per_mood):
        for mood in moods:
            progress(len(out), total, mood=mood)
            if mouse is not None:
                m = np.asarray(mouse, dtype=np.float64)
                if m.shape[1] == 3:
                    m = np.concatenate([m, np.tile([0.0, 0.0, 0.0, 1.0], (len(m), 1))], axis=1)
            else:
                m = mouse_path(max(1, round(seconds * FPS)), rng)
            if len(m) == 0:
                raise ValueError("no frames")
            action = demonstrate(mood, m, rng, rig=rig)
            rows = episode_rows(features, mood, action, m, execute(desc, action), rig)
            out.append(writer.append_episode(rows, mood, recording_id=f"synthetic-{seed}-{rep}-{mood}", source="synthetic"))
    progress(total, total, **({"mood": moods[-1]} if len(moods) else {}))  # the last line still names a mood
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m policy.flow.synthetic_demo", description="write SYNTHETIC demonstrations of the seven moods"
    )
    p.add_argument("root", type=Path)
    p.add_argument("--episodes-per-mood", type=int, default=1)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    a = p.parse_args(argv)

    def say(done: int, total: int | None, **fields: float | int | str) -> None:  # plain lines; `teleop-rt dataset synthetic` draws a bar
        if not a.quiet:
            print(f"synthetic demo: episode {done}/{total} ({fields.get('mood')})", file=sys.stderr, flush=True)

    metas = generate(a.root, episodes_per_mood=a.episodes_per_mood, seconds=a.seconds, seed=a.seed, progress=say)
    print(f"{a.root}: wrote {len(metas)} synthetic episode(s), {sum(m.length for m in metas)} frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
