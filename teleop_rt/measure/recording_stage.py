"""``teleop-rt measure recording``: the recorder's work per 10 Hz row in the loop's process, in-process writer vs the
writer process (issue #13), interleaved row by row on the same synthetic snapshots.

What the loop's process pays per row (CPU time of the thread doing it, ``time.thread_time_ns``; every thread of the
loop's process shares its interpreter lock with the loop's thread):

- **baseline, the in-process writer** (its journal thread): the row built from the snapshot
  (:class:`~teleop_rt.recording.recorder.RowBuilder`: forward kinematics, vectors), checked
  (:func:`~policy.dataset.features.check_row`) and appended to a real journal file
  (:class:`~policy.dataset.journal.JournalWriter`); the fsync every 0.5 s and the parquet commit at the take's end
  come on top and are not counted.
- **the writer process**: the loop's thread queues a reference (``queue.put_nowait``), and the ``recording-link``
  thread serialises it (:func:`~teleop_rt.recording.wire.encode_snapshot`, :func:`~teleop_rt.recording.wire.encode_row`)
  and puts it on a real Zenoh session connected to a second one (loopback TCP) that subscribes to the key.

Printed: each part's median and p99, the ratio writer-process total / in-process (median and p99), the message
size, and the load average before and after (the machine may be shared: say so beside any figure).
"""

from __future__ import annotations

import argparse
import os
import queue
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.support.cli_args import int_in
from teleop_rt.measure.report import Figure, StageReport


def run_recording_stage(rows: int = 2000) -> StageReport:
    """Measure ``rows`` rows of each, interleaved (the order alternates row by row)."""
    import zenoh

    from drivers.session import session_config
    from drivers.testing import free_port
    from kinematics.description import load_description
    from policy.dataset import build_features
    from policy.dataset.features import check_row
    from policy.dataset.journal import JournalWriter
    from teleop_rt.recording.recorder import RowBuilder
    from teleop_rt.recording.synthetic import synthetic_snapshot
    from teleop_rt.recording.wire import RecordingKeys, encode_row, encode_snapshot

    load_before = os.getloadavg()
    description = load_description()
    features = build_features(description.joint_names)
    builder = RowBuilder(description)
    period = round(1e9 / 10)
    snaps = [synthetic_snapshot(description, 12 * k, 1_000_000_000 + k * period) for k in range(rows)]
    header = {"recording_id": "measure", "mood": "calm", "start_unix_ns": 1, "source": "cli", "fps": 10}
    key = RecordingKeys().input
    port = free_port()
    q: queue.Queue[Any] = queue.Queue()
    inproc, put_ref, encode, put = (np.zeros(rows, dtype=np.int64) for _ in range(4))
    received = [0]
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        journal = JournalWriter(Path(tmp) / "measure.jsonl", header, 0.5)
        writer_side = zenoh.open(session_config(listen=[f"tcp/127.0.0.1:{port}"]))
        loop_side = zenoh.open(session_config(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            sub = writer_side.declare_subscriber(key, lambda _s: received.__setitem__(0, received[0] + 1))
            pub: Any = loop_side.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)  # Any: see matching_status
            deadline = time.monotonic() + 60.0  # a hang guard
            while not pub.matching_status.matching and time.monotonic() < deadline:  # (zenoh 1.10: a MatchingStatus)
                time.sleep(0.01)
            for k, snap in enumerate(snaps):
                for which in (0, 1) if k % 2 else (1, 0):
                    t0 = time.thread_time_ns()
                    if which == 0:
                        journal.append(check_row(builder.row(snap), features))
                        inproc[k] = time.thread_time_ns() - t0
                    else:
                        q.put_nowait(("row", "measure", (snap, False)))
                        t1 = time.thread_time_ns()
                        msg = encode_row(k, "measure", k, False, encode_snapshot(q.get_nowait()[2][0]))
                        t2 = time.thread_time_ns()
                        pub.put(msg)
                        put_ref[k], encode[k], put[k] = t1 - t0, t2 - t1, time.thread_time_ns() - t2
                        size = len(msg)
            deadline = time.monotonic() + 60.0  # every message heard before the sessions close (a hang guard)
            while received[0] < rows and time.monotonic() < deadline:
                time.sleep(0.01)
            sub.undeclare()
            pub.undeclare()
        finally:
            loop_side.close()
            writer_side.close()
            journal.close(0, 0)
    report = StageReport("recording")
    us = 1e3
    report.baselines["in_process_writer_row_cpu_us"] = Figure.of(inproc / us, "us")
    report.figures["process_loop_thread_queue_cpu_us"] = Figure.of(put_ref / us, "us")
    report.figures["process_link_thread_serialise_cpu_us"] = Figure.of(encode / us, "us")
    report.figures["process_link_thread_put_cpu_us"] = Figure.of(put / us, "us")
    report.figures["process_total_row_cpu_us"] = Figure.of((put_ref + encode + put) / us, "us")
    for stat in ("median", "p99"):
        ratio = report.figures["process_total_row_cpu_us"].stat(stat) / report.baselines["in_process_writer_row_cpu_us"].stat(stat)
        report.ratios[f"process_total_row_cpu_us/in_process_writer_row_cpu_us ({stat})"] = ratio
    load_after = os.getloadavg()
    report.notes += [
        f"{rows} rows each, interleaved; a row message is {size} bytes; {received[0]} of {rows} heard by the subscriber",
        "CPU time of the thread doing the work (all of it in the loop's process, under its interpreter lock); the in-process "
        "writer's fsyncs and parquet commits come on top of its figure",
        f"load average before {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f}, "
        f"after {load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f} (on {os.cpu_count()} CPUs)",
    ]
    return report


def _cmd(args: argparse.Namespace) -> int:
    report = run_recording_stage(args.rows)
    report.print()
    if args.json:
        report.write_json(args.json)
        print(f"wrote {args.json}")
    return 0


def register(stages: Any) -> None:
    p = stages.add_parser(
        "recording", help="the recorder's work per row in the loop's process: in-process writer vs the writer process (interleaved)"
    )
    p.add_argument("--rows", type=int_in(10, 100_000), default=2000, help="rows of each (default 2000)")
    p.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    p.set_defaults(func=_cmd)
