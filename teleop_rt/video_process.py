"""The video pipeline in a process of its own: ``python -m teleop_rt.video_process``.

DESIGN.md "Processes": JPEG decoding, the orientation look-up, reprojection
and JPEG encoding must not share the control loop's interpreter lock. This
process hears what the hardware publishes (``<ns>/joint_states``,
``<ns>/<camera>/image_raw/compressed``, ``<ns>/<camera>/camera_info``:
docs/drivers.md), runs the same :class:`~video.service.VideoService` the
runtime runs in-process, and publishes every encoded packet on
``<prefix>/<camera>/frame`` (docs/video_stream.md, "The video process"); the
runtime's side (:mod:`teleop_rt.video_link`) forwards the bytes to the
operator link and sends back the operator head, the robot's flags and
whether a v1 operator listens (``<prefix>/<camera>/control``).

With real hardware (the runtime's ``backend="zenoh"``) the runtime gives it its
own session's settings (``--zenoh-config``, ``--mode``, ``--connect``,
``--namespace``) and a loopback ``--listen`` port of its own.

It declares the liveliness token ``<ns>/drivers/video`` (the runtime requires
it like a driver's: a dead video process makes the loop hold, with the fault
in its status), carries its heartbeat in its status (:func:`heartbeat_age_ns`:
a hung one is killed and restarted), prints ``video: ready`` when its session is up, stops on
SIGTERM / SIGINT and gets SIGTERM when its parent dies
(:func:`drivers.testing.exit_with_parent`).
"""

from __future__ import annotations

import argparse
import json
import logging
import struct
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from drivers.deployment import MODES
from drivers.joint_state import JointStateAssembler
from drivers.protocol import Keys, ProtocolError, decode_camera_info, decode_compressed_image, decode_image, sample_attachment
from drivers.realtime import process_realtime
from drivers.session import session_config, undeclare_all
from kinematics.description import RobotDescription, load_description
from kinematics.errors import DescriptionError
from kinematics.robot_interface import CameraFrame, CameraIntrinsics, JointState
from kinematics.support.clock import WireClock
from kinematics.support.samples import SampleRing, summarise
from teleop_rt.video_wire import LIVELINESS_NAME, FrameHops, VideoControl, VideoControlError, VideoKeys
from video.encoder import EncoderConfig, scale_intrinsics
from video.packet import Flags
from video.service import VideoConfig, VideoService
from video.sources import CompressedFrameSource, PushFrameSource
from video.streamer import OperatorHead, VideoStreamConfig, VideoStreamer

log = logging.getLogger(__name__)

READY_LINE = "video: ready"
STATUS_HZ = 5.0
# the stream thread turns at least every VideoStreamConfig.wait_timeout_s (0.1 s) and after each frame (a few ms of
# work, more on a loaded machine): a turn within this is a thread that works (the heartbeat's slack, like the link's)
STREAM_BEAT_SLACK_NS = 500_000_000


IMAGE_INPUTS = ("compressed", "raw")
HOP_FRAMES = 64  # frames whose arrival stamps are kept for their packet's FrameHops (the stream takes the newest)
_FRAME_ID = struct.Struct("<Q")  # the packet header's frame_id, at byte 16 (docs/video_stream.md, "Binary frame")


class WireInputs:
    """Joint states (merged by name, complete once every joint was heard: drivers.joint_state) and one camera's frames, from the wire.

    ``image``: ``"compressed"``, the camera driver's JPEG ``CompressedImage`` (decoded by the stream
    thread, :class:`~video.sources.CompressedFrameSource`), or ``"raw"``, the stand-in's uncompressed
    ``sensor_msgs/Image`` on ``<ns>/<camera>/image_raw`` (a view of the received bytes, no decoding).
    Zenoh callbacks only decode the CDR envelope and swap references.
    """

    def __init__(self, description: RobotDescription, camera: str, wire_clock: WireClock, keys: Keys, image: str = "compressed") -> None:
        if image not in IMAGE_INPUTS:
            raise ValueError(f"image must be one of {IMAGE_INPUTS}, got {image!r}")
        self.description = description
        self.camera = camera
        self.wire_clock = wire_clock
        self.keys = keys
        self.image = image
        self.source: CompressedFrameSource | PushFrameSource = (
            CompressedFrameSource(name=f"zenoh:{keys.image(camera)}", camera=camera)
            if image == "compressed"
            else PushFrameSource(name=f"zenoh:{keys.raw_image(camera)}")
        )
        self.states = JointStateAssembler(description, wire_clock)
        self._intrinsics: CameraIntrinsics | None = None
        self._counts = {"frames": 0, "bad_frames": 0, "frames_without_camera_info": 0, "frames_via_shm": 0}
        self.arrival_ns = SampleRing(1024)  # capture -> the image is here [ns]: the camera driver's encoding and the wire
        self._frame_id = 0  # raw frames without an attachment
        self.wire_ns = SampleRing(1024)  # the camera driver's send stamp (its attachment) -> here [ns]: the wire alone
        self._hops: dict[int, tuple[int, int, int]] = {}  # frame id -> (ready, camera sent, arrival) [realtime ns, 0 unknown]

    def declare(self, session: zenoh.Session) -> list[Any]:
        """The subscribers (the caller undeclares them)."""
        return [
            session.declare_subscriber(self.keys.joint_states, self._on_state),
            session.declare_subscriber(self.keys.image(self.camera), self._on_image)
            if self.image == "compressed"
            else session.declare_subscriber(self.keys.raw_image(self.camera), self._on_raw_image),
            session.declare_subscriber(self.keys.camera_info(self.camera), self._on_camera_info),
        ]

    @property
    def counters(self) -> dict[str, int]:
        """Joint states merged and refused (:data:`drivers.joint_state.COUNTERS`), frames, bad ones, frames before a camera_info."""
        return {**self.states.counters, **self._counts}

    def hops_of(self, frame_id: int) -> tuple[int, int, int]:
        """(ready, camera sent, arrival) of a frame heard lately, realtime ns (0: unknown), for its :class:`FrameHops`."""
        return self._hops.get(frame_id, (0, 0, 0))

    def _heard(self, frame_id: int, att: Any, now_ns: int) -> None:
        hops = self._hops
        hops[frame_id] = (
            0 if att is None or att.ready_time_ns is None else int(att.ready_time_ns),
            0 if att is None else int(att.send_time_ns),
            self.wire_clock.to_wire(now_ns),
        )
        if len(hops) > HOP_FRAMES:
            del hops[next(iter(hops))]  # the oldest (insertion order)

    def read_state(self) -> JointState | None:
        """The newest complete joint state (monotonic stamp), None before every joint was heard."""
        return self.states.state

    def _on_state(self, sample: zenoh.Sample) -> None:
        self.states.add(sample.payload.to_bytes(), time.monotonic_ns())

    def _on_image(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_compressed_image(sample.payload.to_bytes())
        except ProtocolError:
            self._counts["bad_frames"] += 1
            return
        intrinsics = self._intrinsics
        if intrinsics is None:  # the camera_info follows each image: only the very first frames wait for it
            self._counts["frames_without_camera_info"] += 1
            return
        att = sample_attachment(sample, image=True)
        self._counts["frames"] += 1
        stamp = self.wire_clock.from_wire(msg.stamp_ns)
        now = time.monotonic_ns()
        self.arrival_ns.add(now - stamp)
        if att is not None:
            self.wire_ns.add(now - self.wire_clock.from_wire(att.send_time_ns))
            self._heard(att.seq, att, now)
        source = self.source
        if isinstance(source, CompressedFrameSource):
            source.push(msg.data, stamp, intrinsics, None if att is None else att.seq)

    def _on_raw_image(self, sample: zenoh.Sample) -> None:
        payload = sample.payload
        try:
            msg = decode_image(payload.to_bytes())
        except ProtocolError:
            self._counts["bad_frames"] += 1
            return
        intrinsics = self._intrinsics
        if intrinsics is None:
            self._counts["frames_without_camera_info"] += 1
            return
        h, w = msg.image.shape[:2]
        if (intrinsics.width, intrinsics.height) != (w, h):
            intrinsics = scale_intrinsics(intrinsics, w, h)
        att = sample_attachment(sample, image=True)
        self._counts["frames"] += 1
        self._counts["frames_via_shm"] += int(payload.as_shm() is not None)  # Zenoh moved it through shared memory
        stamp = self.wire_clock.from_wire(msg.stamp_ns)
        now = time.monotonic_ns()
        self.arrival_ns.add(now - stamp)
        if att is not None:
            self.wire_ns.add(now - self.wire_clock.from_wire(att.send_time_ns))
        self._frame_id += 1
        frame_id = att.seq if att is not None else self._frame_id
        self._heard(frame_id, att, now)
        source = self.source
        if isinstance(source, PushFrameSource):
            source.publish(CameraFrame(stamp_ns=stamp, image=msg.image, camera=self.camera, intrinsics=intrinsics, frame_id=frame_id))

    def _on_camera_info(self, sample: zenoh.Sample) -> None:
        try:
            w, h, fx, fy, cx, cy = decode_camera_info(sample.payload.to_bytes())
            intrinsics = CameraIntrinsics(w, h, fx, fy, cx, cy)
        except (ProtocolError, ValueError):
            return
        if self._intrinsics != intrinsics:
            self._intrinsics = intrinsics


class ControlInbox:
    """The newest :class:`~teleop_rt.video_wire.VideoControl` from the runtime, behind the callables VideoService takes."""

    def __init__(self, stale_after_s: float = 1.0) -> None:
        self.stale_after_ns = int(stale_after_s * 1e9)
        self._control: VideoControl | None = None
        self._heard_ns = 0
        self.received = 0
        self.rejected = 0
        self.last_error: str | None = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            control = VideoControl.decode(sample.payload.to_bytes())
        except VideoControlError as exc:
            self.rejected += 1
            if self.last_error is None:
                log.warning("video process: control message refused: %s", exc)
            self.last_error = str(exc)
            return
        self._control, self._heard_ns = control, time.monotonic_ns()
        self.received += 1

    def operator_head(self) -> OperatorHead | None:
        c = self._control
        if c is None or c.head is None:
            return None
        return OperatorHead(np.array(c.head), seq=c.seq, sent_ns=c.sent_ns)

    def robot_flags(self) -> Flags:
        c = self._control
        if c is None or time.monotonic_ns() - self._heard_ns > self.stale_after_ns:
            return Flags.BRAKED | Flags.FAULTED  # the runtime has not said: assume the worst
        return Flags(c.flags)

    def consumer_ready(self) -> bool:
        c = self._control
        return c is not None and c.ready


def heartbeat_age_ns(streamer: VideoStreamer, now_ns: int) -> int:
    """How old this process's sign of life is at ``now_ns``: 0 while the stream thread turns, else its silence less the slack.

    The status loop (the caller, 5 a second) and the stream thread both have to run for frames to flow; a status
    says ``heartbeat_age_ms`` = the older of the two, so a process whose stream thread is wedged while this loop
    still publishes ages like a silent one (and is killed as hung); a stopped or wedged process publishes nothing.
    """
    beat = streamer.beat_ns
    return 0 if beat is None else max(0, now_ns - beat - STREAM_BEAT_SLACK_NS)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value).__name__}")


def run(
    description: RobotDescription,
    zconfig: zenoh.Config,
    namespace: str = "robot",
    keys: VideoKeys | None = None,
    video: VideoConfig | None = None,
    stop: threading.Event | None = None,
    ready: Any = None,
    image: str = "compressed",
) -> None:
    """Serve until ``stop`` is set (the CLI sets it on SIGTERM / SIGINT); ``image``: which frames to hear (:class:`WireInputs`)."""
    keys = keys or VideoKeys()
    stop = stop or threading.Event()
    wire_keys = Keys(namespace)
    wire_clock = WireClock()
    inputs = WireInputs(description, keys.camera, wire_clock, wire_keys, image)
    inbox = ControlInbox()
    session = zenoh.open(zconfig)
    entities: list[Any] = []
    service: VideoService | None = None
    try:
        frame_pub = session.declare_publisher(
            keys.frame, express=True, priority=zenoh.Priority.DATA_HIGH, congestion_control=zenoh.CongestionControl.DROP
        )
        head_pub = session.declare_publisher(keys.robot_head, express=True, congestion_control=zenoh.CongestionControl.DROP)
        status_pub = session.declare_publisher(keys.status, congestion_control=zenoh.CongestionControl.DROP)
        entities += [frame_pub, head_pub, status_pub]

        def send_binary(data: bytes) -> bool:
            (frame_id,) = _FRAME_ID.unpack_from(data, 16)
            hops = FrameHops(frame_id, *inputs.hops_of(frame_id), wire_clock.to_wire(time.monotonic_ns()))
            frame_pub.put(data, attachment=hops.encode())
            return True

        def send_head(message: Mapping[str, Any]) -> bool:
            head_pub.put(json.dumps(dict(message), separators=(",", ":")))
            return True

        service = VideoService(
            description,
            inputs.source,
            send_binary=send_binary,
            read_state=inputs.read_state,
            send_head=send_head,
            operator_head=inbox.operator_head,
            robot_flags=inbox.robot_flags,
            consumer_ready=inbox.consumer_ready,
            config=video or VideoConfig(),
            wire_clock=wire_clock,
        )
        entities += inputs.declare(session)
        entities.append(session.declare_subscriber(keys.control, inbox.on_sample))
        service.start()
        entities.append(session.liveliness().declare_token(wire_keys.liveliness(LIVELINESS_NAME)))  # last: present means ready
        if ready is not None:
            ready()
        while not stop.wait(1.0 / STATUS_HZ):
            fields = service.status_fields()
            process: dict[str, Any] = {
                "inputs": dict(inputs.counters),
                "control": {"received": inbox.received, "rejected": inbox.rejected},
                "realtime": process_realtime(),  # what --realtime asked for and got
                # the runtime's watcher reads it (teleop_rt/video_link.py): the stream thread's silence beyond its slack
                "heartbeat_age_ms": round(heartbeat_age_ns(service.streamer, time.monotonic_ns()) / 1e6, 1),
            }
            # where a frame's time goes before the runtime has it: capture -> here, capture -> put on the frame key
            for name, values_ms in (
                ("sent_to_arrival_ms", inputs.wire_ns.values() / 1e6),
                ("capture_to_arrival_ms", inputs.arrival_ns.values() / 1e6),
                ("capture_to_put_ms", service.streamer.latencies_ns() / 1e6),
                # what arrival -> encoded spends working (the rest is waiting for the CPU or the interpreter lock)
                ("lookup_ms", service.streamer.stage_ns("lookup") / 1e6),
                ("encode_ms", service.streamer.stage_ns("encode") / 1e6),
                ("stream_cpu_ms", service.streamer.cpu_ns() / 1e6),
            ):
                if values_ms.size:
                    lat = summarise(values_ms)
                    process[name] = {"median_ms": round(lat.median, 3), "p99_ms": round(lat.p99, 3), "n": lat.n}
            fields["video"]["process"] = process
            status_pub.put(json.dumps(fields, separators=(",", ":"), default=_json_default))
    finally:
        if service is not None:
            service.stop()
        undeclare_all(entities)
        session.close()


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.signals import stop_on_signals
    from drivers.testing import exit_with_parent

    exit_with_parent()
    p = argparse.ArgumentParser(
        prog="python -m teleop_rt.video_process", description="the video pipeline in its own process (a child of the runtime)"
    )
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint of the drivers (repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint the runtime connects to (repeatable)")
    p.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 session config, as the runtime's (TLS, credentials; default: config/zenoh/peer-loopback.json5)",
    )
    p.add_argument("--mode", choices=MODES, default=None, help="Zenoh session mode (default: the config file's)")
    p.add_argument("--namespace", default="robot", help="the drivers' key namespace (default robot)")
    p.add_argument("--camera", default="head", help="the camera streamed (default head)")
    p.add_argument("--prefix", default=VideoKeys.prefix, help=f"key prefix of the video keys (default {VideoKeys.prefix})")
    p.add_argument("--robot", type=Path, default=None, help="robot description TOML (default: the bundled robot)")
    p.add_argument(
        "--image",
        choices=IMAGE_INPUTS,
        default="compressed",
        help="compressed: the camera driver's JPEG (default); raw: the stand-in's uncompressed image_raw (same machine)",
    )
    p.add_argument("--rate", type=float, default=30.0, help="frames per second streamed at most (default 30)")
    p.add_argument("--quality", type=int, default=80, help="JPEG quality 1-100 (default 80)")
    p.add_argument("--size", default=None, metavar="WxH", help="output size (default: as captured)")
    p.add_argument("--reproject", action="store_true", help="warp each frame by its correction (flag REPROJECTED)")
    p.add_argument("--head-rate", type=float, default=60.0, help="robot-head messages per second (default 60; 0: none)")
    p.add_argument("--log-level", default="WARNING")
    add_realtime_argument(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        width = height = None
        if args.size is not None:
            w, _, h = args.size.partition("x")
            width, height = int(w), int(h)
        stream = VideoStreamConfig(
            rate_hz=args.rate, encoder=EncoderConfig(quality=args.quality, width=width, height=height), reproject=args.reproject
        )
        video = VideoConfig(camera=args.camera, stream=stream, head_rate_hz=args.head_rate)
        keys = VideoKeys(args.prefix, args.camera)
        Keys(args.namespace)
        # no --connect / --listen: the config file's endpoints
        zconfig = session_config(args.zenoh_config, mode=args.mode, listen=args.listen or None, connect=args.connect or None)
        description = load_description(args.robot)
    except (ValueError, FileNotFoundError, DescriptionError) as exc:  # VideoConfigError is a ValueError
        p.error(str(exc))
    apply_process_realtime(args.realtime)  # before any thread starts: they inherit it
    stop = threading.Event()
    stop_on_signals(stop)  # not stop.set in the handler: it can deadlock on the event's own lock (drivers/signals.py)
    try:
        run(description, zconfig, args.namespace, keys, video, stop, ready=lambda: print(READY_LINE, flush=True), image=args.image)
    except zenoh.ZError as exc:  # no router where the file says, refused credentials: say so, no traceback
        print(f"video process: zenoh session: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
