"""The runtime's end of its video process: start and stop the child, forward its packets to the operator link.

:class:`VideoProcess` owns ``python -m teleop_rt.video_process`` (a
:class:`~drivers.testing.DriverProcess`: SIGTERM if the runtime dies, so no
orphan) and, once :meth:`VideoProcess.attach` is given a Zenoh session that
reaches it, does the little that must happen in the loop's process:

- each packet on ``<prefix>/<camera>/frame``: check the header
  (:func:`video.packet.restamp_send`), stamp ``send_ns`` with the hand-over
  to the link, :meth:`OperatorLinkServer.send_binary` (newest wins); a
  Zenoh callback thread, a copy and a few dozen microseconds per frame
  instead of the JPEG decode, look-up and encode;
- each robot-head message: :meth:`OperatorLinkServer.publish_robot_head`;
- the newest status fields, merged into the loop's status by the runtime;
- a small thread (``video-control``, ``control_hz``) that puts a
  :class:`~teleop_rt.video_wire.VideoControl` whenever the operator sample,
  the robot's flags or the operator's presence changed, and every
  ``keepalive_s`` anyway.

A dead child is seen twice: its liveliness token ``<ns>/drivers/video``
goes (the runtime's backend requires it, so the loop holds with the fault
``driver.video``), and ``status_fields()["video"]["process"]`` says
``alive: false`` with its exit code. A watcher thread
(:class:`~teleop_rt.child_restart.ChildWatcher`) starts it again on the same
endpoint after a backoff, up to its budget; its token comes back, the fault
clears, and the robot waits for the operator to re-engage (the supervisor's
rule after any fault).

A hung child (``SIGSTOP``, a wedged stream thread) dies no death a ``waitpid``
sees. Its status (5 a second) is its heartbeat: each says how long its stream
thread has been still beyond a slack (``heartbeat_age_ms``, 0 while it turns;
teleop_rt/video_process.py), so the child's newest sign of life is the
status's arrival less that. Once that is over 1 s old the status says
``alive: false`` and ``source_alive: false`` (the stream is stale); once it is
``RestartPolicy.hang_s`` old the watcher kills it (``SIGKILL``) and restarts it
like a dead one. Before :meth:`VideoProcess.attach` nothing of the child can be
heard, so nothing is judged.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from drivers.realtime import RealtimeSettings
from drivers.session import undeclare_all
from drivers.testing import DriverProcess, free_port
from kinematics.support.clock import WireClock
from kinematics.support.samples import SampleRing, summarise
from teleop_rt.child_restart import ChildWatcher, RestartPolicy
from teleop_rt.process_realtime import ChildRealtime
from teleop_rt.video_wire import FrameHops, VideoControl, VideoKeys
from video.errors import PacketError
from video.packet import restamp_send
from video.service import VideoConfig
from video.streamer import OperatorHead

log = logging.getLogger(__name__)

MAX_HEAD_BYTES = 1024
MAX_STATUS_BYTES = 65536
HEARTBEAT_STALE_S = 1.0  # a heartbeat older than this: the status says alive false and the source not alive (the stream is stale)
_SEND_NS = struct.Struct("<q")  # the packet header's send_ns, at byte 32: the video process wrote its JPEG's end there


class FrameHopLog:
    """Per forwarded frame, the realtime stamps [ns] of its hops (0: unknown), the newest ``capacity`` rows.

    Columns (:data:`COLUMNS`): the packet's ``frame_id`` and ``capture_ns``; from its :class:`FrameHops`
    ``rendered_ns``, ``camera_sent_ns``, ``arrival_ns``, ``put_ns``; ``encoded_ns`` (the send_ns the video
    process wrote) and ``handover_ns`` (this process handed it to the link: the send_ns the client reads).
    """

    COLUMNS = ("frame_id", "capture_ns", "rendered_ns", "camera_sent_ns", "arrival_ns", "encoded_ns", "put_ns", "handover_ns")

    def __init__(self, capacity: int = 8192) -> None:
        self._rows = np.zeros((capacity, len(self.COLUMNS)), dtype=np.int64)
        self._n = 0
        self._lock = threading.Lock()

    def add(self, row: tuple[int, ...]) -> None:
        with self._lock:
            self._rows[self._n % self._rows.shape[0]] = row
            self._n += 1

    def columns(self) -> dict[str, NDArray[np.int64]]:
        """A copy of the rows, oldest first, by column name."""
        with self._lock:
            cap, n = self._rows.shape[0], self._n
            rows = self._rows[:n].copy() if n <= cap else np.roll(self._rows, -(n % cap), axis=0)
        return {name: rows[:, i] for i, name in enumerate(self.COLUMNS)}


@dataclass(frozen=True)
class VideoLinkStats:
    """What the runtime's side counted since it was attached.

    Attributes:
        forwarded: packets the link accepted.
        undeliverable: packets the link refused (no v1 operator connected).
        refused: packets that were not valid frames (never forwarded).
        stale: packets not newer than one already forwarded.
        heads, bad_heads: robot-head messages forwarded / refused.
        controls: control messages put.
    """

    forwarded: int
    undeliverable: int
    refused: int
    stale: int
    heads: int
    bad_heads: int
    controls: int


@dataclass(frozen=True)
class SessionSettings:
    """What a session opened with a backend's settings gets: its mode, its connect endpoints, its user (None: no credentials)."""

    mode: str
    connect: tuple[str, ...]
    user: str | None


def session_settings(config_path: str | None, mode: str | None, connect: Sequence[str] | None) -> SessionSettings:
    """The settings a session opened with these gets (a None takes the JSON5 file's).

    Raises:
        FileNotFoundError, ValueError: as :func:`drivers.session.session_config`.
    """
    from drivers.session import session_config

    zconfig = session_config(config_path)
    file_mode = json.loads(zconfig.get_json("mode"))
    resolved_mode = mode if mode is not None else file_mode if isinstance(file_mode, str) else "peer"
    user = json.loads(zconfig.get_json("transport/auth/usrpwd/user"))
    user = user if isinstance(user, str) and user else None
    if connect is not None:
        return SessionSettings(resolved_mode, tuple(connect), user)
    endpoints = json.loads(zconfig.get_json("connect/endpoints"))
    if isinstance(endpoints, dict):  # per mode: {"peer": [...], "router": [...]}
        endpoints = endpoints.get(resolved_mode, [])
    return SessionSettings(resolved_mode, tuple(str(e) for e in endpoints or ()), user)


class VideoProcess:
    """``python -m teleop_rt.video_process`` on a free loopback port, and the runtime's end of its keys."""

    def __init__(
        self,
        connect: Sequence[str] | None,
        send_binary: Callable[[bytes], bool],
        send_head: Callable[[dict[str, Any]], bool],
        operator_head: Callable[[], OperatorHead | None],
        robot_flags: Callable[[], int],
        consumer_ready: Callable[[], bool],
        config: VideoConfig | None = None,
        robot: Path | None = None,
        namespace: str = "robot",
        keys: VideoKeys | None = None,
        control_hz: float = 250.0,
        keepalive_s: float = 0.2,
        realtime: RealtimeSettings | None = None,
        image: str = "compressed",
        restart: RestartPolicy | None = None,
        zenoh_config: str | Path | None = None,
        mode: str | None = None,
    ) -> None:
        """Args:
        connect: the drivers' Zenoh endpoints (the stand-in's); None: the ``zenoh_config`` file's.
        send_binary, send_head: the operator link's ``send_binary`` and ``publish_robot_head``.
        operator_head, robot_flags, consumer_ready: as :class:`~video.service.VideoService` takes them.
        config: the stream (rate, JPEG, size, reprojection, head rate); ``camera`` names the camera.
        robot: the robot description TOML (None: the bundled robot).
        control_hz: how often the control thread looks for a change (a put only on change or keep-alive).
        realtime: the child's own scheduling, applied by it (None: teleop_rt.process_realtime's default for it).
        image: the frames it hears: ``"compressed"`` (a camera driver's JPEG) or ``"raw"`` (the stand-in's
            uncompressed ``image_raw``, through Zenoh's shared memory on this machine).
        restart: when a dead child is started again (None: ``RestartPolicy()``; ``max_restarts=0``: never).
        zenoh_config, mode: the child's Zenoh session file (JSON5: TLS, credentials) and mode, as the runtime's
            backend has them (None: the loopback peer's file, the file's mode). It always listens on
            :attr:`endpoint` (replacing the file's listen endpoints); a peer's (or router's) runtime connects
            there, a client's reaches it through its router (docs/video_stream.md, "The video process").
        """
        from teleop_rt.video_process import IMAGE_INPUTS

        if image not in IMAGE_INPUTS:
            raise ValueError(f"image must be one of {IMAGE_INPUTS}, got {image!r}")
        if not (0 < control_hz <= 1000) or not (0 < keepalive_s <= 10):
            raise ValueError(f"control_hz must be in (0, 1000] and keepalive_s in (0, 10], got {control_hz!r}, {keepalive_s!r}")
        self.config = config or VideoConfig()
        self.keys = keys or VideoKeys(camera=self.config.camera)
        self.send_binary = send_binary
        self.send_head = send_head
        self.operator_head = operator_head
        self.robot_flags = robot_flags
        self.consumer_ready = consumer_ready
        self.control_period_s = 1.0 / control_hz
        self.keepalive_ns = int(keepalive_s * 1e9)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        stream = self.config.stream
        realtime = ChildRealtime().video if realtime is None else realtime
        args = [
            "--realtime",
            realtime.spec(),
            "--listen",
            self.endpoint,
            "--namespace",
            namespace,
            "--camera",
            self.config.camera,
            "--prefix",
            self.keys.prefix,
            "--image",
            image,
        ]
        for endpoint in connect or ():
            args += ["--connect", endpoint]
        if zenoh_config is not None:
            args += ["--zenoh-config", str(Path(zenoh_config).resolve())]  # the child runs in the repository root
        if mode is not None:
            args += ["--mode", mode]
        args += ["--rate", f"{stream.rate_hz if stream.rate_hz is not None else 1000.0:g}", "--quality", str(stream.encoder.quality)]
        args += ["--head-rate", f"{self.config.head_rate_hz:g}"]
        if stream.encoder.width is not None:
            args += ["--size", f"{stream.encoder.width}x{stream.encoder.height}"]
        if stream.reproject:
            args.append("--reproject")
        if robot is not None:
            args += ["--robot", str(Path(robot).resolve())]  # the child runs in the repository root, not our cwd
        self._args = args
        self.process = DriverProcess(args, module="teleop_rt.video_process")
        self._started_s = 0.0
        self._stopped = False
        self._spawning: DriverProcess | None = None  # a restart waiting for its child's ready line (stop kills it)
        self._life = threading.Lock()  # start / restart / stop
        self._beat_ns = 0  # this process's monotonic ns of the current child's newest sign of life (0: none heard yet)
        self.watcher = ChildWatcher(
            "video", restart or RestartPolicy(), self._exit_code, self._respawn, self._died, self._silent_s, self._kill_child
        )
        self.wire_clock = WireClock()
        self._entities: list[Any] = []
        self._control_pub: Any = None
        self._lock = threading.Lock()  # counters and the newest frame id (Zenoh may call back on several threads)
        self._last_frame_id = -1
        self._counts = {"forwarded": 0, "undeliverable": 0, "refused": 0, "stale": 0, "heads": 0, "bad_heads": 0, "controls": 0}
        self._latency = SampleRing(4096)  # capture -> handed to the link [ns]
        self.hops = FrameHopLog()  # per forwarded frame: where its time went (measure chain joins it with the client's frames)
        self._status: dict[str, Any] = {}
        self._last_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> VideoProcess:
        """Start the child, wait for its ready line, start watching it.

        Raises:
            RuntimeError: it did not get ready (its last output is in the message), or it was stopped.
        """
        with self._life:
            if self._stopped:
                raise RuntimeError("the video process cannot be restarted; make a new one")
            self.process.start()
            self._started_s = time.monotonic()
            self._beat_ns = time.monotonic_ns()  # ready: its silence counts from here
        self.watcher.start()
        return self

    # the watcher's side (its thread; teleop_rt/child_restart.py)

    def _exit_code(self) -> int | None:
        proc = self.process.proc
        return None if proc is None else proc.poll()

    def _died(self, code: int) -> float:
        return time.monotonic() - self._started_s

    def _silent_s(self) -> float | None:
        """How long the current child has shown no sign of life (its status, 5 a second, says how long its stream
        thread has been still); None while detached (nothing of it can be heard, so nothing is judged)."""
        if self._thread is None:
            return None
        return (time.monotonic_ns() - self._beat_ns) / 1e9

    def _kill_child(self) -> None:
        self.process.kill()  # SIGKILL (a stopped process too); the watcher's next check sees it dead and restarts it

    def _respawn(self) -> bool:
        """A new child on the same endpoint (False: stopped meanwhile; raises RuntimeError when it does not get ready)."""
        with self._life:
            if self._stopped:
                return False
            process = self._spawning = DriverProcess(self._args, module="teleop_rt.video_process")
        try:
            process.start()
        finally:
            with self._life:
                self._spawning = None
        with self._life:
            if self._stopped:  # stop() came meanwhile: this one must not outlive it
                process.kill()
                return False
            self.process = process
            self._started_s = time.monotonic()
            self._beat_ns = time.monotonic_ns()  # the new child is ready: its silence counts from here
        return True

    def attach(self, session: zenoh.Session) -> None:
        """Subscribe to the child's keys on ``session`` (one that reaches :attr:`endpoint`) and start the control thread."""
        if self._thread is not None:
            return
        k = self.keys
        self._control_pub = session.declare_publisher(k.control, express=True, congestion_control=zenoh.CongestionControl.DROP)
        self._entities = [
            self._control_pub,
            session.declare_subscriber(k.frame, self._on_frame),
            session.declare_subscriber(k.robot_head, self._on_head),
            session.declare_subscriber(k.status, self._on_status),
        ]
        self._stop.clear()
        self._beat_ns = max(self._beat_ns, time.monotonic_ns())  # heard from now on: its silence counts from here
        self._thread = threading.Thread(target=self._run_control, name="video-control", daemon=True)
        self._thread.start()

    def detach(self) -> None:
        """Stop the control thread and undeclare (idempotent); the child keeps running."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        undeclare_all(self._entities)
        self._entities = []

    def stop(self) -> None:
        """Stop watching (a restart under way is cut short), detach, then SIGTERM the child (SIGKILL if it does not stop)."""
        with self._life:
            self._stopped = True
            spawning = self._spawning
        if spawning is not None:
            spawning.kill()
        self.watcher.stop(timeout_s=self.process.ready_timeout_s + 10.0)  # a restart's start waits for ready at most that
        self.detach()
        self.process.terminate()

    @property
    def alive(self) -> bool:
        return self.process.alive

    @property
    def starting(self) -> bool:
        """A restarted child is starting (waiting for its ready line)."""
        return self._spawning is not None

    # --- the runtime's side of the keys ------------------------------------------------------

    def _on_frame(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        raw = sample.payload.to_bytes()
        try:
            header, data = restamp_send(raw, self.wire_clock.to_wire(now))
        except PacketError as exc:
            self._refuse("refused", f"a packet on {self.keys.frame} is not a frame: {exc}")
            return
        with self._lock:
            if header.frame_id <= self._last_frame_id:
                self._counts["stale"] += 1
                return
            self._last_frame_id = header.frame_id
        ok = bool(self.send_binary(data))
        with self._lock:
            self._counts["forwarded" if ok else "undeliverable"] += 1
            if ok:
                self._latency.add(header.send_ns - header.capture_ns)
        if ok:
            att = sample.attachment
            hops = FrameHops.decode(None if att is None else att.to_bytes())
            stamps = (0, 0, 0, 0) if hops is None or hops.frame_id != header.frame_id else hops.stamps()
            (encoded,) = _SEND_NS.unpack_from(raw, 32)
            self.hops.add((header.frame_id, header.capture_ns, *stamps[:3], encoded, stamps[3], header.send_ns))

    def _on_head(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            if len(raw) > MAX_HEAD_BYTES:
                raise ValueError(f"{len(raw)} bytes is over {MAX_HEAD_BYTES}")
            message = json.loads(raw)
            if not isinstance(message, dict) or message.get("type") != "robot_head" or not isinstance(message.get("stamp_ns"), int):
                raise ValueError("not a robot_head message")
        except ValueError as exc:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
            self._refuse("bad_heads", f"a message on {self.keys.robot_head} refused: {exc}")
            return
        message.pop("type")  # the link adds it
        self.send_head(message)
        with self._lock:
            self._counts["heads"] += 1

    def _on_status(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            if len(raw) > MAX_STATUS_BYTES:
                raise ValueError(f"{len(raw)} bytes is over {MAX_STATUS_BYTES}")
            fields = json.loads(raw)
            if not isinstance(fields, dict) or not isinstance(fields.get("video"), dict):
                raise ValueError("expected an object with a 'video' object")
        except ValueError as exc:
            self._refuse(None, f"a message on {self.keys.status} refused: {exc}")
            return
        self._status = fields
        # a sign of life: now, less how long the child says its stream thread has been still (teleop_rt/video_process.py)
        process = fields["video"].get("process")
        age_ms = process.get("heartbeat_age_ms") if isinstance(process, dict) else None
        if isinstance(age_ms, bool) or not isinstance(age_ms, (int, float)) or not (math.isfinite(age_ms) and 0 <= age_ms < 1e9):
            age_ms = 0.0  # not said (an older child): the status itself is the sign
        self._beat_ns = max(self._beat_ns, time.monotonic_ns() - int(age_ms * 1e6))

    def _refuse(self, counter: str | None, message: str) -> None:
        with self._lock:
            if counter is not None:
                self._counts[counter] += 1
            first = self._last_error is None
            self._last_error = message
        if first:
            log.warning("video link: %s", message)

    def _run_control(self) -> None:
        last_key: tuple[Any, ...] | None = None
        last_put = 0
        while not self._stop.wait(self.control_period_s):
            try:
                op = self.operator_head()
                flags, ready = int(self.robot_flags()), bool(self.consumer_ready())
                key = (None if op is None else (op.seq, op.sent_ns, id(op.orientation)), flags, ready)
                now = time.monotonic_ns()
                if key == last_key and now - last_put < self.keepalive_ns:
                    continue
                control = VideoControl.of(
                    None if op is None else op.orientation, None if op is None else op.seq, None if op is None else op.sent_ns, flags, ready
                )
                self._control_pub.put(control.encode())
                last_key, last_put = key, now
                with self._lock:
                    self._counts["controls"] += 1
            except Exception as exc:  # a failing callable must not end the thread: count it, try again next period
                self._refuse(None, f"control: {type(exc).__name__}: {exc}")

    # --- what the runtime reports ------------------------------------------------------------

    def stats(self) -> VideoLinkStats:
        with self._lock:
            return VideoLinkStats(**self._counts)

    def status_fields(self) -> dict[str, Any]:
        """The child's newest status fields (robot head, video counters), with this side's view of it."""
        fields = dict(self._status)
        video = dict(fields.get("video") or {})
        reported = video.get("process")
        child: dict[str, Any] = reported if isinstance(reported, dict) else {}
        proc = self.process.proc
        with self._lock:
            counts = dict(self._counts)
            latencies_ms = self._latency.values() / 1e6
            error = self._last_error
        heartbeat_age_ms = round((time.monotonic_ns() - self._beat_ns) / 1e6, 1) if self._thread is not None else None
        stale = heartbeat_age_ms is not None and heartbeat_age_ms > HEARTBEAT_STALE_S * 1e3
        video["process"] = {
            **child,
            "alive": self.alive and not stale,
            "heartbeat_age_ms": heartbeat_age_ms,
            "exit_code": None if proc is None else proc.poll(),
            **self.watcher.status(),
            "link": counts,
            "last_error": error,
        }
        if latencies_ms.size:  # capture -> handed to the link in this process (the child's own figure ends at its put)
            lat = summarise(latencies_ms)
            video["capture_to_send_ms"] = {"median_ms": round(lat.median, 3), "p99_ms": round(lat.p99, 3), "n": lat.n}
        video.setdefault("source_alive", False)
        if not self.alive or stale:  # dead, or hung (SIGSTOP, a wedged stream thread): its last status is old news
            video["source_alive"] = False
        fields["video"] = video
        return fields
