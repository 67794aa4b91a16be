"""The WebXR page in a real browser (Debian's Chromium, headless) with an emulated Quest 3 (IWER).

One runtime (the MuJoCo stand-in, recording on) and one browser tab for the
whole module; the tests set the emulated head, controllers and buttons frame by
frame and check what the server observed and what the page computed. They run
in order (each continues from where the previous one left the headset).
Skipped only when no Chromium is installed (.ci/run installs it).
"""

from __future__ import annotations

import base64
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from teleop_rt.webxr.browser import EmulatedHeadset, find_chromium, wait_until, yaw_quaternion

pytestmark = pytest.mark.skipif(find_chromium() is None, reason="no Chromium on this machine (apt-get install chromium; .ci/run does)")

from kinematics.fk import ForwardKinematics  # noqa: E402
from kinematics.rotations import (  # noqa: E402
    axis_angle_to_quaternion,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_multiply,
    robot_quaternion_to_unity,
    unity_position_to_robot,
    unity_quaternion_to_robot,
    webxr_position_to_unity,
    webxr_quaternion_to_unity,
)
from teleop_rt.loop import LoopConfig  # noqa: E402
from teleop_rt.operator.server import OperatorLinkConfig  # noqa: E402
from teleop_rt.operator.v1 import parse_v1  # noqa: E402
from teleop_rt.operator.wire import decode_json  # noqa: E402
from teleop_rt.runtime import Runtime, RuntimeConfig  # noqa: E402
from teleop_rt.supervisor import SupervisorConfig  # noqa: E402
from teleop_rt.webxr import WebXRConfig, webxr_link_config  # noqa: E402
from video.compensation import angle_deg, screen_orientation  # noqa: E402
from video.packet import FrameHeader, pack_frame, parse_header  # noqa: E402

TOKEN = "webxr-test-token-4242"
HEAD_POS = (0.0, 1.6, 0.0)
GUARD_S = 120.0  # hang guard only; the tests wait for behaviour, never for a time


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("webxr")
    webxr = webxr_link_config(OperatorLinkConfig(port=0, token=TOKEN), WebXRConfig(config_dir=folder / "config"))
    # Input counts as stale after 5 s, not 0.1 s: a software-rendered tab beside busy processes draws ~5-10 fps
    # and stalls now and then; a hold would need A again, which is not what these tests are about.
    loop = LoopConfig(realtime=False, supervisor=SupervisorConfig(stale_after_s=5.0))
    runtime = Runtime(RuntimeConfig(link=webxr.link, loop=loop, dataset=folder / "dataset"))
    runtime.start()
    headset = None
    try:
        headset = EmulatedHeadset(f"https://127.0.0.1:{runtime.link.port}/", TOKEN, viewport=(640, 480))
        headset.wait_for("s.link === 'open' && s.frames > 0", GUARD_S)
        yield runtime, headset, folder
    finally:
        if headset is not None:
            if headset.console:
                print("browser console:", *headset.console[-30:], sep="\n  ")
            headset.close()
        runtime.stop()


def _robot_head(runtime: Runtime, fk: ForwardKinematics) -> np.ndarray:
    state = runtime.backend.read_state()
    R = fk.frame_transform(state.position, runtime.description.frames.head_camera)[:3, :3]
    return matrix_to_quaternion(R)


def _forward(q: np.ndarray) -> np.ndarray:
    """The head camera's viewing direction (its x axis) in the robot base frame."""
    from kinematics.rotations import quaternion_to_matrix

    return quaternion_to_matrix(q)[:, 0]


def _q(d: dict) -> np.ndarray:
    return np.array([d["x"], d["y"], d["z"], d["w"]], dtype=float)


def _look(yaw_deg: float, pitch_deg: float) -> tuple[float, float, float, float]:
    """A WebXR head orientation: yaw about up (positive left), then pitch about the head's x (negative down)."""
    q = quaternion_multiply(yaw_quaternion(math.radians(yaw_deg)), axis_angle_to_quaternion([1.0, 0.0, 0.0], math.radians(pitch_deg)))
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def _turn(headset: EmulatedHeadset, start: tuple[float, float], end: tuple[float, float], steps: int) -> None:
    """Move the emulated head from (yaw, pitch) start to end, one step per rendered XR frame."""
    for i in range(1, steps + 1):
        t = i / steps
        headset.set_head(HEAD_POS, _look(start[0] + t * (end[0] - start[0]), start[1] + t * (end[1] - start[1])))
        headset.frames(1)


def test_js_conversions_match_python(rig) -> None:
    """One conversion module in JS (convert.js, frame.js), the same numbers through the Python conversions."""
    runtime, headset, _ = rig
    rng = np.random.default_rng(7)
    cases = []
    for _ in range(40):
        cases.append(
            {
                "head": {"p": rng.uniform(-2, 2, 3).tolist(), "q": _unit(rng)},
                "left": {
                    "p": rng.uniform(-2, 2, 3).tolist(),
                    "q": _unit(rng),
                    "trigger": float(rng.uniform()),
                    "grip": float(rng.uniform()),
                },
                "qdiff": _unit(rng),
            }
        )
    out = headset.page.evaluate(
        """async (cases) => {
          const c = await import('/js/convert.js');
          const v = (a) => ({x: a[0], y: a[1], z: a[2]}), q = (a) => ({x: a[0], y: a[1], z: a[2], w: a[3]});
          return cases.map((k, i) => ({
            sample: c.buildSample(i, 1718031234000000000 + i, {position: v(k.head.p), orientation: q(k.head.q)},
                                  {position: v(k.left.p), orientation: q(k.left.q), trigger: k.left.trigger, grip: k.left.grip}, null, 'happy', i % 2 === 0),
            screen: c.webxrQuaternionToUnity(c.screenQuaternionWebxr(q(k.head.q), q(k.qdiff))),
            robotToUnity: c.robotQuaternionToUnity(q(k.qdiff)),
            unityToRobot: c.unityQuaternionToRobot(q(k.qdiff)),
          }));
        }""",
        cases,
    )
    for i, (k, js) in enumerate(zip(cases, out)):
        sample = js["sample"]
        head_u = webxr_quaternion_to_unity(k["head"]["q"])
        assert np.allclose(_p(sample["head"]["position"]), webxr_position_to_unity(k["head"]["p"]), atol=1e-12)
        assert np.allclose(_q(sample["head"]["orientation"]), head_u, atol=1e-12)
        assert np.allclose(_p(sample["left"]["position"]), webxr_position_to_unity(k["left"]["p"]), atol=1e-12)
        assert np.allclose(_q(sample["left"]["orientation"]), webxr_quaternion_to_unity(k["left"]["q"]), atol=1e-12)
        assert sample["left"]["grip"] == pytest.approx(k["left"]["grip"]) and sample["mood"] == "happy"
        assert np.allclose(_q(js["robotToUnity"]), _signed(robot_quaternion_to_unity(k["qdiff"]), _q(js["robotToUnity"])), atol=1e-12)
        assert np.allclose(_q(js["unityToRobot"]), _signed(unity_quaternion_to_robot(k["qdiff"]), _q(js["unityToRobot"])), atol=1e-12)
        # the screen: docs/video_stream.md step 2 in robot axes, through the Python conversions
        expected = robot_quaternion_to_unity(screen_orientation(unity_quaternion_to_robot(head_u), k["qdiff"]))
        assert angle_deg(_q(js["screen"]), expected) < 1e-6
        # the server parses what the page builds, to the same robot-axes numbers
        parsed = parse_v1(decode_json(json.dumps(sample)), 0)
        assert np.allclose(parsed.head.position, unity_position_to_robot(webxr_position_to_unity(k["head"]["p"])), atol=1e-9)
        assert quaternion_angle(parsed.head.orientation, unity_quaternion_to_robot(head_u)) < 1e-6
        assert parsed.recentre == (i % 2 == 0)
    # the frame header reader against video.packet on one packed frame
    from kinematics.robot_interface import CameraIntrinsics

    header = FrameHeader(
        frame_id=2**40 + 3,
        capture_ns=1_765_700_000_123_456_789,
        send_ns=1_765_700_000_130_000_000,
        intrinsics=CameraIntrinsics(640, 480, 415.5, 416.25, 319.5, 239.5),
        q_robot=np.array(_unit(rng)),
        q_operator=np.array(_unit(rng)),
        q_diff=np.array(_unit(rng)),
        flags=5,
        raw_angle_deg=12.5,
        operator_sent_ns=1_765_699_999_990_000_000,
        operator_seq=1234,
    )
    packet = pack_frame(header, b"\xff\xd8not-a-real-jpeg\xff\xd9")
    js = headset.page.evaluate(
        """async (b64) => {
          const f = await import('/js/frame.js');
          const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
          const h = f.parseFrameHeader(bytes.buffer);
          return {...h, captureNs: h.captureNs.toString(), sendNs: h.sendNs.toString(), operatorSentNs: h.operatorSentNs.toString(), names: f.flagNames(h.flags)};
        }""",
        base64.b64encode(packet).decode(),
    )
    ref = parse_header(packet)
    assert js["frameId"] == ref.frame_id and int(js["captureNs"]) == ref.capture_ns and int(js["operatorSentNs"]) == ref.operator_sent_ns
    assert js["operatorSeq"] == ref.operator_seq and js["flags"] == int(ref.flags) and js["names"] == ["BRAKED", "REPROJECTED"]
    assert angle_deg(_q(js["qDiff"]), ref.q_diff) < 1e-4 and js["rawAngleDeg"] == pytest.approx(12.5)
    bad = headset.page.evaluate(
        """async (b64) => {
          const f = await import('/js/frame.js');
          const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
          bytes[0] = 0x58;  // wrong magic
          try { f.parseFrameHeader(bytes.buffer); return 'accepted'; } catch (e) { return e.message; }
        }""",
        base64.b64encode(packet).decode(),
    )
    assert "magic" in bad
    # screen placement (docs/video_stream.md steps 2-4) and the flags' tint, on the page's own module
    head, qdiff = _unit(rng), _unit(rng)
    placed = headset.page.evaluate(
        """async ([head, qdiff]) => {
          const s = await import('/js/screen.js');
          const THREE = await import('/vendor/three/three.module.min.js');
          const q = (a) => ({x: a[0], y: a[1], z: a[2], w: a[3]});
          const history = new s.HeadHistory();
          history.push(7, {x: 0, y: 1.6, z: 0}, q(head));
          const now = {position: {x: 0.1, y: 1.5, z: 0}, orientation: {x: 0, y: 0, z: 0, w: 1}};
          const frame = (flags, operatorSeq) => ({flags, operatorSeq, qDiff: q(qdiff)});
          const screen = new s.VirtualScreen(new THREE.Scene());
          return {
            known: s.placement(frame(0, 7), history, now, false),
            unknown: s.placement(frame(0, 99), history, now, false),
            reprojected: s.placement(frame(4, 7), history, now, false),
            locked: s.placement(frame(0, 7), history, now, true),
            tints: [screen.tint(0), screen.tint(1), screen.tint(2), screen.tint(3)],
          };
        }""",
        [head, qdiff],
    )
    step2 = robot_quaternion_to_unity(screen_orientation(unity_quaternion_to_robot(webxr_quaternion_to_unity(head)), qdiff))
    assert (
        placed["known"]["mode"] == "compensated" and angle_deg(webxr_quaternion_to_unity(_q(placed["known"]["quaternion"])), step2) < 1e-6
    )
    step3 = robot_quaternion_to_unity(screen_orientation([0.0, 0.0, 0.0, 1.0], qdiff))  # the current head is the identity
    assert (
        placed["unknown"]["mode"] == "compensated (current head)"
        and angle_deg(webxr_quaternion_to_unity(_q(placed["unknown"]["quaternion"])), step3) < 1e-6
    )
    for case in ("reprojected", "locked"):  # step 4 / the operator's toggle: head-locked, q_diff ignored
        assert angle_deg(_q(placed[case]["quaternion"]), [0.0, 0.0, 0.0, 1.0]) < 1e-9
    assert placed["reprojected"]["mode"] == "reprojected" and placed["locked"]["mode"] == "head-locked"
    assert placed["tints"] == ["none", "braked", "faulted", "faulted"]


def test_braked_until_engaged_then_the_robot_head_follows(rig) -> None:
    runtime, headset, folder = rig
    fk = ForwardKinematics(runtime.description)
    headset.enter_vr()
    headset.set_head(HEAD_POS, _look(0, 0))
    headset.wait_for("s.seq > 5 && s.flagNames.includes('BRAKED')", GUARD_S)
    s = headset.state()
    assert s["mode"] == "waiting" and s["tint"] == "braked" and "press A" in s["banner"]
    assert headset.page.is_visible("#banner")
    accepted0 = runtime.link.stats().accepted
    assert accepted0 > 0
    headset.press("right", "a-button")  # A: re-centre and engage
    headset.wait_for("s.mode === 'active' && s.frame && !s.flagNames.includes('BRAKED')", GUARD_S)
    start = _robot_head(runtime, fk)
    shot = None
    for i in range(1, 21):  # turn 30 deg to the left, one step per XR frame
        headset.set_head(HEAD_POS, _look(1.5 * i, 0))
        headset.frames(1)
        if i == 14:
            shot = headset.screenshot(Path(os.environ.get("TELEOP_RT_WEBXR_SHOTS", folder)) / "webxr_head_turn.png")
    assert shot is not None and shot.stat().st_size > 10_000
    print(f"screenshot of the emulated headset during the head turn: {shot}")
    final_seq = headset.state()["seq"]  # samples after this one carry the final, 30 deg pose

    def settled() -> bool:
        # On the final pose's targets, not on a mid-turn one that a slow page had not yet superseded.
        sample, targets = runtime.teleop.last_sample, runtime.teleop.latest_targets
        if sample is None or sample.seq <= final_seq or targets is None:
            return False
        return quaternion_angle(_robot_head(runtime, fk), targets.head_orientation) < math.radians(2.0)

    assert wait_until(settled, GUARD_S), f"the robot head did not reach the operator's head ({runtime.loop.last_decision})"
    f0, f1 = _forward(start), _forward(_robot_head(runtime, fk))
    turned = math.degrees(math.atan2(f1[1], f1[0]) - math.atan2(f0[1], f0[0]))
    assert turned == pytest.approx(30.0, abs=2.5)  # left in WebXR is +yaw (toward +y) on the robot
    stats = runtime.link.stats()
    assert stats.accepted > accepted0 + 20 and not stats.rejected
    assert runtime.loop.last_decision.mode.value == "active"


def test_screen_placed_as_prescribed_and_neck_limits_hold(rig) -> None:
    """Looking 50 deg down, beyond the neck's 0.6 rad pitch: the robot stops at its limit and the screen shows where it looks."""
    runtime, headset, _ = rig
    fk = ForwardKinematics(runtime.description)
    _turn(headset, (30, 0), (30, -50), 15)
    frozen_seq = headset.state()["seq"]
    P = np.array(_look(30, -50))
    headset.wait_for(f"s.screen && s.screen.operatorSeq > {frozen_seq} && s.screen.mode === 'compensated'", GUARD_S)

    def pitch_down_deg() -> float:
        return math.degrees(math.asin(-_forward(_robot_head(runtime, fk))[2]))

    assert wait_until(lambda: pitch_down_deg() > 30.0, GUARD_S), (
        f"the robot looks {pitch_down_deg():.1f} deg down, mode {runtime.loop.last_decision}"
    )
    headset.frames(3)
    s = headset.state()
    header = parse_header(bytes.fromhex(s["screen"]["headerHex"]))  # the Python reader on the bytes of the frame on the screen
    assert header.frame_id == s["screen"]["frameId"] and header.operator_seq == s["screen"]["operatorSeq"] > frozen_seq
    expected = robot_quaternion_to_unity(screen_orientation(unity_quaternion_to_robot(webxr_quaternion_to_unity(P)), header.q_diff))
    assert angle_deg(_q(s["screen"]["quaternionUnity"]), expected) < 0.1
    # the check can fail: the neck stops at 0.6 rad, so q_diff is the 16 deg it cannot reach
    head_locked = webxr_quaternion_to_unity(P)
    assert angle_deg(expected, head_locked) > 10.0
    assert pitch_down_deg() < math.degrees(0.6) + 0.5  # never past the neck's limit
    # Y toggles a head-locked screen (q_diff ignored) and back
    headset.press("left", "y-button")
    headset.wait_for("s.headLocked && s.screen.mode === 'head-locked'", GUARD_S)
    s = headset.state()
    assert angle_deg(_q(s["screen"]["quaternionUnity"]), head_locked) < 0.1
    headset.press("left", "y-button")
    headset.wait_for("!s.headLocked && s.screen.mode === 'compensated'", GUARD_S)
    _turn(headset, (30, -50), (0, 0), 15)


def test_grip_clutches_an_arm(rig) -> None:
    runtime, headset, _ = rig
    headset.set_controller("left", (-0.25, 1.1, -0.35))
    headset.set_controller("right", (0.25, 1.1, -0.35))
    headset.frames(5)
    headset.set_button("left", "squeeze", 1.0)  # grip: the left arm holds
    assert wait_until(lambda: runtime.teleop.last_sample is not None and runtime.teleop.last_sample.left.grip > 0.9, GUARD_S)
    held = runtime.teleop.latest_targets.left_hand.position.copy()
    right0 = runtime.teleop.latest_targets.right_hand.position.copy()
    grip_z0 = runtime.teleop.last_sample.right.pose.position[2]  # the grip pose (IWER's grip offset), robot z = Unity y
    for i in range(1, 11):  # both controllers 10 cm up
        headset.set_controller("left", (-0.25, 1.1 + 0.01 * i, -0.35))
        headset.set_controller("right", (0.25, 1.1 + 0.01 * i, -0.35))
        headset.frames(1)
    assert wait_until(lambda: runtime.teleop.last_sample.right.pose.position[2] > grip_z0 + 0.099, GUARD_S)
    targets = runtime.teleop.latest_targets
    assert np.allclose(targets.left_hand.position, held, atol=1e-9)  # frozen while the grip is held
    assert targets.right_hand.position[2] - right0[2] > 0.05  # the other arm follows
    headset.set_button("left", "squeeze", 0.0)
    assert wait_until(lambda: runtime.teleop.last_sample.left.grip < 0.1, GUARD_S)
    headset.set_controller("left", (-0.25, 1.1, -0.35))  # released: moves again, from where it was held
    assert wait_until(lambda: runtime.teleop.latest_targets.left_hand.position[2] < held[2] - 0.05, GUARD_S)


def test_right_trigger_records_an_episode_with_the_chosen_mood(rig) -> None:
    runtime, headset, folder = rig
    headset.press("right", "b-button")  # B: the first mood
    headset.wait_for("s.mood === 'calm'", GUARD_S)
    headset.set_stick("right", 1.0)  # thumbstick right: the next one
    headset.wait_for("s.mood === 'angry'", GUARD_S)
    headset.set_stick("right", 0.0)
    before = runtime.recorder.status()["episodes"]
    headset.set_button("right", "trigger", 1.0)
    headset.wait_for("s.recording && s.recording.active && s.recording.mood === 'angry'", GUARD_S)
    assert wait_until(lambda: runtime.recorder.status()["rows"] >= 5, GUARD_S)
    headset.set_button("right", "trigger", 0.0)
    assert wait_until(lambda: runtime.recorder.status()["episodes"] == before + 1, GUARD_S)
    headset.wait_for(f"s.recording && !s.recording.active && s.recording.episodes === {before + 1}", GUARD_S)


def test_rejections_and_refusals_shown_and_desktop_mode_steers_with_the_mouse(rig) -> None:
    runtime, headset, _ = rig
    # a tracking glitch 15 m away: the server rejects those samples and the page says why
    headset.set_controller("right", (0.25, 1.1, -15.0))
    headset.wait_for("s.lastError && s.lastError.reason === 'out of range'", GUARD_S)
    assert "out of range" in headset.page.inner_text("#error")
    assert runtime.link.stats().rejected["out of range"] > 0
    headset.set_controller("right", (0.25, 1.1, -0.35))
    base = f"https://127.0.0.1:{runtime.link.port}/"
    with EmulatedHeadset(base, "not-the-token", emulate=False, viewport=(480, 360), share=headset) as wrong:
        wrong.wait_for("s.link === 'refused'", GUARD_S)
        assert wrong.state()["lastError"]["reason"] == "bad token"
        assert "bad token" in wrong.page.inner_text("#error")
        assert wrong.page.is_visible("#token-form")  # asks again
    assert headset.state()["link"] == "open"  # a refused hello takes nothing over
    assert runtime.link.stats().rejected["bad token"] == 1
    # desktop mode (no headset): takes over as the newest operator, shows the stream, the mouse steers the head
    with EmulatedHeadset(base, TOKEN, emulate=False, viewport=(480, 360), share=headset) as desk:
        desk.wait_for("s.link === 'open' && s.frames > 2 && s.xr === null && s.seq > 5", GUARD_S)
        headset.wait_for("s.link === 'replaced'", GUARD_S)
        assert not desk.page.is_visible("#enter-vr")
        desk.page.mouse.move(400, 300)
        desk.page.mouse.down()
        desk.page.mouse.move(300, 300, steps=5)  # 100 px to the left: look 0.5 rad to the left
        desk.page.mouse.up()

        def turned_left() -> bool:
            sample = runtime.teleop.last_sample
            return sample is not None and _forward_yaw(sample.head.orientation) > math.radians(20)

        assert wait_until(turned_left, GUARD_S)


def _forward_yaw(q: np.ndarray) -> float:
    f = _forward(q)
    return math.atan2(f[1], f[0])


def _unit(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return q.tolist()


def _p(d: dict) -> np.ndarray:
    return np.array([d["x"], d["y"], d["z"]], dtype=float)


def _signed(q: np.ndarray, like: np.ndarray) -> np.ndarray:
    """``q`` or ``-q``, whichever has the sign of ``like`` (the Python side normalises to w >= 0)."""
    return q if float(np.dot(q, like)) >= 0 else -q
