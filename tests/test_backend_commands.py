"""ZenohBackend.send_command on a real Zenoh session: clipped to the limits on the wire, bad commands refused with nothing sent.

A second session subscribes to every group's command key, as a driver would, and decodes what arrives.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.protocol import Keys, decode_command, sample_attachment
from drivers.testing import wait_for
from kinematics.description import RobotDescription
from kinematics.robot_interface import BackendError, JointCommand

HANG_S = 60.0


class Wire:
    """What a driver would receive: per seq, group -> (positions, velocities)."""

    def __init__(self, session: Any, description: RobotDescription) -> None:
        self.description = description
        self.lock = threading.Lock()
        self.by_seq: dict[int, dict[str, tuple[np.ndarray, np.ndarray | None]]] = {}
        self.subs = [session.declare_subscriber(Keys("robot").commands(g), self._on(g)) for g in description.groups]

    def _on(self, group: str) -> Any:
        n = len(self.description.groups[group])

        def on_sample(sample: Any) -> None:
            att = sample_attachment(sample, command=True)
            decoded = decode_command(sample.payload.to_bytes(), n, group)
            with self.lock:
                self.by_seq.setdefault(att.seq if att is not None else -1, {})[group] = decoded

        return on_sample

    def command(self, seq: int) -> tuple[np.ndarray, np.ndarray]:
        """The canonical-order positions and velocities of ``seq`` once every group's message is in."""
        d = self.description
        wait_for(lambda: len(self.by_seq.get(seq, {})) == len(d.groups), HANG_S, f"every group of seq {seq}")
        q, v = np.full(d.n_joints, np.nan), np.full(d.n_joints, np.nan)
        for g, (gq, gv) in self.by_seq[seq].items():
            idx = d.group_indices(g)
            q[idx] = gq
            v[idx] = gv if gv is not None else np.nan
        return q, v


@pytest.fixture()
def wired(description: RobotDescription, pair: tuple[Any, Any]) -> Iterator[tuple[ZenohBackend, Wire]]:
    driver_session, runtime_session = pair
    wire = Wire(driver_session, description)
    backend = ZenohBackend(description, ZenohBackendConfig(drivers=(), images=False, velocity_feedforward=True), session=runtime_session)
    backend.connect()
    try:
        # the route is up once a command gets through (a newer one is sent on every poll: any seq will do)
        wait_for(
            lambda: (backend.send_command(JointCommand(0, description.rest, np.zeros(description.n_joints))), bool(wire.by_seq))[1],
            HANG_S,
            "the command route",
        )
        yield backend, wire
    finally:
        backend.disconnect()
        for sub in wire.subs:
            sub.undeclare()


def test_out_of_limit_commands_are_clipped_on_the_wire(description: RobotDescription, wired: tuple[ZenohBackend, Wire]) -> None:
    backend, wire = wired
    d = description
    q = np.where(np.arange(d.n_joints) % 2 == 0, d.upper + 1.0, d.lower - 1e6)  # beyond every limit, both sides
    v = np.where(np.arange(d.n_joints) % 3 == 0, 1e9, -1e9)
    sent = backend.send_command(JointCommand(1, q, v, effective_ns=123))
    np.testing.assert_array_equal(sent.position, np.clip(q, d.lower, d.upper))
    np.testing.assert_array_equal(sent.velocity, np.clip(v, -d.velocity, d.velocity))
    got_q, got_v = wire.command(backend.last_seq)
    np.testing.assert_array_equal(got_q, sent.position)
    np.testing.assert_array_equal(got_v, sent.velocity)
    assert np.all(got_q >= d.lower) and np.all(got_q <= d.upper) and np.all(np.abs(got_v) <= d.velocity)
    assert sent.effective_ns == 123 and sent.stamp_ns == 1


@pytest.mark.parametrize(
    "bad",
    [
        "nan position",
        "inf position",
        "-inf velocity",
        "short",
        "long velocity",
        "2-d",
        "text",
        "none",
    ],
)
def test_a_bad_command_is_refused_and_nothing_is_sent(description: RobotDescription, wired: tuple[ZenohBackend, Wire], bad: str) -> None:
    backend, wire = wired
    n = description.n_joints
    q, v = description.rest.copy(), np.zeros(n)
    position: Any = q
    velocity: Any = v
    if bad == "nan position":
        q[3] = np.nan
    elif bad == "inf position":
        q[0] = np.inf
    elif bad == "-inf velocity":
        v[n - 1] = -np.inf
    elif bad == "short":
        position = q[:-1]
    elif bad == "long velocity":
        velocity = np.zeros(n + 1)
    elif bad == "2-d":
        position = q.reshape(1, n)
    elif bad == "text":
        position = ["a"] * n
    elif bad == "none":
        velocity = None
    seq, commands = backend.last_seq, backend.counters["commands"]
    with pytest.raises(BackendError, match="malformed command"):
        backend.send_command(JointCommand(1, position, velocity))
    assert backend.last_seq == seq and backend.counters["commands"] == commands
    backend.send_command(JointCommand(2, description.rest, np.zeros(n)))  # the next good one is the next seq on the wire
    assert backend.last_seq == seq + 1
    wire.command(seq + 1)
    assert seq + 2 not in wire.by_seq


def test_any_float_input_is_taken_by_value_and_returned_read_only(description: RobotDescription, wired: tuple[ZenohBackend, Wire]) -> None:
    backend, wire = wired
    n = description.n_joints
    base = np.clip(description.rest + 0.01, description.lower, description.upper)
    inputs: list[tuple[Any, Any]] = [
        (base.tolist(), [0.0] * n),  # lists
        (base.astype(np.float32), np.zeros(n, dtype=np.float32)),
        (base.astype(">f8"), np.zeros(n, dtype=">f8")),  # big-endian doubles
        (np.repeat(base, 2)[::2], np.zeros(2 * n)[::2]),  # strided views
    ]
    for position, velocity in inputs:
        sent = backend.send_command(JointCommand(1, position, velocity))
        for a in (sent.position, sent.velocity):
            assert a.dtype == np.float64 and a.shape == (n,) and not a.flags.writeable
        np.testing.assert_allclose(sent.position, np.asarray(position, dtype=np.float64))
        np.testing.assert_array_equal(wire.command(backend.last_seq)[0], sent.position)
    caller = base.copy()
    sent = backend.send_command(JointCommand(1, caller, np.zeros(n)))
    caller[:] = 0.5  # the caller reuses its buffer: what was sent does not change
    np.testing.assert_array_equal(sent.position, base)
    np.testing.assert_array_equal(wire.command(backend.last_seq)[0], base)


def test_the_eye_parameters_reach_the_display_key_from_the_publisher_thread(
    description: RobotDescription, wired: tuple[ZenohBackend, Wire], pair: tuple[Any, Any]
) -> None:
    from drivers.protocol import decode_eye_params
    from kinematics.robot_interface import Expression
    from kinematics.targets import EyeParams

    backend, _ = wired
    got: list[tuple[np.ndarray, np.ndarray]] = []
    sub = pair[0].declare_subscriber(Keys("robot").eye_display, lambda s: got.append(decode_eye_params(s.payload.to_bytes())))
    try:
        left, right = EyeParams(upper_lid=-0.3, gaze_x=0.5), EyeParams(scale=0.4, rotation=-0.2)
        # the subscriber's route may take a moment: each round hands a new message to the publisher thread
        wait_for(lambda: (backend.set_expression(Expression(left, right)), bool(got))[1], HANG_S, "the eye parameters")
        assert np.array_equal(got[-1][0], left.as_array()) and np.array_equal(got[-1][1], right.as_array())
    finally:
        sub.undeclare()
