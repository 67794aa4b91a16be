"""The operator link in a process of its own: ``python -m teleop_rt.link_process``.

DESIGN.md "Processes": the WebSocket, the JSON parsing of 72 Hz samples and the status and video messages
out must not share the control loop's interpreter lock. This process runs the same
:class:`~teleop_rt.operator.server.OperatorLinkServer` the runtime runs in-process, unchanged on the wire,
and meets the runtime (:mod:`teleop_rt.link_proxy`) in a shared area (:mod:`teleop_rt.link_wire`):

- each accepted sample is written, in a fixed binary layout, into the ``sample`` slot (a seqlock: the loop
  copies it without any lock), with the largest send gap the loop has not taken yet;
- each event goes into the ``events`` ring, and who is connected into ``presence``;
- the counters go into ``stats`` when they change (checked 10 times a second), with a ``heartbeat`` (the older
  of this process's main loop and the server's event loop: :func:`heartbeat_ns`);
- a byte on stdin means the runtime put something in an outbound slot: the newest status, robot-head
  message, legacy robot frame and video packet go to the server (newest wins, as in-process).

Its configuration (the token included) comes in the environment (``TELEOP_RT_LINK_CONFIG``), not on the
command line. It prints ``link: port N`` and ``link: ready`` once it listens, ``link: error: ...`` and exits 3
when it cannot bind; it stops on SIGTERM / SIGINT, when its stdin closes (the runtime is gone) and, through
the parent-death signal, when its parent dies (:func:`drivers.testing.exit_with_parent`).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import select
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivers.realtime import process_realtime
from teleop_rt.link_shm import AreaError, MappedFile
from teleop_rt.link_wire import (
    CONFIG_ENV,
    ERROR_PREFIX,
    MAGIC,
    PORT_PREFIX,
    READY_LINE,
    AreaView,
    Layout,
    config_from_json,
    encode_event,
    encode_sample,
)
from teleop_rt.operator.events import OperatorEvent
from teleop_rt.operator.loop_thread import BEAT_PERIOD_S
from teleop_rt.operator.sample import OperatorSample
from teleop_rt.operator.server import OperatorLinkServer

log = logging.getLogger(__name__)

STATS_PERIOD_S = 0.1
# a turning event loop stamps its beat every BEAT_PERIOD_S: a beat younger than two periods is a loop that turns
EVENT_LOOP_BEAT_SLACK_NS = int(2 * BEAT_PERIOD_S * 1e9)


class Bridge:
    """The child's end of the shared area: the server's hooks write it, the outbound slots feed the server."""

    def __init__(self, view: AreaView) -> None:
        self.view = view
        self.server: OperatorLinkServer | None = None
        self._index = 0  # samples written (the event loop's thread)
        self._pending_gap: int | None = None  # the largest send gap since the loop last took one
        self._known = {kind: 0 for kind in view.outbound}  # outbound sequences handed on (the main thread)
        self.superseded: Counter[str] = Counter()  # outbound payloads replaced in their slot before this process read them
        self.refused: Counter[str] = Counter()  # outbound payloads that were not what their kind must be
        self._last_stats: bytes | None = None
        self._stats_lock = threading.Lock()  # the stats slot has one writer at a time: the event loop's or the main thread

    # --- the event loop's thread (the server's hooks) ----------------------------------------

    def on_sample(self, sample: OperatorSample) -> None:
        server = self.server
        gap = server.take_max_send_gap_ns() if server is not None else None  # this sample's gap (counted just before)
        if self.view.gap_ack.get() >= self._index:  # the loop took everything written so far
            self._pending_gap = None
        if gap is not None:
            self._pending_gap = gap if self._pending_gap is None else max(self._pending_gap, gap)
        self._index += 1
        self.view.sample.write(encode_sample(sample, self._index, self._pending_gap))

    def on_event(self, event: OperatorEvent) -> None:
        self.write_stats()  # events_dropped
        self.view.events.append(encode_event(event, self.view.events.max_entry))
        self.write_presence()

    def write_presence(self) -> None:
        server = self.server
        active = server.active_client if server is not None else None
        fields: dict[str, Any] = {"protocol": None, "peer": None} if active is None else {"protocol": active[0], "peer": active[1]}
        self.view.presence.write(json.dumps(fields).encode())

    # --- the main thread ---------------------------------------------------------------------

    def forward_outbound(self) -> None:
        """Every outbound slot with something new: to the server (newest wins there too)."""
        server = self.server
        if server is None:
            return
        for kind, slot in self.view.outbound.items():
            got = slot.read(self._known[kind])
            if got is None:
                continue
            seq, data = got
            if self._known[kind]:
                self.superseded[kind] += max(0, (seq - self._known[kind]) // 2 - 1)
            self._known[kind] = seq
            if kind == "binary":
                server.send_binary(data)
                continue
            try:
                message = json.loads(data)
                if not isinstance(message, dict):
                    raise ValueError("not an object")
            except ValueError:
                self.refused[kind] += 1
                continue
            if kind == "status":
                server.publish_status(message)
            elif kind == "robot_head":
                server.publish_robot_head(message)
            elif kind == "robot":
                server.send_legacy_robot_frame(message)

    def write_stats(self) -> None:
        """The counters, when they changed (JSON; :meth:`LinkProcess.stats` rebuilds the snapshot).

        Called after every count (the server's ``on_counters``: whoever sees an effect sees it counted) and
        ten times a second (this side's own counts)."""
        server = self.server
        if server is None:
            return
        s = server.stats()
        fields = {
            "port": server.port if server.running else None,
            "accepted": s.accepted,
            "rejected": dict(s.rejected),
            "connections": s.connections,
            "events_dropped": s.events_dropped,
            "sent": dict(s.sent),
            "superseded": dict(s.superseded + self.superseded),
            "undeliverable": dict(s.undeliverable),
            "unserialisable": s.unserialisable,
            "refused": dict(self.refused),
            "busy_reads": sum(slot.busy for slot in self.view.outbound.values()),
            "realtime": process_realtime(),  # what --realtime asked for and got
        }
        raw = json.dumps(fields, sort_keys=True).encode()
        with self._stats_lock:
            if raw != self._last_stats:
                self.view.stats.write(raw)
                self._last_stats = raw


def heartbeat_ns(server: OperatorLinkServer) -> int:
    """The child's sign of life: now, unless the server's event loop (the WebSocket side) stopped turning earlier.

    The main loop below and the event loop both have to run for the link to work; the heartbeat is the older of the two,
    so a child whose event loop hangs while this loop still runs ages like a silent one (and is killed as hung).
    """
    now = time.monotonic_ns()
    turned = server.event_loop_beat_ns
    return now if turned is None else min(now, turned + EVENT_LOOP_BEAT_SLACK_NS)


def serve(bridge: Bridge, server: OperatorLinkServer, wake_fd: int, stop: threading.Event) -> None:
    """Until ``stop`` is set or ``wake_fd`` closes: forward outbound payloads when woken, beat, write stats."""
    view = bridge.view
    next_stats = 0.0
    while not stop.is_set():
        readable, _, _ = select.select([wake_fd], [], [], STATS_PERIOD_S)
        if readable:
            try:
                woke = os.read(wake_fd, 65536)
            except BlockingIOError:
                woke = b"\0"
            if not woke:  # EOF: the runtime is gone
                log.info("link process: the runtime closed our stdin; stopping")
                return
            bridge.forward_outbound()
        view.heartbeat.set(heartbeat_ns(server))
        now = time.monotonic()
        if now >= next_stats:
            next_stats = now + STATS_PERIOD_S
            bridge.write_stats()
        if not server.running:
            log.error("link process: the server stopped")
            return


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.realtime import add_realtime_argument, apply_process_realtime
    from drivers.signals import stop_on_signals
    from drivers.testing import exit_with_parent

    exit_with_parent()
    p = argparse.ArgumentParser(
        prog="python -m teleop_rt.link_process", description="the operator link in its own process (a child of the runtime)"
    )
    p.add_argument("--area", type=Path, required=True, help="the shared area the runtime made (a file in /dev/shm)")
    p.add_argument("--log-level", default="WARNING")
    add_realtime_argument(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = config_from_json(os.environ.get(CONFIG_ENV, "{}"))
        layout = Layout.build()
        area = MappedFile.attach(args.area, layout.size)
    except (ValueError, AreaError) as exc:
        p.error(str(exc))
    view = AreaView(area.buf, layout)
    if view.magic.get() != MAGIC:
        p.error(f"{args.area} is not a link area")
    apply_process_realtime(args.realtime)  # before any thread starts: they inherit it
    stop = threading.Event()
    stop_on_signals(stop)
    bridge = Bridge(view)
    server = OperatorLinkServer(config, on_sample=bridge.on_sample, on_event=bridge.on_event, on_counters=bridge.write_stats)
    bridge.server = server
    try:
        server.start()
    except (OSError, RuntimeError) as exc:
        print(f"{ERROR_PREFIX}{exc}", flush=True)
        return 3
    try:
        bridge.write_presence()
        bridge.write_stats()
        view.heartbeat.set(time.monotonic_ns())
        gc.collect()  # as the control loop does: later collections scan only what the samples make, not start-up's objects
        gc.freeze()
        print(f"{PORT_PREFIX}{server.port}", flush=True)
        print(READY_LINE, flush=True)
        os.set_blocking(sys.stdin.fileno(), False)
        serve(bridge, server, sys.stdin.fileno(), stop)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
