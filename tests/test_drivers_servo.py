"""The Dynamixel servo driver (neck, ears) against a simulated protocol 2.0 bus on a pty; commands over zenoh."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from drivers.dxl_sim import SimulatedServoBus, VirtualServo, crc16, packet
from drivers.node import NodeConfig
from drivers.protocol import decode_joint_state, encode_command
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import RobotDescription

pytest.importorskip("dynamixel_sdk", reason="dynamixel-sdk not installed (pip install 'teleop-rt[servo]')")

from drivers.servo_driver import (  # noqa: E402
    ServoBusConfig,
    ServoConfigError,
    ServoDevice,
    ServoDriverConfig,
    ServoJoint,
    build_servo_driver,
    load_servo_config,
)

TICK = 2 * math.pi / 4096


def joints(description: RobotDescription) -> tuple[ServoJoint, ...]:
    names = [j for g in ("neck", "ears") for j in description.groups[g]]  # from the description, not hard-coded
    # right_ear mounted mirrored: direction -1; zeros around mid-range.
    return tuple(ServoJoint(n, i + 1, 2048 + 10 * i, -1 if n == "right_ear" else 1) for i, n in enumerate(names))


@pytest.fixture()
def bus() -> Iterator[SimulatedServoBus]:
    servos = [VirtualServo(i, "XM430-W350" if i <= 3 else "XL430-W250", position=2000 + 10 * i) for i in range(1, 6)]
    with SimulatedServoBus(servos) as b:
        yield b


def test_crc_and_packet_match_the_spec() -> None:
    # The protocol 2.0 manual's PING example for ID 1: FF FF FD 00 01 03 00 01 19 4E.
    assert packet(1, 0x01) == bytes.fromhex("FFFFFD0001030001194E")
    assert crc16(bytes.fromhex("FFFFFD0001030001")) == 0x4E19


def test_commands_move_the_servos_limits_watchdog_and_torque(
    description: RobotDescription, bus: SimulatedServoBus, pair: tuple[zenoh.Session, zenoh.Session]
) -> None:
    drv, client = pair
    cfg = ServoDriverConfig(
        NodeConfig(name="servos", namespace="t", rate_hz=50.0, watchdog_s=0.2), ServoBusConfig(port=bus.port, joints=joints(description))
    )
    states: list = []
    client.declare_subscriber("t/joint_states", lambda s: states.append(decode_joint_state(s.payload.to_bytes())))
    node = build_servo_driver(drv, description, cfg)
    node.start()
    try:
        # Start: torque on everywhere, goal = where each servo was (no jump).
        for i in range(1, 6):
            assert bus.servo(i).torque and bus.servo(i).goal == 2000 + 10 * i
        neck = description.groups["neck"]
        ears = description.groups["ears"]
        pub_neck = client.declare_publisher("t/neck_controller/commands")
        pub_ears = client.declare_publisher("t/ears_controller/commands")
        q_neck = np.array([0.3, -0.2, 0.1])
        q_ears = np.array([0.5, 0.5])
        sj = {j.name: j for j in joints(description)}

        def expect(name: str, q: float) -> int:
            j = sj[name]
            return round(j.zero + j.direction * q / TICK)

        def arrived() -> bool:
            pub_neck.put(encode_command("neck", q_neck))
            pub_ears.put(encode_command("ears", q_ears))
            targets = [expect(n, q) for n, q in zip(neck + ears, np.r_[q_neck, q_ears])]
            return all(bus.servo(sj[n].id).present == t for n, t in zip(neck + ears, targets))

        wait_for(arrived, what="the servos at the commanded positions")
        assert bus.servo(sj["right_ear"].id).goal < sj["right_ear"].zero < bus.servo(sj["left_ear"].id).goal  # mirrored direction

        def state_close() -> bool:
            if not states:
                return False
            m = states[-1]
            q = dict(zip(m.names, m.position))
            return m.names == neck + ears and all(abs(q[n] - v) <= TICK for n, v in zip(neck + ears, np.r_[q_neck, q_ears]))

        wait_for(state_close, what="joint_states at the commanded positions (ticks -> rad)")

        # Out of limits: rejected, the servo's goal unchanged.
        yaw_id = sj[neck[0]].id
        goal_before = bus.servo(yaw_id).goal
        wait_for(
            lambda: (pub_neck.put(encode_command("neck", np.array([2.5, 0.0, 0.0]))), node.counters.rejected_limits >= 1)[1],
            what="rejection",
        )
        assert bus.servo(yaw_id).goal == goal_before

        # Watchdog: freeze the motion, command a move, go silent: the goal falls back to the present position.
        with bus.lock:
            bus.frozen = True
        present = bus.servo(yaw_id).present
        trips = node.counters.watchdog_trips
        wait_for(
            lambda: (pub_neck.put(encode_command("neck", np.array([-0.4, 0.0, 0.0]))), bus.servo(yaw_id).goal == expect(neck[0], -0.4))[1],
            what="goal",
        )
        wait_for(lambda: node.counters.watchdog_trips > trips and bus.servo(yaw_id).goal == present, what="the watchdog hold")
        st = json.loads(next(iter(client.get("t/drivers/servos/status"))).ok.payload.to_bytes())
        assert st["device_ok"] is True and "neck" in st["held_groups"]
    finally:
        node.stop()
    assert not any(bus.servo(i).torque for i in range(1, 6))  # torque off on shutdown


def test_missing_servo_and_bad_config_are_clear_errors(description: RobotDescription, tmp_path: Path) -> None:
    with SimulatedServoBus([VirtualServo(i) for i in (1, 2, 3, 4)]) as bus:  # no servo 5
        device = ServoDevice(description, ServoBusConfig(port=bus.port, joints=joints(description)))
        with pytest.raises(Exception, match=r"not answering.*5 \(right_ear\)"):
            device.start()
    with pytest.raises(ServoConfigError, match="missing"):
        ServoDevice(description, ServoBusConfig(port="x", joints=joints(description)[:-1]))
    with pytest.raises(ServoConfigError, match="outside"):
        ServoDevice(description, ServoBusConfig(port="x", joints=tuple(ServoJoint(j.name, j.id, 100) for j in joints(description))))
    bad = tmp_path / "bad.toml"
    bad.write_text('port = "x"\n[joints.neck_yaw]\nid = 1\nspeed = 3\n')
    with pytest.raises(ServoConfigError, match="needs id"):
        load_servo_config(bad)


def test_servo_cli_process_with_a_toml_config(description: RobotDescription, bus: SimulatedServoBus, tmp_path: Path) -> None:
    toml = tmp_path / "servos.toml"
    toml.write_text(
        "baud = 1000000\n"
        + "".join(f"[joints.{j.name}]\nid = {j.id}\nzero = {j.zero}\ndirection = {j.direction}\n" for j in joints(description))
    )
    port = free_port()
    proc = DriverProcess(["servo", "--listen", f"tcp/127.0.0.1:{port}", "--namespace", "t", "--config-file", str(toml), "--port", bus.port])
    try:
        proc.start()
        assert all(bus.servo(i).torque for i in range(1, 6))
        assert proc.terminate() == 0
        assert not any(bus.servo(i).torque for i in range(1, 6))
    finally:
        proc.kill()


def test_status_packet_roundtrip_through_the_sdk(bus: SimulatedServoBus) -> None:
    import dynamixel_sdk as sdk

    port = sdk.PortHandler(bus.port)
    ph = sdk.PacketHandler(2.0)
    assert port.openPort()
    try:
        model, result, error = ph.ping(port, 1)
        assert result == sdk.COMM_SUCCESS and error == 0 and model == 1020
        # A value whose bytes contain FF FF FD exercises byte stuffing both ways.
        value = struct.unpack("<i", b"\xff\xff\xfd\x00")[0]
        result, error = ph.write4ByteTxRx(port, 2, 200, value & 0xFFFFFFFF)
        assert result == sdk.COMM_SUCCESS and bus.servo(2).i32(200) == value
        data, result, error = ph.read4ByteTxRx(port, 2, 200)
        assert result == sdk.COMM_SUCCESS and data == value & 0xFFFFFFFF
    finally:
        port.closePort()
