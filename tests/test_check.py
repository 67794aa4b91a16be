"""``teleop-rt check``: the pre-flight against a real stand-in driver process (``driver sim --config``).

Good: everything there -> exit 0, each finding printed, nothing moved (applied stays 0). Bad: a
required driver that is not running, a frozen (SIGSTOPped) driver, a joint outside the limits of
the description the runtime uses -> exit 1 with the reason. The ACL case is in test_zenoh_acl.py.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from drivers.deployment import load_deployment
from drivers.protocol import encode_command
from drivers.session import session_config
from drivers.testing import REPO_ROOT, DriverProcess, free_port, wait_for
from kinematics.description import DEFAULT_DESCRIPTION_PATH
from teleop_rt.check import run_check

ALL_GROUPS = '["torso", "left_arm", "right_arm", "neck", "ears"]'


def deployment_text(port: int, robot: Path | None = None, extra: str = "") -> str:
    return f"""
backend = "zenoh"
{"" if robot is None else f'robot = "{robot}"'}
[zenoh]
connect = ["tcp/127.0.0.1:{port}"]
[drivers.sim]
groups = {ALL_GROUPS}
cameras = ["head"]
[drivers.sim.zenoh]
listen = ["tcp/127.0.0.1:{port}"]
[cameras.head]
driver = "sim"
width = 640
height = 480
{extra}
"""


@pytest.fixture(scope="module")
def standin(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, DriverProcess, int]]:
    port = free_port()
    path = tmp_path_factory.mktemp("check") / "deploy.toml"
    path.write_text(deployment_text(port))
    proc = DriverProcess(["sim", "--config", str(path), "--camera-fps", "15"])
    try:
        proc.start()
        yield path, proc, port
    finally:
        proc.kill()


def test_check_passes_against_the_standin_and_moves_nothing(standin: tuple[Path, DriverProcess, int]) -> None:
    path, _, _ = standin
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleop_rt",
            "--log-level",
            "WARNING",
            "check",
            "--config",
            str(path),
            "--json",
            str(path.parent / "c.json"),
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    text = out.stdout
    for expected in (
        "driver sim: alive",
        "order as the description",
        "all within the limits",
        "clock (driver - runtime)",
        "camera head:",
        "640x480",
        "commands to sim: permitted",
    ):
        assert expected in text, text
    report = json.loads((path.parent / "c.json").read_text())
    sim = report["drivers"]["sim"]
    assert sim["alive"] and sim["state_rate_hz"] > 0 and not sim["missing"]
    assert report["commands"]["sim"]["permitted"]
    assert sim["status"]["applied"] == 0  # the probes were rejected as malformed: nothing executed
    with zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{standin[2]}"])) as s:
        st = json.loads([r.ok for r in s.get("robot/drivers/sim/status", timeout=5.0) if r.ok is not None][0].payload.to_bytes())
    assert st["applied"] == 0 and st["rejected_malformed"] >= 5


def test_a_required_driver_that_is_not_running_fails_with_its_name(standin: tuple[Path, DriverProcess, int], tmp_path: Path) -> None:
    _, _, port = standin
    p = tmp_path / "d.toml"
    p.write_text(
        deployment_text(port).replace(f"groups = {ALL_GROUPS}", 'groups = ["torso", "left_arm", "right_arm", "neck"]')
        + '[drivers.servos]\ngroups = ["ears"]\n'
    )
    report = run_check(load_deployment(p), timeout_s=1.0)
    assert not report.ok
    assert any("servos: no liveliness token" in f for f in report.failures), report.failures
    assert "driver sim: alive" in report.text()


def test_a_joint_outside_the_descriptions_limits_fails(standin: tuple[Path, DriverProcess, int], tmp_path: Path) -> None:
    _, _, port = standin
    # The runtime's description limits neck_yaw to 0.3 rad; the stand-in's neck is moved to beyond that.
    base = DEFAULT_DESCRIPTION_PATH.read_text().replace(
        'urdf = "teleop_robot.urdf"', f'urdf = "{DEFAULT_DESCRIPTION_PATH.parent / "teleop_robot.urdf"}"'
    )
    base = base.replace('collision_pairs = "collisions.json"', f'collision_pairs = "{DEFAULT_DESCRIPTION_PATH.parent / "collisions.json"}"')
    robot = tmp_path / "tight.toml"
    robot.write_text(base + "\n[limits.joints.neck_yaw]\nupper = 0.3\n")
    p = tmp_path / "d.toml"
    p.write_text(deployment_text(port, robot))
    with zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"])) as s:
        latest: list[float] = []
        from drivers.protocol import decode_joint_state

        def on_state(sample: zenoh.Sample) -> None:
            m = decode_joint_state(sample.payload.to_bytes())
            latest.append(float(m.position[m.names.index("neck_yaw")]))

        sub = s.declare_subscriber("robot/joint_states", on_state)
        pub = s.declare_publisher("robot/neck_controller/commands")

        def moved() -> bool:
            pub.put(encode_command("neck", np.array([0.6, 0.0, 0.0])))
            time.sleep(0.01)
            return bool(latest) and latest[-1] > 0.45

        wait_for(moved, what="the neck beyond 0.45 rad")
        sub.undeclare()
    time.sleep(0.2)  # braked and holding there
    try:
        report = run_check(load_deployment(p), timeout_s=5.0)
        assert not report.ok
        assert any("neck_yaw" in f and "not in" in f for f in report.failures), report.failures
    finally:
        with zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"])) as s:  # back to the middle for the other tests
            pub = s.declare_publisher("robot/neck_controller/commands")
            for _ in range(150):
                pub.put(encode_command("neck", np.array([0.0, 0.0, 0.0])))
                time.sleep(0.01)


def test_a_frozen_driver_fails_although_its_token_is_there(standin: tuple[Path, DriverProcess, int]) -> None:
    path, proc, _ = standin
    assert proc.proc is not None
    proc.proc.send_signal(signal.SIGSTOP)
    try:
        report = run_check(load_deployment(path), timeout_s=1.0, probe=False)
    finally:
        proc.proc.send_signal(signal.SIGCONT)
    assert not report.ok
    assert any("no joint state" in f for f in report.failures), report.failures


def test_measure_check_reports_the_check_beside_its_floor() -> None:
    from teleop_rt.measure.check_stage import COMMAND, FLOOR, IN_PROCESS, run_check_stage

    report = run_check_stage(runs=1, command_runs=1)
    assert report.figures[IN_PROCESS].n == 1 and report.figures[COMMAND].n == 1 and report.baselines[FLOOR].n == 1
    assert "2 of 2 checks said ready" in " ".join(report.notes)
