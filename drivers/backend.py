"""`ZenohBackend`: the runtime side of the driver protocol, a :class:`RobotBackend`.

``teleop-rt serve --backend zenoh`` drives whatever drivers are present
through it; the control loop cannot tell it from the in-process stand-in.

Never blocks the loop:

- Zenoh callbacks (Zenoh's threads) decode each joint state, merge it by
  joint name into a fresh canonical-order :class:`JointState` and swap one
  reference (:class:`drivers.joint_state.JointStateAssembler`, which refuses
  and counts malformed, non-finite and out-of-order ones); :meth:`read_state`
  returns that reference.
- :meth:`send_command` validates and clips; the publisher thread
  (:mod:`drivers.command_publisher`) splits per group, encodes
  (:mod:`drivers.wire_commands`) and puts on publishers declared at
  :meth:`connect` (a Zenoh put does not wait for the network; congestion
  drops, it never blocks).
- camera frames are kept as received (JPEG) and decoded on the first
  :meth:`latest_frame` call that wants them, in the caller's thread (the
  video thread, not the loop).

Clock: :meth:`ZenohBackend.estimate_clock_offset` measures a driver's wire
clock against ours (NTP-style exchanges on its ``<ns>/drivers/<name>/clock``
queryable, :mod:`drivers.clock_sync`); blocking, for tools and benchmarks.

Health: one component per required driver (``driver.<name>``, alive while
its liveliness token exists; a killed driver process loses it within
milliseconds on loopback) and ``zenoh.joint_states`` (every joint of the
description heard within ``state_timeout_s``: the signal for drivers that
declare no token, e.g. ros2_kortex behind zenoh-bridge-ros2dds). Any
``alive=False`` makes the supervisor hold and report the fault; when the
driver returns, the components come back alive and the loop waits for the
operator to re-engage. Called every tick, it answers from a cache
(:mod:`drivers.backend_health`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from drivers.backend_health import STATE_COMPONENT as STATE_COMPONENT  # re-exported: the component's name
from drivers.backend_health import HealthComponents
from drivers.clock_sync import ClockOffset, ClockQueryError, measure_clock_offset
from drivers.command_publisher import CommandPublisher, OutgoingCommand
from drivers.imaging import decode_jpeg
from drivers.joint_state import JointStateAssembler
from drivers.protocol import (
    Attachment,
    Keys,
    ProtocolError,
    decode_camera_info,
    decode_compressed_image,
    decode_pose_stamped,
    sample_attachment,
)
from drivers.session import default_driver_endpoints, session_config, undeclare_all
from drivers.wire_commands import CommandEncoder, EyeParamsEncoder
from kinematics.description import RobotDescription
from kinematics.robot_interface import (
    BackendError,
    CameraFrame,
    CameraIntrinsics,
    CommandAck,
    ComponentHealth,
    Expression,
    JointCommand,
    JointState,
)
from kinematics.support.clock import WireClock
from kinematics.targets import Pose

log = logging.getLogger(__name__)

_F64 = np.dtype(np.float64)
_all = np.logical_and.reduce
_isfinite = np.isfinite
_minimum = np.minimum
_maximum = np.maximum
_new_tuple = tuple.__new__


@dataclass(frozen=True)
class ZenohBackendConfig:
    """How the runtime reaches its drivers."""

    namespace: str = "robot"
    config_path: str | None = None  # a Zenoh JSON5 config (default: config/zenoh/peer-loopback.json5)
    mode: str | None = None  # overrides the file's mode
    connect: tuple[str, ...] | None = field(default_factory=default_driver_endpoints)  # None: the file's
    listen: tuple[str, ...] | None = None
    session_extra: Mapping[str, Any] | None = None  # more Zenoh settings (credentials, TLS paths)
    drivers: tuple[str, ...] = ("sim",)  # liveliness tokens that must exist; () for token-less drivers (bridges)
    state_timeout_s: float = 0.25  # a joint not heard from for this long is a fault
    velocity_feedforward: bool = False  # send positions + velocities (teleop-rt drivers); False: the plain ros2_control interface
    # False: Zenoh may batch a tick's group puts into fewer writes; True:
    # each put is written at once. Measured on the 2-core VM against `driver sim`, 2 x 1380 ticks, interleaved:
    # send_command 322-346 us median with batching against 596-637 us express, command -> ack unchanged
    # (1067-1151 vs 1083-1204 us median), so batching takes ~0.3 ms off every tick for nothing.
    express_commands: bool = False
    command_keys: Mapping[str, str] | None = None  # group -> key override (e.g. ros2_kortex controller names)
    # True: send_command hands the command to a publisher thread (drivers/command_publisher.py) and returns at
    # once; the tick no longer pays for the CDR encoding and five puts. False: put in the caller's thread.
    threaded_commands: bool = True
    # group -> "positions" or "positions+velocities" (overrides velocity_feedforward for that group; the deployment file's layout)
    group_layouts: Mapping[str, str] | None = None
    # driver -> the groups it serves (the deployment file's): a driver whose token is there but whose joints went
    # silent is reported frozen by name (a SIGSTOPped process keeps its token for the session lease)
    driver_groups: Mapping[str, tuple[str, ...]] | None = None
    cameras: tuple[str, ...] = ("head",)
    # False: no image / camera_info subscriptions (latest_frame returns None): another process streams the video
    # (teleop_rt/video_process.py), so this process does not copy and decode every frame for nobody
    images: bool = True


class ZenohBackend:
    """Zenoh-connected drivers behind the robot backend contract."""

    def __init__(
        self, description: RobotDescription, config: ZenohBackendConfig = ZenohBackendConfig(), session: zenoh.Session | None = None
    ) -> None:
        """Args:
        description: the robot (joint names and groups map the wire onto canonical order).
        config: endpoints, namespace, required drivers.
        session: use this open session (not closed on disconnect) instead of opening one.
        """
        self.description = description
        self.config = config
        self.keys = Keys(config.namespace)
        self.clock = WireClock()
        self._given_session = session
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._eye_pub: Any = None
        self._outbox: CommandPublisher | None = None
        self._connected = False
        self._groups = {g: description.group_indices(g) for g in description.groups}
        layouts = dict(config.group_layouts or {})
        self._feedforward = {
            g: layouts.get(g, "positions+velocities" if config.velocity_feedforward else "positions") == "positions+velocities"
            for g in self._groups
        }
        n = description.n_joints
        self._shape = (n,)
        # lower, upper, -velocity, velocity: the clip of every command (read-only arrays)
        neg_velocity = -np.asarray(description.velocity, dtype=np.float64)
        neg_velocity.setflags(write=False)
        self._limits = (description.lower, description.upper, neg_velocity, description.velocity)
        self._threaded = config.threaded_commands
        self._encoder = CommandEncoder(description, self._feedforward)
        self._eye_encoder = EyeParamsEncoder()
        self._states = JointStateAssembler(description, self.clock)  # the merge (callback threads)
        self._state: JointState | None = None
        self._peak_speed = np.zeros(n)  # highest |velocity| in the states received since reset_peak_speed()
        self._alive: dict[str, bool] = {d: False for d in config.drivers}
        served = config.driver_groups or {}
        joints = {
            name: np.array([i for g in served.get(name, ()) if g in self._groups for i in self._groups[g]], dtype=np.intp)
            for name in self._alive
        }
        self._health = HealthComponents(description.joint_names, tuple(self._alive), joints, config.state_timeout_s)
        self._seq = 0
        # (highest command seq acknowledged by a driver's state, monotonic receive time of the state that raised it,
        # that state's send time on the driver's wire clock): one tuple, replaced whole, so a reader never sees a mix
        self._acked: tuple[int, int, int] = (0, 0, 0)
        self._ack_cond = threading.Condition()
        self._frames_raw: dict[str, tuple[int, bytes, int]] = {}  # camera -> (monotonic stamp, jpeg, seq)
        self._frames: dict[str, CameraFrame] = {}
        self._intrinsics: dict[str, CameraIntrinsics] = {}
        self._target: Pose | None = None
        self._counts = {"frames": 0, "bad_frames": 0, "commands": 0}

    # --- the contract -----------------------------------------------------------------------

    def connect(self) -> None:
        """Open the session, declare publishers and subscribers; idempotent. Drivers may appear later.

        Raises:
            BackendError: the session cannot be opened (bad config, credentials).
        """
        if self._connected:
            return
        cfg = self.config
        if self._given_session is not None:
            self._session = self._given_session
        else:
            try:
                zcfg = session_config(cfg.config_path, mode=cfg.mode, listen=cfg.listen, connect=cfg.connect, extra=cfg.session_extra)
                self._session = zenoh.open(zcfg)
            except (ValueError, FileNotFoundError, zenoh.ZError) as exc:
                raise BackendError(f"zenoh session: {exc}") from None
        s = self._session
        overrides = dict(cfg.command_keys or {})
        for group in self._groups:
            key = overrides.get(group, self.keys.commands(group))
            self._publishers[group] = s.declare_publisher(
                key, express=cfg.express_commands, priority=zenoh.Priority.INTERACTIVE_HIGH, congestion_control=zenoh.CongestionControl.DROP
            )
        self._eye_pub = s.declare_publisher(self.keys.eye_display, express=True)
        self._entities += list(self._publishers.values()) + [self._eye_pub]
        self._entities.append(s.declare_subscriber(self.keys.joint_states, self._on_state))
        if cfg.images:
            self._entities.append(s.declare_subscriber(self.keys.all_images, self._on_image))
            self._entities.append(s.declare_subscriber(self.keys.all_camera_infos, self._on_camera_info))
        self._entities.append(s.declare_subscriber(self.keys.target_pose, self._on_target))
        self._entities.append(s.liveliness().declare_subscriber(self.keys.all_liveliness, self._on_liveliness, history=True))
        # A driver acknowledges the highest seq it has applied, and outlives runtimes: start the numbering
        # at the realtime clock's microseconds, so a restarted runtime's commands are newer than the last one's.
        self._seq = max(self._seq, time.time_ns() // 1000)
        self._outbox = CommandPublisher(self._put_command, put_expression=self._eye_pub.put)
        self._outbox.start()
        self._connected = True

    def disconnect(self) -> None:
        """Brake, undeclare everything, close the session (if we opened it); idempotent."""
        if not self._connected:
            return
        try:
            self.brake()
        finally:
            if self._outbox is not None:
                self._outbox.stop()
                self._outbox = None
            undeclare_all(self._entities)
            self._entities.clear()
            self._publishers.clear()
            if self._given_session is None and self._session is not None:
                self._session.close()
            self._session = None
            self._connected = False
            self._alive = {d: False for d in self.config.drivers}

    @property
    def counters(self) -> dict[str, int]:
        """Joint states merged and refused (:data:`drivers.joint_state.COUNTERS`), frames, bad frames, commands (a copy)."""
        return {**self._states.counters, **self._counts}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def session(self) -> zenoh.Session | None:
        """The open session (None while not connected): others in this process may declare on it (the video link)."""
        return self._session

    def read_state(self) -> JointState | None:
        """The newest merged state (canonical order, read-only), None until every joint was heard once."""
        return self._state

    def send_command(self, command: JointCommand) -> JointCommand:
        """Clip to limits, publish one Float64MultiArray per group (same seq), return what was sent.

        Raises:
            BackendError: not connected, or a malformed command (nothing is sent).
        """
        if not self._connected:
            raise BackendError("send_command: zenoh backend is not connected")
        # Every tick: as few numpy calls as the checks need (each costs 5-20 us in the loop, its caches cold
        # after the sleep between ticks); arrays of float64 (the loop's) are not converted again.
        try:
            q, v = command.position, command.velocity
            if type(q) is not np.ndarray or q.dtype is not _F64:
                q = np.asarray(q, dtype=np.float64)
            if type(v) is not np.ndarray or v.dtype is not _F64:
                v = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError, AttributeError) as exc:
            raise BackendError(f"malformed command: {exc}") from None
        if q.shape != self._shape or v.shape != self._shape or not (_all(_isfinite(q)) and _all(_isfinite(v))):
            raise BackendError(f"malformed command: expected {self._shape[0]} finite positions and velocities")
        lim = self._limits
        q = _minimum(_maximum(q, lim[0]), lim[1])  # np.clip without its Python wrapper; new arrays, never the caller's
        v = _minimum(_maximum(v, lim[2]), lim[3])
        q.setflags(write=False)  # (not .flags.writeable: that builds a flags object first)
        v.setflags(write=False)
        self._seq += 1
        effective = command.effective_ns
        wire_effective = None if effective is None else self.clock.to_wire(int(effective))
        # OutgoingCommand's fields in order, without the NamedTuple's Python-level __new__ (half the time)
        outgoing: OutgoingCommand = _new_tuple(OutgoingCommand, (self._seq, q, v, wire_effective, time.monotonic_ns()))
        if self._outbox is not None and self._threaded:
            self._outbox.offer(outgoing)  # the encoding and the puts happen on the publisher's thread
        else:
            self._put_command(outgoing)
        self._counts["commands"] += 1
        return JointCommand(stamp_ns=int(command.stamp_ns), position=q, velocity=v, effective_ns=effective)

    def _put_command(self, command: OutgoingCommand) -> None:
        """One Float64MultiArray per group, all with the same attachment (seq, send time, effective time)."""
        attachment = Attachment(command.seq, time.time_ns(), effective_time_ns=command.effective_wire_ns).encode()
        for group, payload in self._encoder.encode(command.position, command.velocity):
            self._publishers[group].put(payload, attachment=attachment)

    @property
    def commands_superseded(self) -> int:
        """Commands replaced in the publisher's slot by a newer one before they were put (since connect)."""
        return self._outbox.superseded if self._outbox is not None else 0

    def command_handoffs_ns(self) -> np.ndarray:
        """For the last commands: from send_command handing each over to its last group put on the wire [ns] (a copy)."""
        return np.array(self._outbox.handoff_ns if self._outbox is not None else [], dtype=np.int64)

    def peak_speed(self) -> np.ndarray:
        """The highest |velocity| of every joint [rad/s] in the joint states received since :meth:`reset_peak_speed` (a copy)."""
        return self._peak_speed.copy()

    def reset_peak_speed(self) -> None:
        self._peak_speed = np.zeros(self.description.n_joints)

    @property
    def last_seq(self) -> int:
        """Sequence number of the last command sent."""
        return self._seq

    def command_ack(self) -> CommandAck:
        """The last command's seq and the newest acknowledgement a driver's state carried (the contract's ack)."""
        return _new_tuple(CommandAck, (self._seq, *self._acked))  # the NamedTuple without its Python-level __new__

    @property
    def state_ack(self) -> int:
        """Highest command seq acknowledged by a driver's state (0: none yet)."""
        return self._acked[0]

    @property
    def state_ack_ns(self) -> int:
        """Monotonic receive time of the state that raised :attr:`state_ack`."""
        return self._acked[1]

    @property
    def state_ack_sent_ns(self) -> int:
        """That state's send time on the driver's wire clock (its attachment)."""
        return self._acked[2]

    def set_expression(self, expression: Expression) -> None:
        """Publish the eye parameters (latest wins): on the command publisher's thread, like commands."""
        if not self._connected or self._eye_pub is None:
            return
        payload = self._eye_encoder.encode(expression.left_eye.as_array(), expression.right_eye.as_array())
        if self._outbox is not None and self.config.threaded_commands:
            self._outbox.offer_expression(payload)
        else:
            self._eye_pub.put(payload)

    def brake(self) -> None:
        """Command every group to hold its measured position with zero velocity (never raises)."""
        state = self._state
        if not self._connected or state is None:
            return
        try:
            d = self.description
            q = np.clip(np.asarray(state.position, dtype=np.float64), d.lower, d.upper)
            self._seq += 1
            brake = OutgoingCommand(self._seq, q, np.zeros_like(q), None)
            if self._outbox is not None:
                self._outbox.publish_now(brake)  # on the wire before brake() returns (disconnect undeclares next)
            else:
                self._put_command(brake)
            self._counts["commands"] += 1
        except Exception as exc:
            log.warning("brake failed: %s", exc)

    def latest_frame(self, camera: str = "head") -> CameraFrame | None:
        """The newest frame of ``camera``, decoded here on first request (None without one or intrinsics)."""
        raw = self._frames_raw.get(camera)
        if raw is None:
            return None
        cached = self._frames.get(camera)
        if cached is not None and cached.frame_id == raw[2]:
            return cached
        try:
            image = decode_jpeg(raw[1])
        except ValueError:
            self._counts["bad_frames"] += 1
            return cached
        image.setflags(write=False)
        h, w = image.shape[:2]
        intr = self._intrinsics.get(camera) or CameraIntrinsics(w, h, float(w), float(w), w / 2, h / 2)  # no CameraInfo yet: ~53 deg guess
        frame = CameraFrame(stamp_ns=raw[0], image=image, camera=camera, intrinsics=intr, frame_id=raw[2])
        self._frames[camera] = frame
        return frame

    def target_pose(self) -> Pose | None:
        return self._target

    def health(self) -> list[ComponentHealth]:
        """``driver.<name>`` per required driver and ``zenoh.joint_states`` (module docstring); cheap every tick."""
        states = self._states
        return self._health.components(
            self._connected, tuple(self._alive.values()), states.oldest_heard_ns, states.heard_view(), time.monotonic_ns()
        )

    def __enter__(self) -> ZenohBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def driver_status(self, name: str, timeout_s: float = 1.0) -> dict[str, Any] | None:
        """The driver's status reply (``<ns>/drivers/<name>/status``, JSON; docs/drivers.md), None if none came
        within ``timeout_s`` or it was not JSON (tools and summaries, never the loop: it blocks)."""
        if self._session is None:
            return None
        for reply in self._session.get(self.keys.status(name), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    status = json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    return None
                return status if isinstance(status, dict) else None
        return None

    # --- clock offset -----------------------------------------------------------------------

    def estimate_clock_offset(self, component: str, exchanges: int = 16, timeout_s: float = 5.0) -> ClockOffset:
        """The offset of driver ``component``'s wire clock against this backend's, NTP-style.

        Queries ``<ns>/drivers/<name>/clock`` ``exchanges`` times back to back (blocking: tools,
        start-up checks and benchmarks, never the loop) and returns the estimate from the
        minimum-delay exchange: ``driver stamp = our wire time + offset_ns``, true offset within
        ``+- uncertainty_ns``. On one machine it contains 0.

        Args:
            component: a driver name (``"sim"``) or its health component (``"driver.sim"``).
            exchanges: queries to send (1 .. 1024).
            timeout_s: for all of them together; a missing driver fails at once.

        Raises:
            BackendError: not connected, no such driver answering, error replies, or no reply
                within ``timeout_s``.
            ValueError: a bad ``component``, ``exchanges`` or ``timeout_s``.
        """
        name = component.removeprefix("driver.") if isinstance(component, str) else component
        if not isinstance(name, str) or not name or any(c in name for c in "/*$?#@ "):
            raise ValueError(f"component must be a driver name (one key chunk) or 'driver.<name>', got {component!r}")
        if isinstance(exchanges, bool) or not isinstance(exchanges, int) or not 1 <= exchanges <= 1024:
            raise ValueError(f"exchanges must be an int in [1, 1024], got {exchanges!r}")
        if not self._connected or self._session is None:
            raise BackendError("estimate_clock_offset: zenoh backend is not connected")
        clock = self.clock
        try:
            return measure_clock_offset(
                self._session, self.keys.clock(name), exchanges, timeout_s, lambda: clock.to_wire(time.monotonic_ns())
            )
        except ClockQueryError as exc:
            raise BackendError(f"clock of driver {name!r}: {exc}") from None

    # --- measurement hook -------------------------------------------------------------------

    def wait_ack(self, seq: int, timeout_s: float) -> bool:
        """Block until a driver's state acknowledges command ``seq`` (benchmarks and tests only, never the loop)."""
        deadline = time.monotonic() + timeout_s
        with self._ack_cond:
            while self.state_ack < seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._ack_cond.wait(left)
        return True

    # --- callbacks (Zenoh threads) ------------------------------------------------------------

    def _on_state(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        merged, state = self._states.add(sample.payload.to_bytes(), now)
        if not merged:
            return
        if state is not None:
            self._state = state
            self._peak_speed = np.maximum(self._peak_speed, np.abs(state.velocity))
        att = sample_attachment(sample)
        if att is not None and att.ack is not None and att.ack > self._acked[0]:
            with self._ack_cond:
                if att.ack > self._acked[0]:  # again under the lock: another callback thread may have raised it meanwhile
                    self._acked = (att.ack, now, att.send_time_ns)
                    self._ack_cond.notify_all()

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            name = self.keys.driver_of_liveliness_key(str(sample.key_expr))
        except ProtocolError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        if name in self._alive:
            self._alive[name] = alive
        log.log(logging.INFO if alive else logging.WARNING, "driver %s %s", name, "present" if alive else "LOST")

    def _on_image(self, sample: zenoh.Sample) -> None:
        try:
            camera = self.keys.camera_of_image_key(str(sample.key_expr))
            msg = decode_compressed_image(sample.payload.to_bytes())
        except ProtocolError:
            self._counts["bad_frames"] += 1
            return
        att = sample_attachment(sample)
        prev = self._frames_raw.get(camera)
        seq = att.seq if att is not None else (prev[2] + 1 if prev else 1)
        self._frames_raw[camera] = (self.clock.from_wire(msg.stamp_ns), msg.data, seq)
        self._counts["frames"] += 1

    def _on_camera_info(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        camera = key[len(self.config.namespace) + 1 : -len("/camera_info")]
        try:
            w, h, fx, fy, cx, cy = decode_camera_info(sample.payload.to_bytes())
        except ProtocolError:
            return
        intr = CameraIntrinsics(w, h, fx, fy, cx, cy)
        if self._intrinsics.get(camera) != intr:
            self._intrinsics[camera] = intr

    def _on_target(self, sample: zenoh.Sample) -> None:
        try:
            _, p, q = decode_pose_stamped(sample.payload.to_bytes())
            self._target = Pose.make(p, q, "target")
        except (ProtocolError, ValueError):
            pass
