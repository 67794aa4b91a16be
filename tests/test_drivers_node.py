"""The driver-node framework in-process: a fake joint device, two loopback peers, no physics."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import zenoh

from drivers.node import DeviceState, DriverNode, NodeConfig
from drivers.protocol import Attachment, decode_joint_state, encode_command, encode_float64_array, sample_attachment
from drivers.testing import DriverProcess, free_port, wait_for


class FakeDevice:
    """Two groups: 'a' (2 joints, +-1 rad) and 'b' (1 joint, +-0.5 rad)."""

    joint_names = ("a1", "a2", "b1")
    groups = {"a": ("a1", "a2"), "b": ("b1",)}
    lower = np.array([-1.0, -1.0, -0.5])
    upper = np.array([1.0, 1.0, 0.5])
    velocity_limit = np.array([2.0, 2.0, 2.0])

    def __init__(self) -> None:
        self.q = np.zeros(3)
        self.commands: list[tuple[str, list[float], list[float]]] = []
        self.holds: list[tuple[str, ...]] = []
        self.started = self.stopped = False

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.stopped = True

    def read(self) -> DeviceState:
        return DeviceState(time.monotonic_ns(), self.q.copy(), np.zeros(3))

    def command(self, group: str, position: np.ndarray, velocity: np.ndarray, effective_ns: int | None = None) -> None:
        idx = [self.joint_names.index(j) for j in self.groups[group]]
        self.q[idx] = position
        self.commands.append((group, position.tolist(), velocity.tolist()))

    def hold(self, groups) -> None:  # type: ignore[no-untyped-def]
        self.holds.append(tuple(groups))

    def health(self) -> tuple[bool, str]:
        return True, "fake"


def start_node(session: zenoh.Session, **cfg: object) -> tuple[DriverNode, FakeDevice]:
    device = FakeDevice()
    node = DriverNode(session, NodeConfig(name="fake", namespace="t", **cfg), device, own_session=False)  # type: ignore[arg-type]
    return node.start(), device


def test_commands_in_state_out_with_ack_liveliness_and_status(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    drv, client = pair
    alive: list[str] = []
    client.liveliness().declare_subscriber("t/drivers/*", lambda s: alive.append(str(s.kind)), history=True)
    states: list[tuple[object, Attachment | None]] = []
    client.declare_subscriber("t/joint_states", lambda s: states.append((decode_joint_state(s.payload.to_bytes()), sample_attachment(s))))
    node, device = start_node(drv, watchdog_s=10.0)
    try:
        wait_for(lambda: bool(alive) and bool(states))
        assert device.started and "PUT" in alive[0]
        pub = client.declare_publisher("t/a_controller/commands")
        wait_for(
            lambda: (
                pub.put(encode_command("a", np.array([0.5, -0.5])), attachment=Attachment(7, time.time_ns()).encode()),
                len(device.commands) > 0,
            )[1]
        )
        wait_for(lambda: any(att is not None and att.ack == 7 for _, att in states))
        msg = next(m for m, att in states if att is not None and att.ack == 7)
        assert msg.names == ("a1", "a2", "b1") and msg.position[:2].tolist() == [0.5, -0.5]  # type: ignore[attr-defined]
        status = json.loads(next(iter(client.get("t/drivers/fake/status"))).ok.payload.to_bytes())
        assert status["applied"] >= 1 and status["rejected"] == 0 and "a" not in status["held_groups"]
    finally:
        node.stop()
    wait_for(lambda: any("DELETE" in k for k in alive))  # the token went with the node
    assert device.stopped and device.holds[-1] == ("a", "b")  # held on stop


def test_watchdog_holds_a_group_that_goes_silent(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    drv, client = pair
    node, device = start_node(drv, watchdog_s=0.05)
    try:
        pub = client.declare_publisher("t/b_controller/commands")
        wait_for(lambda: (pub.put(encode_command("b", np.array([0.2]))), len(device.commands) > 0)[1])
        wait_for(lambda: node.counters.watchdog_trips >= 1)
        assert ("b",) in device.holds  # only the group that was commanded and went silent
        assert "b" in node.status()["held_groups"]
    finally:
        node.stop()


def test_reject_or_clamp_out_of_limit_commands(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    drv, client = pair
    node, device = start_node(drv, watchdog_s=10.0)
    try:
        pub = client.declare_publisher("t/b_controller/commands")
        wait_for(lambda: (pub.put(encode_float64_array(np.array([0.9]))), node.counters.rejected_limits > 0)[1])
        pub.put(encode_float64_array(np.array([0.1, 0.2, 0.3])))  # wrong size
        pub.put(encode_float64_array(np.array([np.inf])))
        pub.put(b"nonsense")
        wait_for(lambda: node.counters.rejected_malformed >= 3)
        assert device.commands == []  # nothing executed
    finally:
        node.stop()
    node, device = start_node(drv, watchdog_s=10.0, out_of_limits="clamp")
    try:
        pub = client.declare_publisher("t/b_controller/commands")
        wait_for(lambda: (pub.put(encode_float64_array(np.array([0.9]))), len(device.commands) > 0)[1])
        assert device.commands[0][1] == [0.5] and node.counters.clamped >= 1
    finally:
        node.stop()


class ThreadRecordingDevice(FakeDevice):
    """Records which thread applied each command."""

    def __init__(self) -> None:
        super().__init__()
        self.threads: list[tuple[str, int]] = []

    def command(self, group: str, position: np.ndarray, velocity: np.ndarray, effective_ns: int | None = None) -> None:
        self.threads.append((group, threading.get_ident()))
        super().command(group, position, velocity, effective_ns)


def test_a_ticks_group_commands_are_handled_in_put_order_on_the_receiving_thread(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    # A tick's group messages, put back to back, are handled one after the other in the order they were put, on
    # the Zenoh thread that received them: not each on a Python thread of its own subscriber (zenoh-python's
    # default), where the groups of one tick contended with each other and with the acknowledging state.
    drv, client = pair
    device = ThreadRecordingDevice()
    node = DriverNode(drv, NodeConfig(name="fake", namespace="t", watchdog_s=10.0), device, own_session=False).start()  # type: ignore[arg-type]
    acks: list[int] = []
    client.declare_subscriber("t/joint_states", lambda s: acks.append(getattr(sample_attachment(s), "ack", 0) or 0))
    try:
        pub_a = client.declare_publisher("t/a_controller/commands")
        pub_b = client.declare_publisher("t/b_controller/commands")
        warm_up = np.array([-0.1, 0.0])  # routed yet? (some of these may still arrive after the ticks' first ones: left out below)
        wait_for(
            lambda: (pub_a.put(encode_command("a", warm_up), attachment=Attachment(1, time.time_ns()).encode()), acks and max(acks) >= 1)[1]
        )
        ticks = 30
        for seq in range(2, 2 + ticks):
            att = Attachment(seq, time.time_ns()).encode()
            pub_a.put(encode_command("a", np.array([0.01 * seq, 0.0])), attachment=att)
            pub_b.put(encode_command("b", np.array([0.01 * seq])), attachment=att)
            time.sleep(0.002)
        wait_for(lambda: max(acks) >= 1 + ticks and sum(c[1][0] > 0 for c in device.commands) >= 2 * ticks)
        ticks_applied = [(c, t) for c, t in zip(device.commands, device.threads) if c[1][0] > 0]
        assert [c[0] for c, _ in ticks_applied] == ["a", "b"] * ticks  # in put order
        assert [c[1][0] for c, _ in ticks_applied[::2]] == [0.01 * seq for seq in range(2, 2 + ticks)]
        by_thread: dict[int, set[str]] = {}
        for _, (group, ident) in ticks_applied:
            by_thread.setdefault(ident, set()).add(group)
        assert any(groups == {"a", "b"} for groups in by_thread.values())  # not one thread per group
    finally:
        node.stop()


def test_sim_driver_process_stops_cleanly_on_sigterm() -> None:
    port = free_port()
    proc = DriverProcess(["sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"])
    try:
        proc.start()
        assert proc.terminate(timeout_s=20) == 0
        assert any("stopped" in line for line in proc.output)
    finally:
        proc.kill()
