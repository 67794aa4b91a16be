"""The secured deployment: TLS + user/password + ACL (config/zenoh/secure-*.json5), throwaway certificates.

A router (Python session in router mode), the sim driver as user ``driver``
(separate process), the runtime as user ``runtime``. A session without
credentials cannot even connect; an authenticated non-runtime user's
commands are dropped by the ACL: nothing moves, nothing is executed.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.protocol import encode_command
from drivers.session import CONFIG_DIR, session_config
from drivers.testing import DriverProcess, free_port, make_test_certs, wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import JointCommand

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make throwaway certificates")


def client_settings(d: Path, user: str | None, password: str | None) -> dict[str, object]:
    out: dict[str, object] = {"transport/link/tls/root_ca_certificate": str(d / "ca.pem")}
    if user is not None:
        out |= {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}
    return out


def status(session: zenoh.Session) -> dict:
    replies = [r.ok for r in session.get("robot/drivers/sim/status", timeout=5.0) if r.ok is not None]
    assert replies
    return json.loads(replies[0].payload.to_bytes())


def test_only_the_runtime_can_move_the_robot(tmp_path: Path, description: RobotDescription) -> None:
    make_test_certs(tmp_path)
    (tmp_path / "users.txt").write_text("runtime:rt-secret\ndriver:drv-secret\ncamera:cam-secret\n")
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    router = zenoh.open(
        session_config(
            CONFIG_DIR / "secure-router.json5",
            listen=[endpoint],
            extra={
                "transport/link/tls/listen_private_key": str(tmp_path / "router.key"),
                "transport/link/tls/listen_certificate": str(tmp_path / "router.pem"),
                "transport/auth/usrpwd/dictionary_file": str(tmp_path / "users.txt"),
            },
        )
    )
    # The driver's config file: secure-client.json5 with this test's CA, endpoint and the driver's credentials.
    driver_cfg = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(tmp_path / "ca.pem")}},
            "auth": {"usrpwd": {"user": "driver", "password": "drv-secret"}},
        },
    }
    (tmp_path / "driver.json5").write_text(json.dumps(driver_cfg))
    proc = DriverProcess(["sim", "--zenoh-config", str(tmp_path / "driver.json5"), "--cameras", "none"])
    backend = ZenohBackend(
        description,
        ZenohBackendConfig(
            config_path=str(CONFIG_DIR / "secure-client.json5"),
            connect=(endpoint,),
            session_extra=client_settings(tmp_path, "runtime", "rt-secret"),
        ),
    )
    camera = None
    try:
        proc.start()
        backend.connect()
        wait_for(lambda: backend.read_state() is not None and all(h.alive for h in backend.health()))
        # No credentials, or wrong ones: the session cannot even be opened.
        for user, pw in ((None, None), ("runtime", "guess")):
            with pytest.raises(zenoh.ZError):
                zenoh.open(
                    session_config(CONFIG_DIR / "secure-client.json5", connect=[endpoint], extra=client_settings(tmp_path, user, pw))
                )
        # An authenticated non-runtime user: sees the robot, cannot command it.
        camera = zenoh.open(
            session_config(CONFIG_DIR / "secure-client.json5", connect=[endpoint], extra=client_settings(tmp_path, "camera", "cam-secret"))
        )
        before = status(camera)
        i = description.index("neck_yaw")
        q0 = float(backend.read_state().position[i])  # type: ignore[union-attr]
        pub = camera.declare_publisher("robot/neck_controller/commands")
        for _ in range(50):
            pub.put(encode_command("neck", np.array([q0 + 0.3, 0.0, 0.0])))
            time.sleep(0.005)
        time.sleep(0.2)
        after = status(camera)
        assert after["received"] == before["received"] and after["applied"] == before["applied"]
        assert abs(float(backend.read_state().position[i]) - q0) < 0.01  # type: ignore[union-attr]
        # The runtime can.
        goal = np.array(backend.read_state().position)  # type: ignore[union-attr]
        goal[i] = q0 + 0.3

        def moved() -> bool:
            backend.send_command(JointCommand(time.monotonic_ns(), goal, np.zeros(description.n_joints)))
            return abs(float(backend.read_state().position[i]) - goal[i]) < 0.02  # type: ignore[union-attr]

        wait_for(moved)
        assert status(camera)["applied"] > after["applied"]
    finally:
        if camera is not None:
            camera.close()
        backend.disconnect()
        proc.kill()
        router.close()
