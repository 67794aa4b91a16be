"""The MuJoCo stand-in served as a driver process (``teleop-rt driver sim``).

A :class:`SimJointDevice` puts :class:`sim_backend.SimBackend` (real time)
behind the :class:`~drivers.node.JointDevice` interface, so the stand-in is
driven over Zenoh exactly as hardware would be: every joint group of the
description is one forward-position controller, all joints are published
on one ``joint_states``. The same process is also the stand-in's camera
driver (the head camera as JPEG ``CompressedImage`` + ``CameraInfo``), its
eye display (``eye_display/commands`` -> the sim's eyes) and publishes the
mouse prop's pose on ``target_pose``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from drivers.imaging import RawImageTemplate, encode_jpeg
from drivers.node import CommandRejected, DeviceState, DriverNode, FloatArray, NodeConfig
from drivers.protocol import (
    Attachment,
    ProtocolError,
    decode_eye_params,
    encode_camera_info,
    encode_compressed_image,
    encode_pose_stamped,
)
from kinematics.description import RobotDescription
from kinematics.errors import InvalidTargetError
from kinematics.robot_interface import CameraFrame, Expression, JointCommand
from kinematics.support.samples import SampleRing, summarise
from kinematics.targets import EyeParams

if TYPE_CHECKING:
    from sim_backend import SimBackend

log = logging.getLogger(__name__)


class SimJointDevice:
    """All joints of the stand-in, one command group per description group."""

    def __init__(self, sim: SimBackend) -> None:
        from sim_backend import SimBackend  # here, not at the top: importing drivers must not load MuJoCo

        if not isinstance(sim, SimBackend):
            raise TypeError(f"SimJointDevice needs a sim_backend.SimBackend, got {type(sim).__name__}")
        self.sim = sim
        d: RobotDescription = sim.description
        self.description = d
        self.joint_names = d.joint_names
        self.groups: Mapping[str, tuple[str, ...]] = d.groups
        self.lower, self.upper, self.velocity_limit = d.lower, d.upper, d.velocity
        self._idx = {g: d.group_indices(g) for g in d.groups}
        self._target = np.array(d.rest, dtype=np.float64)
        self._velocity = np.zeros(d.n_joints)
        self._commanded = False  # a command came in since the last reading: the next read takes a new one

    def start(self) -> None:
        self.sim.connect()
        state = self.sim.read_state()
        if state is not None:
            self._target = np.array(state.position)
        self.sim.brake()  # hold where it is until commanded

    def stop(self) -> None:
        self.sim.disconnect()

    def read(self) -> DeviceState | None:
        """The newest reading; after a command, a new one taken now (the physics stepped to the present), as a
        hardware read after a write would be: the state acknowledging a command shows it applied without waiting
        for the next physics chunk. A simulation whose physics thread stopped gives no new reading (it looks frozen)."""
        state = None
        if self._commanded:
            self._commanded = False
            state = self.sim.advance_to_now()
        state = state or self.sim.read_state()
        return None if state is None else DeviceState(state.stamp_ns, state.position, state.velocity)

    def command(self, group: str, position: FloatArray, velocity: FloatArray, effective_ns: int | None = None) -> None:
        # A tick's groups arrive as separate messages with one effective time: the stand-in's follower takes
        # each merged vector as a refinement of that tick's command (kinematics.command_follower).
        idx = self._idx[group]
        target, vel = self._target.copy(), self._velocity.copy()
        target[idx], vel[idx] = position, velocity
        self._target, self._velocity = target, vel
        self.sim.send_command(JointCommand(stamp_ns=time.monotonic_ns(), position=target, velocity=vel, effective_ns=effective_ns))
        self._commanded = True

    def hold(self, groups: Sequence[str]) -> None:
        state = self.sim.read_state()
        if state is None:
            return
        if set(groups) >= set(self.groups):
            self.sim.brake()
            self._target, self._velocity = np.array(state.position), np.zeros(self.description.n_joints)
            return
        # Brake the held groups within their limits (not a new command, which would also move the others on).
        idx = np.concatenate([self._idx[g] for g in groups])
        self.sim.brake_joints(idx)
        target, vel = self._target.copy(), self._velocity.copy()
        target[idx], vel[idx] = state.position[idx], 0.0
        self._target, self._velocity = target, vel

    def health(self) -> tuple[bool, str]:
        parts = self.sim.health()
        return all(h.alive for h in parts), "; ".join(f"{h.name}: {h.detail}" for h in parts)


def _matching(publisher: zenoh.Publisher) -> bool:
    """Whether a subscriber hears ``publisher`` now (zenoh-python 1.10 returns a MatchingStatus; its stubs say bool)."""
    status: object = publisher.matching_status
    return bool(getattr(status, "matching", status))


SHM_POOL_FRAMES = 8  # shared-memory buffers of raw frames a camera keeps: readers copy a frame out at once


def _shm_provider(size: int) -> Any:
    """A zenoh shared-memory provider of ``size`` bytes, None (logged) where there is none (no /dev/shm, no SHM support)."""
    try:
        from zenoh import shm

        return shm.ShmProvider.default_backend(size)
    except (ImportError, zenoh.ZError) as exc:
        log.warning("no Zenoh shared memory for camera frames (%s): they go as bytes", exc)
        return None


def _summary_ms(ring: SampleRing) -> dict[str, float | int] | None:
    values = ring.values()
    if not values.size:
        return None
    s = summarise(values / 1e6)
    return {"median_ms": round(s.median, 3), "p99_ms": round(s.p99, 3), "n": s.n}


class CameraPublisher:
    """One camera's frames on the wire, published from the render thread the moment each is rendered.

    A :class:`sim_backend.SimBackend` frame listener: the image as JPEG ``CompressedImage`` (the camera
    driver's key and message) and as uncompressed ``sensor_msgs/Image`` (``image_raw``, for a video
    process on this machine: Zenoh carries it through shared memory and nobody encodes and decodes a
    JPEG on the way), each only while someone subscribes to it, and its ``CameraInfo``, all stamped
    with the frame's capture time (the sim time of the state the image shows). Where a frame's time
    goes here is kept for the status: capture -> rendered (the GL work) and rendered -> put (encoding,
    CDR, the puts).

    ``shm_images`` (the default): the ``image_raw`` message is written straight into a buffer of Zenoh's
    shared memory (:class:`drivers.imaging.RawImageTemplate`: one copy of the pixels, no serialiser) and
    that buffer is put; a subscriber on this machine maps it, one elsewhere gets the bytes over the network.
    False, or where no shared memory can be had (or the pool of :data:`SHM_POOL_FRAMES` frames is full:
    counted as ``<camera>_shm_full``), the message is put as bytes (Zenoh then copies it into its own pool).
    """

    def __init__(self, node: DriverNode, camera: str, frame_id: str, jpeg_quality: int, shm_images: bool = True) -> None:
        self.camera = camera
        self.frame_id = frame_id
        self.jpeg_quality = int(jpeg_quality)
        self.shm_images = bool(shm_images)
        self._raw_template: RawImageTemplate | None = None
        self._shm: Any = None  # zenoh.shm.ShmProvider, made with the first raw frame
        self._node = node
        self._image_pub = node.publisher(node.keys.image(camera), express=True)
        self._raw_pub = node.publisher(node.keys.raw_image(camera), express=True)
        self._info_pub = node.publisher(node.keys.camera_info(camera), express=True)
        self._lock = threading.Lock()  # a publish in progress against close()
        self._closed = False
        self._last_id = 0
        self._rendered = SampleRing(1024)  # capture -> rendered [ns]
        self._published = SampleRing(1024)  # rendered -> both puts returned [ns]

    def __call__(self, frame: CameraFrame, rendered_ns: int) -> None:
        if frame.camera != self.camera:
            return
        with self._lock:
            if self._closed:
                return
            node = self._node
            if self._last_id and frame.frame_id > self._last_id + 1:
                node.count(f"{self.camera}_frames_skipped", frame.frame_id - self._last_id - 1)
            self._last_id = frame.frame_id
            stamp = node.clock.to_wire(frame.stamp_ns)
            ready = node.clock.to_wire(rendered_ns)  # the attachment's ready time: the render returned
            k = frame.intrinsics
            self._info_pub.put(
                encode_camera_info(stamp, self.frame_id, k.width, k.height, k.fx, k.fy, k.cx, k.cy)
            )  # first: it describes the image
            if _matching(self._raw_pub):
                raw = self._raw_message(stamp, frame.image)
                self._raw_pub.put(raw, attachment=Attachment(frame.frame_id, time.time_ns(), ready_time_ns=ready).encode())
                node.count(f"{self.camera}_raw_frames")
            if _matching(self._image_pub):
                jpeg = encode_compressed_image(stamp, self.frame_id, encode_jpeg(frame.image, self.jpeg_quality, rgb=True))
                self._image_pub.put(jpeg, attachment=Attachment(frame.frame_id, time.time_ns(), ready_time_ns=ready).encode())
                node.count(f"{self.camera}_compressed_frames")
            self._published.add(time.monotonic_ns() - rendered_ns)
            self._rendered.add(rendered_ns - frame.stamp_ns)
        node.count(f"{self.camera}_frames")

    def _raw_message(self, stamp: int, image: np.ndarray) -> Any:
        """The ``image_raw`` message: a filled shared-memory buffer where one can be had, else bytes."""
        template = self._raw_template
        if template is None or not template.matches(image):
            if image.ndim != 3 or image.dtype != np.uint8:
                raise ProtocolError(f"an rgb8 image must be (h, w, 3) uint8, got {image.shape} {image.dtype}")
            template = self._raw_template = RawImageTemplate(self.frame_id, image.shape[1], image.shape[0])
            self._shm = _shm_provider(SHM_POOL_FRAMES * template.size) if self.shm_images else None
        if self._shm is not None:
            from zenoh import shm

            try:
                buf = self._shm.alloc(template.size, policy=shm.GarbageCollect())
            except zenoh.ZError:  # every buffer still held by a reader: this one goes as bytes
                self._node.count(f"{self.camera}_shm_full")
            else:
                template.write_into(buf, stamp, image)
                self._node.count(f"{self.camera}_shm_frames")
                return buf
        return template.encode(stamp, image)

    def close(self) -> None:
        """Publish nothing more (waits for a publish in progress); idempotent."""
        with self._lock:
            self._closed = True

    def timings(self) -> dict[str, object]:
        """``capture_to_rendered_ms`` and ``rendered_to_put_ms`` (median, p99, n over the last 1024 frames; null before one)."""
        with self._lock:
            return {"capture_to_rendered_ms": _summary_ms(self._rendered), "rendered_to_put_ms": _summary_ms(self._published)}


@dataclass(frozen=True)
class SimDriverConfig:
    node: NodeConfig = NodeConfig(name="sim")
    cameras: tuple[str, ...] = ("head",)  # streamed over Zenoh; () for none (tests)
    camera_fps: float = 30.0
    jpeg_quality: int = 80
    width: int = 640
    height: int = 480
    seed: int = 0  # the mouse's path
    target_pose_hz: float = 30.0
    shm_images: bool = True  # image_raw written into Zenoh's shared memory (CameraPublisher); False: put as bytes


def build_sim_driver(session: zenoh.Session, description: RobotDescription, config: SimDriverConfig = SimDriverConfig()) -> DriverNode:
    """The stand-in as a :class:`DriverNode` (not started)."""
    from dataclasses import replace

    from sim_backend import SimBackend, SimConfig

    if not isinstance(session, zenoh.Session):
        raise TypeError(f"build_sim_driver needs an open zenoh.Session, got {type(session).__name__}")
    sim_cfg = SimConfig(
        realtime=True, stream_cameras=tuple(config.cameras), camera_fps=config.camera_fps, width=config.width, height=config.height
    )
    sim_cfg = replace(sim_cfg, mouse=replace(sim_cfg.mouse, seed=config.seed))
    sim = SimBackend(description, sim_cfg)
    device = SimJointDevice(sim)
    node = DriverNode(session, config.node, device)
    keys = node.keys

    def on_eyes(payload: bytes, attachment: Attachment | None) -> None:
        try:
            left, right = decode_eye_params(payload)
        except ProtocolError as exc:
            raise CommandRejected("malformed", str(exc)) from None
        try:
            expression = Expression(EyeParams(*map(float, left)), EyeParams(*map(float, right)))
        except InvalidTargetError as exc:
            raise CommandRejected("limits", str(exc)) from None
        sim.set_expression(expression)
        node.count("expressions")

    node.subscribe(keys.eye_display, on_eyes)
    publishers: list[CameraPublisher] = []

    for camera in config.cameras:
        publisher = CameraPublisher(
            node, camera, description.frames.head_camera_optical if camera == "head" else camera, config.jpeg_quality, config.shm_images
        )
        sim.add_frame_listener(publisher)
        node.on_stop(publisher.close)  # before the publishers are undeclared; the render thread stops after
        publishers.append(publisher)
    if publishers:
        node.add_status(lambda: {"cameras": {p.camera: p.timings() for p in publishers}})

    pose_pub = node.publisher(keys.target_pose, express=False)

    def publish_target() -> None:
        pose = sim.target_pose()
        state = sim.read_state()
        if pose is None or state is None:
            return
        pose_pub.put(encode_pose_stamped(node.clock.to_wire(state.stamp_ns), description.base_frame, pose.position, pose.orientation))

    node.every(1.0 / config.target_pose_hz, publish_target, "target")
    return node
