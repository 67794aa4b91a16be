"""Dynamixel servos (neck, ears) as a driver process (``teleop-rt driver servo``), on ``dynamixel-sdk``.

Protocol 2.0 servos (X series: XM430, XL430, XL330, ...) in position
control mode on one bus (``port`` at ``baud``). A :class:`ServoBusConfig`
maps each joint of the served groups (default ``neck`` and ``ears``, their
joints and limits from the robot description) to a servo: ``id``,
``zero`` (the tick reading at 0 rad), ``direction`` (+1 or -1) and
``ticks_per_rev`` (4096 for the X series)::

    q [rad] = direction * (ticks - zero) * 2 pi / ticks_per_rev

Every joint's limits must map into ``[0, ticks_per_rev - 1]`` (the
single-turn position mode range), checked at load.

- start: open the port, ping every id (missing ones: an error naming them),
  torque off where the operating mode is not position (3) and set it, write
  goal = present position (no jump), then torque on;
- commands: one Group Sync Write of goal position (116, 4 bytes) per group
  command; velocity feed-forward is accepted and ignored (position mode);
- state: one Group Sync Read of present velocity + present position
  (128..135) per state; a failed read is counted (``bus_errors``) and
  that state is skipped; three in a row -> unhealthy;
- brake (watchdog, stop): goal = the last present position read (hold where it is);
- shutdown: torque off on every servo, then the port is closed. With torque
  off the neck/ears are back-drivable: a head that must not sag needs its
  mechanical design (or run with torque left on: ``torque_off_on_stop=False``).

``dynamixel-sdk`` is an optional extra (``pip install 'teleop-rt[servo]'``),
imported when a :class:`ServoDevice` starts, so the rest of ``drivers``
works without it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.node import DeviceState, DriverNode, FloatArray, NodeConfig
from kinematics.command_follower import CommandFollower, FollowerCounters
from kinematics.description import RobotDescription

log = logging.getLogger(__name__)

ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
POSITION_MODE = 3
VELOCITY_UNIT_RPM = 0.229
BUS_ERRORS_UNHEALTHY = 3


class ServoConfigError(ValueError):
    """A servo config that does not fit the description or the servos."""


class ServoBusError(RuntimeError):
    """The bus or a servo did not answer as expected."""


@dataclass(frozen=True)
class ServoJoint:
    name: str
    id: int
    zero: int = 2048  # ticks at 0 rad
    direction: int = 1  # +1 or -1

    def __post_init__(self) -> None:
        if not 0 <= self.id <= 252:
            raise ServoConfigError(f"joint {self.name}: servo id must be in [0, 252], got {self.id}")
        if self.direction not in (1, -1):
            raise ServoConfigError(f"joint {self.name}: direction must be 1 or -1, got {self.direction}")


@dataclass(frozen=True)
class ServoBusConfig:
    port: str = "/dev/ttyUSB0"
    baud: int = 1_000_000
    joints: tuple[ServoJoint, ...] = ()
    groups: tuple[str, ...] = ("neck", "ears")
    ticks_per_rev: int = 4096
    torque_off_on_stop: bool = True

    def __post_init__(self) -> None:
        ids = [j.id for j in self.joints]
        names = [j.name for j in self.joints]
        if len(set(ids)) != len(ids) or len(set(names)) != len(names):
            raise ServoConfigError(f"servo ids and joint names must be unique: {list(zip(names, ids))}")
        if self.ticks_per_rev <= 0:
            raise ServoConfigError("ticks_per_rev must be > 0")
        for j in self.joints:
            if not 0 <= j.zero < self.ticks_per_rev:
                raise ServoConfigError(f"joint {j.name}: zero must be in [0, {self.ticks_per_rev - 1}], got {j.zero}")

    def to_ticks(self, joint: ServoJoint, q: float) -> int:
        return int(round(joint.zero + joint.direction * q * self.ticks_per_rev / (2 * math.pi)))

    def to_rad(self, joint: ServoJoint, ticks: int) -> float:
        return joint.direction * (ticks - joint.zero) * 2 * math.pi / self.ticks_per_rev


def load_servo_config(path: str | Path, **overrides: Any) -> ServoBusConfig:
    """A :class:`ServoBusConfig` from TOML::

        port = "/dev/ttyUSB0"
        baud = 1000000
        groups = ["neck", "ears"]     # optional
        ticks_per_rev = 4096          # optional
        [joints.neck_yaw]
        id = 1
        zero = 2048                   # optional
        direction = 1                 # optional

    ``overrides`` (e.g. ``port=``) replace the file's values.

    Raises:
        FileNotFoundError: no such file.
        ServoConfigError: bad TOML or values.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"servo config not found: {p}")
    try:
        spec = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ServoConfigError(f"{p}: {exc}") from None
    unknown = set(spec) - {"port", "baud", "groups", "ticks_per_rev", "torque_off_on_stop", "joints"}
    if unknown:
        raise ServoConfigError(f"{p}: unknown keys {sorted(unknown)}")
    joints_spec = spec.get("joints", {})
    if not isinstance(joints_spec, dict) or not joints_spec:
        raise ServoConfigError(f"{p}: needs a [joints.<name>] table per joint")
    joints = []
    for name, j in joints_spec.items():
        if not isinstance(j, dict) or "id" not in j or set(j) - {"id", "zero", "direction"}:
            raise ServoConfigError(f"{p}: [joints.{name}] needs id (and optionally zero, direction), got {j!r}")
        joints.append(ServoJoint(name, int(j["id"]), int(j.get("zero", 2048)), int(j.get("direction", 1))))
    kw: dict[str, Any] = {k: spec[k] for k in ("port", "baud", "ticks_per_rev", "torque_off_on_stop") if k in spec}
    if "groups" in spec:
        kw["groups"] = tuple(spec["groups"])
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return ServoBusConfig(joints=tuple(joints), **kw)


def _import_sdk() -> Any:
    try:
        import dynamixel_sdk
    except ImportError:
        raise ImportError("the servo driver needs dynamixel-sdk: pip install 'teleop-rt[servo]' (or pip install dynamixel-sdk)") from None
    return dynamixel_sdk


_TRIES = 3  # start-up transactions: a lost status packet is tried again, this many times in all


class ServoDevice:
    """The served groups' joints on one Dynamixel bus (a :class:`~drivers.node.JointDevice`)."""

    def __init__(self, description: RobotDescription, config: ServoBusConfig) -> None:
        self.config = config
        unknown = [g for g in config.groups if g not in description.groups]
        if unknown:
            raise ServoConfigError(f"groups {unknown} are not in the robot description (it has {sorted(description.groups)})")
        self.groups: Mapping[str, tuple[str, ...]] = {g: tuple(description.groups[g]) for g in config.groups}
        self.joint_names = tuple(j for g in config.groups for j in description.groups[g])
        by_name = {j.name: j for j in config.joints}
        missing = [n for n in self.joint_names if n not in by_name]
        extra = [n for n in by_name if n not in self.joint_names]
        if missing or extra:
            raise ServoConfigError(f"servo config must map exactly the joints of {list(config.groups)}: missing {missing}, unknown {extra}")
        self.servos = tuple(by_name[n] for n in self.joint_names)
        idx = np.array([description.index(n) for n in self.joint_names], dtype=np.intp)
        self.lower = np.array(description.lower[idx], dtype=np.float64)
        self.upper = np.array(description.upper[idx], dtype=np.float64)
        self.velocity_limit = np.array(description.velocity[idx], dtype=np.float64)
        # The goal positions written to the bus come from a follower stepped at the node's rate (step()), so the
        # servos never get a goal that moves faster than the description's velocity and acceleration limits,
        # whatever the arrival pattern of the commands.
        self._follower = CommandFollower(
            self.lower, self.upper, self.velocity_limit, np.array(description.acceleration[idx], dtype=np.float64)
        )
        self._last_step_ns: int | None = None
        for s, lo, hi in zip(self.servos, self.lower, self.upper):
            t = sorted((config.to_ticks(s, lo), config.to_ticks(s, hi)))
            if t[0] < 0 or t[1] > config.ticks_per_rev - 1:
                raise ServoConfigError(
                    f"joint {s.name}: limits [{lo:.3f}, {hi:.3f}] rad map to ticks {t}, outside [0, {config.ticks_per_rev - 1}]: fix zero"
                )
        self._group_servos = {g: [self.joint_names.index(j) for j in joints] for g, joints in self.groups.items()}
        self._lock = threading.Lock()
        self._port: Any = None
        self._ph: Any = None
        self._reader: Any = None
        self._sdk: Any = None
        self._present = np.zeros(len(self.servos), dtype=np.int64)
        self._have_present = False
        self._errors_in_row = 0
        self.bus_errors = 0
        self._last_error = ""

    # --- bus helpers ------------------------------------------------------------------------

    def _check(self, what: str, result: int, error: int = 0) -> None:
        sdk = self._sdk
        if result != sdk.COMM_SUCCESS:
            raise ServoBusError(f"{what}: {self._ph.getTxRxResult(result)}")
        if error:
            raise ServoBusError(f"{what}: {self._ph.getRxPacketError(error)}")

    def _write1(self, s: ServoJoint, addr: int, value: int, what: str) -> None:
        # A start-up or shutdown transaction whose status packet was lost (a busy host, a noisy bus) is tried
        # again: writing the same register twice is harmless, and one lost packet must not fail the driver.
        for attempt in range(_TRIES):
            result, error = self._ph.write1ByteTxRx(self._port, s.id, addr, value)
            if result == self._sdk.COMM_SUCCESS or attempt == _TRIES - 1:
                break
        self._check(f"{what} on servo {s.id} ({s.name})", result, error)

    def _sync_write_goal(self, indices: Iterable[int], ticks: Iterable[int]) -> None:
        sdk = self._sdk
        writer = sdk.GroupSyncWrite(self._port, self._ph, ADDR_GOAL_POSITION, 4)
        for i, t in zip(indices, ticks):
            writer.addParam(self.servos[i].id, list(int(t).to_bytes(4, "little", signed=True)))
        result = writer.txPacket()
        if result != sdk.COMM_SUCCESS:
            raise ServoBusError(f"sync write goal position: {self._ph.getTxRxResult(result)}")

    def _sync_read(self) -> tuple[np.ndarray, np.ndarray]:
        """(present positions [ticks], present velocities [0.229 rpm]) of every servo."""
        reader = self._reader
        result = reader.txRxPacket()
        if result != self._sdk.COMM_SUCCESS:
            raise ServoBusError(f"sync read present position: {self._ph.getTxRxResult(result)}")
        pos = np.empty(len(self.servos), dtype=np.int64)
        vel = np.empty(len(self.servos), dtype=np.int64)
        for k, s in enumerate(self.servos):
            if not reader.isAvailable(s.id, ADDR_PRESENT_VELOCITY, 8):
                raise ServoBusError(f"sync read: no data from servo {s.id} ({s.name})")
            raw = bytes(reader.data_dict[s.id])
            vel[k] = int.from_bytes(raw[0:4], "little", signed=True)
            pos[k] = int.from_bytes(raw[4:8], "little", signed=True)
        return pos, vel

    # --- JointDevice ------------------------------------------------------------------------

    def start(self) -> None:
        sdk = self._sdk = _import_sdk()
        cfg = self.config
        self._port = sdk.PortHandler(cfg.port)
        self._ph = sdk.PacketHandler(2.0)
        try:
            opened = self._port.openPort()
        except Exception as exc:  # pyserial: SerialException (no such port, permission)
            raise ServoBusError(f"cannot open {cfg.port}: {exc}") from None
        if not opened or not self._port.setBaudRate(cfg.baud):
            raise ServoBusError(f"cannot open {cfg.port} at {cfg.baud} baud")
        try:
            missing = []
            for s in self.servos:
                for _ in range(_TRIES):
                    _, result, error = self._ph.ping(self._port, s.id)
                    if result == sdk.COMM_SUCCESS:
                        break
                if result != sdk.COMM_SUCCESS:
                    missing.append(f"{s.id} ({s.name})")
            if missing:
                raise ServoBusError(f"servos not answering on {cfg.port} at {cfg.baud} baud: {', '.join(missing)}")
            for s in self.servos:
                for _ in range(_TRIES):
                    mode, result, error = self._ph.read1ByteTxRx(self._port, s.id, ADDR_OPERATING_MODE)
                    if result == sdk.COMM_SUCCESS:
                        break
                self._check(f"read operating mode of servo {s.id}", result, error)
                if mode != POSITION_MODE:
                    self._write1(s, ADDR_TORQUE_ENABLE, 0, "torque off (to set the mode)")
                    self._write1(s, ADDR_OPERATING_MODE, POSITION_MODE, "set position mode")
            self._reader = sdk.GroupSyncRead(self._port, self._ph, ADDR_PRESENT_VELOCITY, 8)
            for s in self.servos:
                self._reader.addParam(s.id)
            pos, _ = self._sync_read()
            self._present, self._have_present = pos, True
            self._follower.reset([cfg.to_rad(s, int(t)) for s, t in zip(self.servos, pos)])
            self._last_step_ns = None
            self._sync_write_goal(range(len(self.servos)), pos)  # no jump when torque comes on
            for s in self.servos:
                self._write1(s, ADDR_TORQUE_ENABLE, 1, "torque on")
        except Exception:
            self._port.closePort()
            raise
        log.info("servos %s on %s: torque on, holding", [s.id for s in self.servos], cfg.port)

    def stop(self) -> None:
        if self._port is None:
            return
        with self._lock:
            try:
                if self.config.torque_off_on_stop:
                    for s in self.servos:
                        try:
                            self._write1(s, ADDR_TORQUE_ENABLE, 0, "torque off")
                        except ServoBusError as exc:
                            log.error("%s", exc)
            finally:
                self._port.closePort()
                self._port = None

    def read(self) -> DeviceState | None:
        with self._lock:
            if self._port is None:
                return None
            try:
                pos, vel = self._sync_read()
            except ServoBusError as exc:
                self._bus_error(str(exc))
                return None
            self._present, self._have_present, self._errors_in_row = pos, True, 0
        cfg = self.config
        q = np.array([cfg.to_rad(s, int(t)) for s, t in zip(self.servos, pos)])
        qd = np.array([s.direction * v * VELOCITY_UNIT_RPM * 2 * math.pi / 60.0 for s, v in zip(self.servos, vel)])
        return DeviceState(time.monotonic_ns(), q, qd)

    def command(self, group: str, position: FloatArray, velocity: FloatArray, effective_ns: int | None = None) -> None:
        """Offer the group's command to the follower; :meth:`step` writes the limited goals."""
        idx = self._group_servos[group]
        now = time.monotonic_ns()
        with self._lock:
            f = self._follower
            q, v = f.reference()
            q[idx], v[idx] = position, velocity
            f.submit(q, v, now if effective_ns is None else effective_ns, now)

    def hold(self, groups: Sequence[str]) -> None:
        """Brake: the held groups' goals become the last present positions read (where the servos are, not where
        their goals had got to: a stalled servo is not driven on); the servos stop by their own profile."""
        with self._lock:
            if not self._have_present:
                return
            idx = [i for g in groups for i in self._group_servos[g]]
            self._follower.hold_at(idx, [self.config.to_rad(self.servos[i], int(self._present[i])) for i in idx])
            if set(groups) >= set(self.groups):
                self._follower.brake()

    def step(self) -> None:
        """Write the follower's goal positions (the node calls this at its rate)."""
        now = time.monotonic_ns()
        with self._lock:
            if self._port is None or not self._have_present:
                return
            dt = 0.0 if self._last_step_ns is None else (now - self._last_step_ns) * 1e-9
            self._last_step_ns = now
            q, _ = self._follower.step(now, min(dt, 0.1))
            ticks = [self.config.to_ticks(s, float(x)) for s, x in zip(self.servos, q)]
            try:
                self._sync_write_goal(range(len(self.servos)), ticks)
            except ServoBusError as exc:
                self._bus_error(str(exc))

    @property
    def command_counters(self) -> FollowerCounters:
        with self._lock:
            return replace(self._follower.counters)

    def health(self) -> tuple[bool, str]:
        with self._lock:
            if self._port is None:
                return False, "port closed"
            if self._errors_in_row >= BUS_ERRORS_UNHEALTHY:
                return False, f"{self._errors_in_row} bus errors in a row: {self._last_error}"
            return True, f"{len(self.servos)} servos on {self.config.port}; bus errors {self.bus_errors}"

    def _bus_error(self, message: str) -> None:
        self.bus_errors += 1
        self._errors_in_row += 1
        self._last_error = message
        log.error("servo bus: %s", message)


@dataclass(frozen=True)
class ServoDriverConfig:
    node: NodeConfig = field(default_factory=lambda: NodeConfig(name="servos", rate_hz=100.0))
    bus: ServoBusConfig = ServoBusConfig()


def build_servo_driver(session: Any, description: RobotDescription, config: ServoDriverConfig) -> DriverNode:
    """The servos as a :class:`DriverNode` (not started; the bus opens on start)."""
    device = ServoDevice(description, config.bus)
    node = DriverNode(session, config.node, device)
    node.every(1.0 / config.node.rate_hz, device.step, name="servo-goals")
    return node
