"""The synthetic demonstrator: SYNTHETIC LeRobot episodes of the seven emotions reacting to a moving mouse.

**Synthetic, not human data.** Hand-written, kinematic motion styles that stand
in for teleoperated demonstrations so the whole policy pipeline (dataset ->
training -> inference) runs and is tested without a headset. They are
caricatures chosen to be distinct and varied, not a model of how people
express emotions; a policy trained on them is a pipeline check, not a result.

What it writes (the layout of ``docs/dataset.md``, via
:class:`~policy.dataset.lerobot.LeRobotWriter`, source ``"synthetic"``):

* the mouse: a seeded kinematic path on the table top in front of the robot
  (waypoints on the table, smooth cosine-eased moves at 0.08-0.25 m/s, pauses);
  :func:`mouse_path` makes one, or pass positions in (``mouse=``);
* ``action``: the style's targets (robot base frame): head orientation
  (near identity, looking at / away from the mouse), both hands around their
  rest (0.45, +-0.25, 1.0) m, ears, eyes;
* ``observation.state``: the targets tracked with a first-order lag (a
  stand-in for the measured robot; no IK, no dynamics);
  ``observation.joint_position``: the description's rest pose (NOT consistent
  with the task-space values), velocities zero;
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
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinematics.rotations import matrix_to_quaternion, rpy_to_matrix
from policy.dataset.features import FPS, MOODS, build_features
from policy.dataset.lerobot import EpisodeMeta, LeRobotWriter

FloatArray = NDArray[np.float64]

HEAD_POSITION = np.array([0.05, 0.0, 1.45])  # [m] approximate head origin (looking-at geometry only)
LEFT_REST = np.array([0.45, 0.25, 1.0])
RIGHT_REST = np.array([0.45, -0.25, 1.0])
TABLE_X = (0.5, 1.0)  # [m] mouse range on the table top (table centre 0.75, 0.6 x 1.0 m, 6 cm margin)
TABLE_Y = (-0.42, 0.42)
TABLE_Z = 0.77  # [m] mouse origin height (table top 0.75 m)
HAND_BOX = ((0.2, 0.85), (-0.6, 0.6), (0.8, 1.35))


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
    yaw = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0] + 1e-9))
    half = yaw / 2
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)], axis=1)
    return np.concatenate([out, quat], axis=1)


def _lowpass(x: FloatArray, alpha: float) -> FloatArray:
    y = np.empty_like(x)
    y[0] = x[0]
    for k in range(1, len(x)):
        y[k] = y[k - 1] + alpha * (x[k] - y[k - 1])
    return y


def _quat(roll: float, pitch: float, yaw: float) -> FloatArray:
    return matrix_to_quaternion(rpy_to_matrix(roll, pitch, yaw))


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


def demonstrate(mood: str, mouse: FloatArray, rng: np.random.Generator, fps: int = FPS) -> FloatArray:
    """(n, 32) ``action`` rows of one synthetic episode of ``mood`` reacting to ``mouse`` (n, >=3 positions).

    Raises:
        ValueError: an unknown mood.
    """
    if mood not in MOODS:
        raise ValueError(f"unknown mood {mood!r}; expected one of {', '.join(MOODS)}")
    mp = np.asarray(mouse, dtype=np.float64)[:, :3]
    n = len(mp)
    t = np.arange(n) / fps
    amp = rng.uniform(0.8, 1.2)
    rate = rng.uniform(0.85, 1.15)
    phase = rng.uniform(0, 10)
    d = mp - HEAD_POSITION
    look_yaw = np.arctan2(d[:, 1], d[:, 0])
    look_pitch = np.arctan2(-d[:, 2], np.hypot(d[:, 0], d[:, 1]))  # > 0: looking down
    head_pitch = 0.7 * look_pitch  # the head turns part of the way down, the eyes the rest
    side = np.where(mp[:, 1] >= 0, 1.0, -1.0)  # +1: mouse on the left
    dist = np.hypot(mp[:, 0] - 0.3, mp[:, 1])
    yaw = np.zeros(n)
    pitch = np.zeros(n)
    roll = np.zeros(n)
    left = np.repeat(LEFT_REST[None], n, axis=0)
    right = np.repeat(RIGHT_REST[None], n, axis=0)
    hand_pitch = np.zeros((n, 2))
    ears = np.zeros((n, 2))
    eye = np.zeros((n, 6))  # upper_lid, lower_lid, rotation, scale, gaze_x, gaze_y
    blink_rate = 0.25
    noise = rng.normal(0, 1, (n, 3))

    if mood == "calm":
        yaw = _lowpass(look_yaw, 0.12 * rate)
        pitch = _lowpass(head_pitch, 0.12 * rate)
        breath = 0.012 * amp * np.sin(2 * np.pi * 0.25 * rate * t + phase)
        left[:, 2] += breath
        right[:, 2] += breath
        ears[:] = 0.1 * amp
        eye[:] = [-0.1, 0.1, 0.0, 0.9, 0, 0]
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
    elif mood == "sad":
        yaw = _lowpass(0.3 * look_yaw, 0.04 * rate) + 0.05 * np.sin(2 * np.pi * 0.1 * t + phase)
        pitch = 0.72 + 0.08 * amp + 0.04 * np.sin(2 * np.pi * 0.15 * t + phase)
        roll = 0.08 * np.sin(2 * np.pi * 0.07 * t + phase)
        left[:] = [0.38, 0.18, 0.86]
        right[:] = [0.38, -0.18, 0.86]
        left[:, 2] += 0.01 * np.sin(2 * np.pi * 0.2 * t)
        right[:, 2] += 0.01 * np.sin(2 * np.pi * 0.2 * t)
        ears[:] = -0.6 * amp
        eye[:] = [-0.5, 0.05, 0.35, 0.45, 0, -0.4]
        blink_rate = 0.1
    elif mood == "angry":
        yaw = _lowpass(look_yaw, 0.5)
        pitch = _lowpass(head_pitch, 0.5) + 0.1
        period = rng.uniform(1.4, 2.4) / rate
        jab = _pulse(t, period, phase, 0.25, 0.15, 0.5)
        aim = mp + np.array([-0.08, 0.0, 0.18])
        for h, hand, rest, sgn in ((0, left, LEFT_REST, 1.0), (1, right, RIGHT_REST, -1.0)):
            mine = (side == sgn).astype(float)
            w = (jab * mine * amp)[:, None]
            hand[:] = rest[None] + np.array([0.0, 0.0, 0.06]) + w * (aim - rest[None])
            hand_pitch[:, h] = 0.4 * w[:, 0]
        ears[:] = -0.8 * amp
        eye[:] = [-0.4, 0.25, -0.45, 0.6, 0, 0]
        blink_rate = 0.05
    elif mood == "fear":
        near = np.clip(1.2 - dist / 0.6, 0.3, 1.0)
        yaw = _lowpass(-0.6 * look_yaw - 0.25 * side, 0.35) + 0.02 * noise[:, 0]
        pitch = _lowpass(-0.18 * near, 0.3) + 0.02 * noise[:, 1]
        guard = near[:, None] * amp
        left[:] = LEFT_REST + guard * (np.array([0.28, 0.12, 1.2]) - LEFT_REST)
        right[:] = RIGHT_REST + guard * (np.array([0.28, -0.12, 1.2]) - RIGHT_REST)
        left += 0.006 * rng.normal(0, 1, (n, 3))
        right += 0.006 * rng.normal(0, 1, (n, 3))
        hand_pitch[:] = -0.5 * near[:, None]
        ears[:] = -1.0 + 0.05 * noise[:, 2:3]
        eye[:] = [0.0, 0.0, 0.25, 1.0, 0, 0]
        blink_rate = 0.05
    elif mood == "curious":
        yaw = _lowpass(look_yaw, 0.25)
        pitch = _lowpass(head_pitch, 0.25) + 0.1
        tilt_period = rng.uniform(3.0, 5.0) / rate
        roll = 0.32 * amp * np.sin(2 * np.pi * t / tilt_period + phase)
        poke = _pulse(t, rng.uniform(1.8, 2.8) / rate, phase, 0.4, 0.2, 0.6)
        for h, hand, rest, sgn in ((0, left, LEFT_REST, 1.0), (1, right, RIGHT_REST, -1.0)):
            mine = _lowpass((side == sgn).astype(float), 0.15)[:, None]
            above = mp + np.array([-0.1, 0.0, 0.16]) - np.array([0.0, 0.0, 0.1]) * poke[:, None]
            hand[:] = rest[None] + mine * 0.85 * amp * (above - rest[None])
            hand_pitch[:, h] = 0.6 * mine[:, 0]
        ears[:, 0] = 0.6 * amp + 0.3 * np.sin(2 * np.pi * t / tilt_period + phase)
        ears[:, 1] = 0.6 * amp - 0.3 * np.sin(2 * np.pi * t / tilt_period + phase)
        eye[:] = [0.0, 0.1, 0.1, 1.0, 0, 0]
    elif mood == "bored":
        glance = _pulse(t, rng.uniform(7.0, 11.0), phase, 1.0, 0.8, 1.5)
        away = 0.9 * amp * np.where(rng.random() < 0.5, 1.0, -1.0) + 0.2 * np.sin(2 * np.pi * 0.05 * t + phase)
        yaw = _lowpass((1 - glance) * away + glance * look_yaw, 0.03 * rate + 0.02)
        pitch = _lowpass(0.15 + 0.1 * np.sin(2 * np.pi * 0.04 * t + phase), 0.05)
        roll = _lowpass(0.15 * np.sin(2 * np.pi * 0.03 * t + phase), 0.05)
        drift = 0.02 * np.sin(2 * np.pi * 0.05 * t + phase)
        left[:] = [0.42, 0.24, 0.92]
        right[:] = [0.42, -0.24, 0.92]
        left[:, 0] += drift
        right[:, 0] -= drift
        ears[:] = -0.3 + 0.1 * np.sin(2 * np.pi * 0.05 * t)[:, None]
        eye[:] = [-0.6, 0.1, 0.0, 0.35, 0, 0]
        eye[:, 3] -= 0.2 * _pulse(t, 6.0 / rate, phase, 0.8, 0.8, 0.8)  # slow, heavy blinks
        blink_rate = 0.0

    yaw = np.clip(yaw, -1.2, 1.2)
    pitch = np.clip(pitch, -0.5, 0.85)
    roll = np.clip(roll, -0.45, 0.45)
    # Gaze: the eyes point at the mouse relative to where the head looks (bored: mostly not).
    eye[:, 4] = np.clip((look_yaw - yaw) / 0.8, -1, 1) * (0.3 if mood == "bored" else 1.0)
    eye[:, 5] = np.clip(eye[:, 5] + (pitch - look_pitch) / 0.6, -1, 1)
    if blink_rate > 0:
        blink = np.zeros(n)
        for k in np.flatnonzero(rng.random(n) < blink_rate / fps):
            blink[k : k + 2] = 1.0
        eye[:, 3] = np.where(blink > 0, 0.1, eye[:, 3])
    eye[:, 3] = np.clip(eye[:, 3], 0.1, 1.0)
    eye[:, 0] = np.clip(eye[:, 0], -1, 0)
    eye[:, 1] = np.clip(eye[:, 1], 0, 1)
    eye[:, 2] = np.clip(eye[:, 2], -1.5, 1.5)

    act = np.empty((n, 32))
    for k in range(n):
        act[k, 0:4] = _quat(roll[k], pitch[k], yaw[k])
        act[k, 7:11] = _quat(0.0, hand_pitch[k, 0], 0.0)
        act[k, 14:18] = _quat(0.0, hand_pitch[k, 1], 0.0)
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


def track(action: FloatArray, alpha: float = 0.5) -> FloatArray:
    """A stand-in for the measured robot: ``action`` followed with a first-order lag (quaternions by normalised lerp)."""
    state = np.empty_like(action)
    state[0] = action[0]
    for k in range(1, len(action)):
        s = state[k - 1] + alpha * (action[k - 1] - state[k - 1])
        for sl in (slice(0, 4), slice(7, 11), slice(14, 18)):
            q_prev, q_new = state[k - 1, sl], action[k - 1, sl]
            if np.dot(q_prev, q_new) < 0:
                q_new = -q_new
            q = q_prev + alpha * (q_new - q_prev)
            s[sl] = q / np.linalg.norm(q)
        state[k] = s
    return state


def episode_rows(features: dict[str, dict[str, Any]], mood: str, action: FloatArray, mouse: FloatArray, joint_rest: Sequence[float], fps: int = FPS) -> list[dict[str, Any]]:
    """The rows of one episode (see the module docstring for what each field holds)."""
    state = track(action)
    n = len(action)
    mood_idx = MOODS.index(mood)
    rest = np.asarray(joint_rest, dtype=np.float64)
    rows = []
    for k in range(n):
        a, s = action[k], state[k]
        eye_l = a[20:26]
        closed = 1.0 - (eye_l[3] - 0.1) / 0.9
        rows.append(
            {
                "observation.state": s,
                "observation.joint_position": rest,
                "observation.joint_velocity": np.zeros_like(rest),
                "observation.target_pose": mouse[k],
                "observation.target_valid": True,
                "action": a,
                "action.hand_active": np.array([True, True]),
                "operator.head": np.concatenate([HEAD_POSITION + [0.1, 0.0, 0.2], a[0:4]]),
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
) -> list[EpisodeMeta]:
    """Write synthetic episodes (every mood x ``episodes_per_mood``) into the dataset at ``root``.

    ``mouse``: (n, 7) or (n, 3) mouse positions used for every episode (default: a fresh seeded path per episode).

    Raises:
        ValueError: an unknown mood, or no frames.
    """
    from kinematics.description import load_description

    desc = load_description()
    features = build_features(desc.joint_names)
    writer = LeRobotWriter(root, features)
    rng = np.random.default_rng(seed)
    out = []
    for rep in range(episodes_per_mood):
        for mood in moods:
            if mouse is not None:
                m = np.asarray(mouse, dtype=np.float64)
                if m.shape[1] == 3:
                    m = np.concatenate([m, np.tile([0.0, 0.0, 0.0, 1.0], (len(m), 1))], axis=1)
            else:
                m = mouse_path(max(1, int(round(seconds * FPS))), rng)
            if len(m) == 0:
                raise ValueError("no frames")
            action = demonstrate(mood, m, rng)
            rows = episode_rows(features, mood, action, m, desc.rest)
            out.append(writer.append_episode(rows, mood, recording_id=f"synthetic-{seed}-{rep}-{mood}", source="synthetic"))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.flow.synthetic_demo", description="write SYNTHETIC demonstrations of the seven moods")
    p.add_argument("root", type=Path)
    p.add_argument("--episodes-per-mood", type=int, default=1)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    metas = generate(a.root, episodes_per_mood=a.episodes_per_mood, seconds=a.seconds, seed=a.seed)
    print(f"{a.root}: wrote {len(metas)} synthetic episode(s), {sum(m.length for m in metas)} frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
