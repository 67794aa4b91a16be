"""The secured ACL (config/zenoh/secure-router.json5) under each user: what each may and may not do.

Real sessions over TLS + user/password: a router (in this process, router mode), the sim
driver as user ``driver`` in its own process, an observer as user ``runtime``, and a
foreign session per user written with plain zenoh + rosbags (no project code on the wire
side). Only drivers publish states and declare driver tokens, only the runtime publishes
commands, a viewer reads only; every refusal is shown against a positive control that
proves the observer would have seen it.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from drivers.protocol import typestore
from drivers.session import CONFIG_DIR, session_config
from drivers.testing import DriverProcess, free_port, make_test_certs, wait_for

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make throwaway certificates")

USERS = {"runtime": "rt-secret", "driver": "drv-secret", "servos": "srv-secret", "viewer": "view-secret"}
MARK_SEC = 7  # fake states carry this stamp (seconds): the real driver's stamps are on today's clock


class Setup:
    def __init__(self, d: Path, endpoint: str) -> None:
        self.d, self.endpoint = d, endpoint
        self.sessions: list[zenoh.Session] = []

    def client(self, user: str) -> zenoh.Session:
        """A plain zenoh client session as ``user``, configured by hand (no teleop-rt session helper)."""
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(self.d / "ca.pem")))
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(USERS[user]))
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Setup]:
    d = tmp_path_factory.mktemp("acl")
    make_test_certs(d)
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    endpoint = f"tls/localhost:{free_port()}"
    router = zenoh.open(
        session_config(
            CONFIG_DIR / "secure-router.json5",
            listen=[endpoint],
            extra={
                "transport/link/tls/listen_private_key": str(d / "router.key"),
                "transport/link/tls/listen_certificate": str(d / "router.pem"),
                "transport/auth/usrpwd/dictionary_file": str(d / "users.txt"),
            },
        )
    )
    driver_cfg = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(d / "ca.pem")}},
            "auth": {"usrpwd": {"user": "driver", "password": USERS["driver"]}},
        },
    }
    (d / "driver.json5").write_text(json.dumps(driver_cfg))
    proc = DriverProcess(["sim", "--zenoh-config", str(d / "driver.json5"), "--cameras", "none"])
    st = Setup(d, endpoint)
    try:
        proc.start()
        yield st
    finally:
        for s in st.sessions:
            s.close()
        proc.kill()
        router.close()


def fake_state(names: list[str]) -> bytes:
    ts = typestore()
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=MARK_SEC, nanosec=0), frame_id="")
    msg = T["sensor_msgs/msg/JointState"](
        header=header, name=names, position=np.full(len(names), 0.5), velocity=np.zeros(len(names)), effort=np.zeros(0)
    )
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def neck_command(yaw: float) -> bytes:
    ts = typestore()
    T = ts.types
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[T["std_msgs/msg/MultiArrayDimension"](label="neck", size=3, stride=3)], data_offset=0)
    return bytes(
        ts.serialize_cdr(
            T["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.array([yaw, 0.0, 0.0])), "std_msgs/msg/Float64MultiArray"
        )
    )


class Observer:
    """The runtime's view: joint states (real and marked fakes), liveliness tokens, the sim driver's status."""

    def __init__(self, session: zenoh.Session) -> None:
        self.s = session
        self.states: list[tuple[int, list[str], float]] = []
        ts = typestore()

        def on_state(sample: zenoh.Sample) -> None:
            m = ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/JointState")
            self.states.append((int(m.header.stamp.sec), list(m.name), float(m.position[0]) if len(m.position) else 0.0))

        self.tokens: list[str] = []
        self._sub = session.declare_subscriber("robot/joint_states", on_state)
        self._live = session.liveliness().declare_subscriber("robot/drivers/*", lambda s: self.tokens.append(str(s.key_expr)), history=True)

    def fakes(self) -> int:
        return sum(1 for sec, _, _ in self.states if sec == MARK_SEC)

    def token_alive(self, name: str) -> bool:
        return any(r.ok is not None for r in self.s.liveliness().get(f"robot/drivers/{name}", timeout=2.0))

    def status(self, name: str = "sim") -> dict[str, Any]:
        oks = [r.ok for r in self.s.get(f"robot/drivers/{name}/status", timeout=5.0) if r.ok is not None]
        return json.loads(oks[0].payload.to_bytes()) if oks else {}


def try_everything(s: zenoh.Session, name: str) -> list[Any]:
    """Put 10 marked fake states, declare a driver token and a status queryable as ``name``, put 10 neck commands."""
    names = ["neck_yaw", "neck_pitch", "neck_roll"]
    pub = s.declare_publisher("robot/joint_states")
    for _ in range(10):
        pub.put(fake_state(names))
        time.sleep(0.01)
    token = s.liveliness().declare_token(f"robot/drivers/{name}")
    queryable = s.declare_queryable(f"robot/drivers/{name}/status", lambda q: q.reply(q.key_expr, json.dumps({"name": name})))
    cmd = s.declare_publisher("robot/neck_controller/commands")
    for _ in range(10):
        cmd.put(neck_command(0.3))
        time.sleep(0.01)
    return [pub, token, queryable, cmd]


@pytest.mark.parametrize("user", ["viewer", "runtime"])
def test_only_drivers_may_publish_states_and_declare_driver_tokens(setup: Setup, user: str) -> None:
    obs = Observer(setup.client("runtime"))
    wait_for(lambda: obs.token_alive("sim") and len(obs.states) > 5, what="the sim driver through the router")
    before = obs.status()
    assert before, "no status from the sim driver"
    foreign = setup.client(user)
    held = try_everything(foreign, f"impostor_{user}")
    # The positive control: a driver user doing the same is heard (so silence below is the ACL, not the test).
    control = setup.client("servos")
    held += try_everything(control, "control")
    wait_for(lambda: obs.fakes() >= 10 and obs.token_alive("control"), what="the driver user's fake states and token")
    time.sleep(0.3)  # anything from the foreign session would have come by now (it was sent first)
    assert obs.fakes() == 10, f"{obs.fakes() - 10} fake states from {user} reached the runtime"
    assert not obs.token_alive(f"impostor_{user}")
    assert not any(k.endswith(f"impostor_{user}") for k in obs.tokens), obs.tokens
    assert obs.status(f"impostor_{user}") == {}, "a non-driver answered a driver status query"
    assert obs.status("control")["name"] == "control"
    after = obs.status()
    if user == "runtime":  # the runtime's commands are the ones that pass (10 here)
        assert after["received"] - before["received"] >= 10
    else:
        assert after["received"] == before["received"], "a viewer's command reached the driver"
    for e in held:
        e.undeclare()


def test_drivers_and_viewers_cannot_command_and_a_wildcard_put_moves_nothing(setup: Setup) -> None:
    obs = Observer(setup.client("runtime"))
    wait_for(lambda: obs.token_alive("sim") and len(obs.states) > 5, what="the sim driver")
    before = obs.status()
    for user in ("viewer", "servos"):
        pub = setup.client(user).declare_publisher("robot/neck_controller/commands")
        for _ in range(10):
            pub.put(neck_command(0.3))
            time.sleep(0.01)
    rt = setup.client("runtime")
    rt.put("robot/**", neck_command(0.3))  # a wildcard put: inside no allowed key expression
    rt.put("robot/neck_controller/commands", neck_command(0.0))  # the control: this one passes
    wait_for(lambda: obs.status()["received"] > before["received"], what="the runtime's command")
    time.sleep(0.3)
    after = obs.status()
    assert after["received"] - before["received"] == 1, (before, after)
    assert after["rejected_key"] == before["rejected_key"]  # the wildcard never even reached the driver


@pytest.mark.parametrize("user,permitted", [("runtime", True), ("viewer", False)])
def test_check_says_whether_this_sessions_commands_are_permitted(setup: Setup, user: str, permitted: bool) -> None:
    from drivers.deployment import load_deployment
    from teleop_rt.check import run_check

    cfg = {
        "mode": "client",
        "connect": {"endpoints": [setup.endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(setup.d / "ca.pem")}},
            "auth": {"usrpwd": {"user": user, "password": USERS[user]}},
        },
    }
    (setup.d / f"{user}.json5").write_text(json.dumps(cfg))
    path = setup.d / f"deploy-{user}.toml"
    path.write_text(
        f'backend = "zenoh"\n[zenoh]\nconfig = "{user}.json5"\n[drivers.sim]\ngroups = ["torso", "left_arm", "right_arm", "neck", "ears"]\n'
    )
    report = run_check(load_deployment(path), timeout_s=10.0)
    assert report.detail["commands"]["sim"]["permitted"] is permitted, report.text()
    assert report.ok is permitted, report.text()
    if not permitted:
        assert any("ACL" in f for f in report.failures)
