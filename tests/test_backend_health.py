"""ZenohBackend.health(): the cached answer changes exactly when the situation does.

First the cache against the pre-#13 computation (teleop_rt/measure/backend_calls.py, the
benchmark's baseline) over a random walk of situations; then real Zenoh sessions: a test
session plays two drivers (liveliness tokens, JointStates of their own groups) that appear,
go silent, come back and lose their token; last the sim driver process killed and restarted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.backend_health import STATE_COMPONENT, HealthComponents, states_ok_detail
from drivers.protocol import Keys, encode_joint_state
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import ComponentHealth
from teleop_rt.measure.backend_calls import reference_health_components

HANG_S = 60.0
TIMEOUT_S = 0.25
ARMS = ("left_arm", "right_arm")
HEAD = ("torso", "neck", "ears")


def _served(description: RobotDescription) -> dict[str, tuple[str, ...]]:
    return {"arms": ARMS, "head": HEAD, "bare": ()}


def test_the_cache_answers_as_the_old_computation_in_every_situation(description: RobotDescription) -> None:
    """A random walk of liveliness, connection and per-joint receive times: equal answers (but the constant healthy detail)."""
    rng = np.random.default_rng(13)
    groups = {g: description.group_indices(g) for g in description.groups}
    served = _served(description)
    drivers = tuple(served)
    joints = {d: np.array([i for g in served[d] for i in groups[g]], dtype=np.intp) for d in drivers}
    health = HealthComponents(description.joint_names, drivers, joints, TIMEOUT_S)
    n = description.n_joints
    now = 1_000 * 10**9
    timeout_ns = int(TIMEOUT_S * 1e9)
    fresh = np.full(n, now - timeout_ns // 2, dtype=np.int64)
    heard, alive, connected = fresh.copy(), (True, True, False), True
    answers: set[tuple[tuple[bool, str], ...]] = set()
    for step in range(600):
        r = rng.random()
        if r < 0.25:  # a few joints go stale, never heard, fresh again, or exactly at the limit
            idx = rng.choice(n, size=int(rng.integers(1, 8)), replace=False)
            heard[idx] = rng.choice([0, now - timeout_ns - 1, now - timeout_ns, now - 1])
        elif r < 0.35:
            heard = fresh.copy()
        elif r < 0.45:  # a driver's joints all silent (frozen if its token stays)
            heard[joints[str(rng.choice(["arms", "head"]))]] = now - 2 * timeout_ns
        elif r < 0.6:
            alive = tuple(bool(b) for b in rng.integers(0, 2, size=len(drivers)))
        elif r < 0.65:
            connected = not connected
        # r >= 0.65: nothing changed (the steady state: a cache hit)
        view = heard.copy()
        view.setflags(write=False)
        got = health.components(connected, alive, int(view.min()), view, now)
        expected = reference_health_components(
            description.joint_names, groups, dict(zip(drivers, alive)), served, connected, view, now, TIMEOUT_S, lambda: 7
        )
        if expected[-1].alive:  # documented change: the healthy detail is constant (the count is in counters["states"])
            assert expected[-1].detail == "7 states"
            expected[-1] = ComponentHealth(STATE_COMPONENT, True, states_ok_detail(TIMEOUT_S))
        assert got == expected, step
        answers.add(tuple((h.alive, h.detail) for h in got))
    assert len(answers) > 10  # the walk went through many different answers
    details = {detail for answer in answers for _, detail in answer}
    assert any(d.startswith("frozen") for d in details) and "not connected" in details


def test_callers_cannot_change_the_cached_answer(description: RobotDescription) -> None:
    health = HealthComponents(description.joint_names, ("sim",), {}, TIMEOUT_S)
    heard = np.full(description.n_joints, 5 * 10**9, dtype=np.int64)
    first = health.components(True, (True,), int(heard.min()), heard, 5 * 10**9)
    first.clear()
    first.append(ComponentHealth("driver.sim", False, "tampered"))
    again = health.components(True, (True,), int(heard.min()), heard, 5 * 10**9)
    assert [h.name for h in again] == ["driver.sim", STATE_COMPONENT] and all(h.alive for h in again)
    with pytest.raises(AttributeError):
        again[0].alive = False  # type: ignore[misc]  # frozen dataclass: the point of the test


class FakeDrivers:
    """Two drivers played by one real Zenoh session: each its liveliness token and its groups' JointStates at ~200 Hz."""

    def __init__(self, session: Any, description: RobotDescription) -> None:
        self.session = session
        self.keys = Keys("robot")
        self.description = description
        self.pub = session.declare_publisher(self.keys.joint_states)
        self.tokens: dict[str, Any] = {}
        self.talking = {"arms": True, "head": True}
        names = description.joint_names
        self.names = {d: [names[i] for g in groups for i in description.group_indices(g)] for d, groups in (("arms", ARMS), ("head", HEAD))}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def token(self, driver: str, present: bool) -> None:
        if present and driver not in self.tokens:
            self.tokens[driver] = self.session.liveliness().declare_token(self.keys.liveliness(driver))
        elif not present and driver in self.tokens:
            self.tokens.pop(driver).undeclare()

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for driver, names in self.names.items():
                if self.talking[driver]:
                    self.pub.put(encode_joint_state(time.time_ns(), names, np.zeros(len(names)), np.zeros(len(names))))
            time.sleep(0.005)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)
        for d in list(self.tokens):
            self.token(d, False)
        self.pub.undeclare()


@pytest.fixture()
def two_drivers(description: RobotDescription, pair: tuple[Any, Any]) -> Iterator[tuple[FakeDrivers, ZenohBackend]]:
    drivers_session, runtime_session = pair
    fake = FakeDrivers(drivers_session, description)
    cfg = ZenohBackendConfig(drivers=("arms", "head"), driver_groups={"arms": ARMS, "head": HEAD}, images=False, state_timeout_s=TIMEOUT_S)
    backend = ZenohBackend(description, cfg, session=runtime_session)
    try:
        yield fake, backend
    finally:
        backend.disconnect()
        fake.close()


def _by_name(backend: ZenohBackend) -> dict[str, ComponentHealth]:
    return {h.name: h for h in backend.health()}


def test_health_follows_tokens_and_state_streams_over_zenoh(two_drivers: tuple[FakeDrivers, ZenohBackend]) -> None:
    fake, backend = two_drivers
    before = _by_name(backend)
    assert before[STATE_COMPONENT] == ComponentHealth(STATE_COMPONENT, False, "not connected")
    assert before["driver.arms"].detail == "driver not present (no liveliness token)"
    backend.connect()
    silent = _by_name(backend)
    assert not silent["driver.arms"].alive and not silent["driver.head"].alive
    # four named in canonical order, the rest counted
    assert silent[STATE_COMPONENT].detail == "no joint state within 250 ms for torso_yaw, left_joint_1, left_joint_2, left_joint_3 (+16)"

    fake.token("arms", True)
    fake.token("head", True)
    fake.start()
    healthy = wait_for(lambda: (lambda h: h if all(c.alive for c in h) else None)(backend.health()), HANG_S, "both drivers")
    assert healthy[-1] == ComponentHealth(STATE_COMPONENT, True, "every joint heard within 250 ms")
    assert backend.health() == healthy  # the steady state: the same answer, tick after tick

    fake.talking["head"] = False  # its token stays: frozen, by name, and the stale joints named
    frozen = wait_for(lambda: (lambda h: h if not h["driver.head"].alive else None)(_by_name(backend)), HANG_S, "head frozen")
    assert frozen["driver.head"].detail == "frozen: liveliness token present but no joint state within 250 ms"
    assert frozen["driver.arms"].alive
    assert frozen[STATE_COMPONENT].detail == "no joint state within 250 ms for torso_yaw, neck_yaw, neck_pitch, neck_roll (+2)"
    fake.talking["head"] = True
    wait_for(lambda: all(h.alive for h in backend.health()), HANG_S, "head back")

    fake.token("arms", False)  # the token goes, its states go on
    gone = wait_for(lambda: (lambda h: h if not h["driver.arms"].alive else None)(_by_name(backend)), HANG_S, "arms token gone")
    assert gone["driver.arms"].detail == "driver not present (no liveliness token)" and gone[STATE_COMPONENT].alive
    fake.token("arms", True)
    wait_for(lambda: all(h.alive for h in backend.health()), HANG_S, "arms token back")

    backend.disconnect()
    after = _by_name(backend)
    assert after[STATE_COMPONENT].detail == "not connected" and not after["driver.arms"].alive


def test_a_killed_driver_process_is_reported_and_its_restart_seen(description: RobotDescription) -> None:
    port = free_port()
    args = ["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]
    cfg = ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",), driver_groups={"sim": tuple(description.groups)}, images=False)
    backend = ZenohBackend(description, cfg)
    proc = DriverProcess(args)
    try:
        proc.start()
        backend.connect()
        wait_for(lambda: all(h.alive for h in backend.health()), HANG_S, "the sim driver", backend.health)
        proc.sigkill()
        dead = wait_for(lambda: (lambda h: h if not h["driver.sim"].alive else None)(_by_name(backend)), HANG_S, "the token gone")
        assert dead["driver.sim"].detail in (
            "driver not present (no liveliness token)",
            "frozen: liveliness token present but no joint state within 250 ms",
        )
        wait_for(lambda: _by_name(backend)["driver.sim"].detail == "driver not present (no liveliness token)", HANG_S, "no token")
        wait_for(lambda: not _by_name(backend)[STATE_COMPONENT].alive, HANG_S, "its joints stale (250 ms after the token)")
        assert _by_name(backend)["driver.sim"].detail == "driver not present (no liveliness token)"
        proc.start()  # the same port: the backend reconnects
        wait_for(lambda: all(h.alive for h in backend.health()), HANG_S, "the restarted driver", backend.health)
    finally:
        backend.disconnect()
        proc.kill()
