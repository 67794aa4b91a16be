"""The deployment file (drivers/deployment.py): the shipped examples load, every wrong field is named."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drivers.deployment import DEPLOY_DIR, DeploymentError, load_deployment
from drivers.testing import REPO_ROOT

GOOD = """
backend = "zenoh"
[zenoh]
connect = ["tcp/127.0.0.1:7447"]
[drivers.sim]
groups = ["torso", "left_arm", "right_arm", "neck", "ears"]
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "deploy.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["standin-inprocess", "standin-process", "secured", "robot"])
def test_the_shipped_examples_load(name: str) -> None:
    d = load_deployment(DEPLOY_DIR / f"{name}.toml")
    cfg = d.backend_config()
    assert cfg.namespace == "robot"
    if name == "robot":
        assert d.required_tokens == ("servos", "camera")  # the bridge has no token; the eyes are optional
        assert d.groups["left_arm"].layout == "positions" and d.groups["neck"].layout == "positions+velocities"
        assert cfg.connect == ("tcp/ROBOT_PC:7447",)
    if name == "standin-process":
        assert cfg.drivers == ("sim",) and cfg.connect == ("tcp/127.0.0.1:7447",)
        assert d.driver("sim").session.listen == ("tcp/127.0.0.1:7447",)
        assert cfg.command_keys["ears"] == "robot/ears_controller/commands"


BAD = [
    ("backend = 'ros'", "backend"),
    ("namespace = 'robot/*'", "namespace"),
    ("state_timeout_ms = -5", "state_timeout_ms"),
    ("colour = 'red'", "colour"),
    ("[zenoh]\nmode = 'server'", "zenoh.mode"),
    ("[zenoh]\nconnect = 'tcp/127.0.0.1:7447'", "zenoh.connect"),
    ("[zenoh]\nconfig = 'no-such.json5'", "zenoh.config"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\nwatchdog_ms = 'fast'", "drivers.sim.watchdog_ms"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\nwatchdog = 'latch'", "drivers.sim.watchdog"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\nrate_hz = nan", "drivers.sim.rate_hz"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears', 'tail']", "drivers.sim.groups"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck']", "drivers"),  # ears served by nobody
    ("[drivers.a]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[drivers.b]\ngroups = ['ears']", "drivers.b.groups"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\ntoken = 'yes'", "drivers.sim.token"),
    (
        "[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[groups.neck]\nlayout = 'velocities'",
        "groups.neck.layout",
    ),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[groups.neck]\nkey = 'robot/**'", "groups.neck.key"),
    (
        "[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[groups.neck]\nmessage = 'trajectory_msgs/msg/JointTrajectory'",
        "groups.neck.message",
    ),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[groups.tail]\nlayout = 'positions'", "groups.tail"),
    ("[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[cameras.head]\nwidth = 0", "cameras.head.width"),
    (
        "[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[cameras.head]\ndriver = 'nobody'",
        "cameras.head.driver",
    ),
    (
        "[drivers.sim]\ngroups = ['torso', 'left_arm', 'right_arm', 'neck', 'ears']\n[drivers.sim.zenoh]\nlisten = [7447]",
        "drivers.sim.zenoh.listen",
    ),
    ("robot = 'missing.toml'", "robot"),
    ("[[zenoh]]\nmode = 'peer'", "zenoh"),
]


@pytest.mark.parametrize("text,field", BAD, ids=[f for _, f in BAD])
def test_each_wrong_field_is_named_with_the_file(tmp_path: Path, text: str, field: str) -> None:
    p = write(tmp_path, text + "\n")
    with pytest.raises(DeploymentError) as err:
        load_deployment(p)
    msg = str(err.value)
    assert str(p) in msg and f": {field}" in msg, msg


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DeploymentError, match="not valid TOML"):
        load_deployment(write(tmp_path, "backend = \n"))
    with pytest.raises(DeploymentError, match="no such deployment file"):
        load_deployment(tmp_path / "nope.toml")


def test_layouts_and_keys_reach_the_backend_config(tmp_path: Path) -> None:
    d = load_deployment(write(tmp_path, GOOD + "[groups.neck]\nlayout = 'positions+velocities'\nkey = 'lab/neck_ctrl/commands'\n"))
    cfg = d.backend_config()
    assert cfg.group_layouts["neck"] == "positions+velocities" and cfg.group_layouts["torso"] == "positions"
    assert cfg.command_keys["neck"] == "lab/neck_ctrl/commands"


def test_serve_with_a_bad_file_says_which_field_and_exits_2(tmp_path: Path) -> None:
    p = write(tmp_path, GOOD.replace('connect = ["tcp/127.0.0.1:7447"]', 'connect = "tcp/127.0.0.1:7447"'))
    out = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "serve", "--config", str(p), "--token", "x", "--duration", "1"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr
    assert "zenoh.connect" in out.stderr and str(p) in out.stderr


def test_driver_and_runtime_meet_through_one_file(tmp_path: Path) -> None:
    """``driver sim --config F`` listens where F says; the runtime's backend built from F (serve's path) reaches it."""
    from drivers.testing import DriverProcess, free_port, wait_for
    from kinematics.description import load_description
    from teleop_rt.runtime import RuntimeConfig, build_backend

    port = free_port()
    p = write(
        tmp_path,
        f"""
backend = "zenoh"
[zenoh]
connect = ["tcp/127.0.0.1:{port}"]
[drivers.sim]
groups = ["torso", "left_arm", "right_arm", "neck", "ears"]
watchdog = "hold-last"
hold_last_ms = 2000
[drivers.sim.zenoh]
listen = ["tcp/127.0.0.1:{port}"]
[groups.neck]
layout = "positions+velocities"
""",
    )
    d = load_deployment(p)
    with DriverProcess(["sim", "--config", str(p), "--cameras", "none"]):
        backend = build_backend(load_description(), RuntimeConfig(backend="zenoh", deployment=d))
        backend.connect()
        try:
            wait_for(lambda: backend.read_state() is not None and all(h.alive for h in backend.health()), what="the driver of the file")
            assert [h.name for h in backend.health()] == ["driver.sim", "zenoh.joint_states"]
            import json

            st = json.loads(
                [r.ok for r in backend._session.get("robot/drivers/sim/status", timeout=5.0) if r.ok is not None][0].payload.to_bytes()
            )  # type: ignore[union-attr]
            assert st["watchdog"] == "hold-last"  # the driver took its settings from the file
        finally:
            backend.disconnect()


def test_measure_chain_takes_the_deployment(tmp_path: Path) -> None:
    from drivers.testing import DriverProcess, free_port

    port = free_port()
    p = write(
        tmp_path,
        f"""
backend = "zenoh"
[zenoh]
connect = ["tcp/127.0.0.1:{port}"]
[drivers.sim]
groups = ["torso", "left_arm", "right_arm", "neck", "ears"]
cameras = ["head"]
[drivers.sim.zenoh]
listen = ["tcp/127.0.0.1:{port}"]
""",
    )
    with DriverProcess(["sim", "--config", str(p)]):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "teleop_rt",
                "--log-level",
                "WARNING",
                "measure",
                "chain",
                "--config",
                str(p),
                "--duration",
                "2",
                "--no-realtime",
            ],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=600,
        )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "command_to_state" in out.stdout and str(p) in out.stdout
