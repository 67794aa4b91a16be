"""Which realtime settings each process of the runtime gets: the loop's thread highest, its children lower.

The settings themselves (spec form, applying, reporting) are :mod:`drivers.realtime`, one implementation every
part uses. This is the runtime's choice, applied only with ``LoopConfig.realtime`` (``--realtime``, the default);
with ``--no-realtime`` every child is started with ``off`` (left as the OS gives it).

- **the control loop's thread**: ``SCHED_FIFO`` 50, locked memory, ``LoopConfig.realtime_cpus`` if given. It
  pre-empts everything else on its core the moment its deadline comes.
- **the other threads of the loop's process** (the command publisher, the video link's control thread, Zenoh's
  threads and the ones its callbacks run on): ``SCHED_FIFO`` 10 once the runtime has started, when nothing in the
  process does bulk work (:func:`light_loop_process`). Each of them takes the interpreter lock the loop needs; at
  normal scheduling, two busy processes beside the runtime pre-empt one of them while it holds the lock, and the
  loop's thread waits behind it (priority inversion: the demo beside two busy processes overran in 0.11-0.21 % of
  its ticks that way, 0-0.04 % with them lifted). The main thread is left as it is (a library's caller, the panel).
- **the stand-in** (``python -m drivers sim``): normal scheduling at nice 0. Not ``SCHED_FIFO``: its rendering and
  JPEG encoding are bulk work (tens of ms a frame) that would pre-empt the loop process's own normal threads (the
  command publisher, the operator link, Zenoh's), and on two cores nothing would be left for them. Not a positive
  nice either: it is the robot, and beside two busy processes its physics must keep real time. ``nice:0`` also
  puts it back to normal scheduling should its parent thread be a realtime one.
- **the built-in operator** (``teleop_rt.demo.operator_process``): nice 5. A headset is another machine; here it is
  light (60 JSON samples a second) and must not outrank the robot or the loop's process.
- **the video process** (``teleop_rt.video_process``): nice 2. Its decoding and encoding are bulk work like the
  stand-in's rendering, but what is late there is the operator's picture, not the robot's physics.
- **the recording writer** (``teleop_rt.recording.writer_process``, with ``--record``): nice 5. Forward kinematics,
  JSON and fsyncs at 10 Hz, a parquet commit per take: light, and a late row waits in a bounded queue (25 s of
  rows), so it ranks below the robot and the video, beside the operator.
- **the operator link** (``teleop_rt.link_process``): nice 1. The headset's samples reach the loop through it, so
  it comes before the video and the operator; behind the robot's physics, which must keep real time.
- **the demo's composer** (``teleop_rt.demo.composer``): nice 10. The heaviest work of the demo (two JPEG decodes
  and an MP4 encode a frame) and the only one whose lateness costs nothing but video frames.

On a robot computer with cores to spare, a deployment may give hardware drivers ``SCHED_FIFO`` below the loop on
their own core (``python -m drivers --realtime fifo:40@2 servo ...``, docs/drivers.md "Realtime settings").
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from drivers.realtime import RealtimeSettings

LOOP_PRIORITY = 50  # SCHED_FIFO priority of the control loop's thread: above every child
LOOP_PROCESS_THREADS_PRIORITY = 10  # SCHED_FIFO priority of the loop process's other threads (light work only)


def loop_settings(cpus: frozenset[int] | None = None) -> RealtimeSettings:
    """The control loop thread's settings: ``fifo:50+mlock`` (on ``cpus`` if given)."""
    return RealtimeSettings("fifo", priority=LOOP_PRIORITY, cpus=cpus, lock_memory=True)


@dataclass(frozen=True)
class ChildRealtime:
    """The settings of each child process the runtime (and the demo) starts; each child applies its own."""

    standin: RealtimeSettings = RealtimeSettings("nice", nice=0)
    operator: RealtimeSettings = RealtimeSettings("nice", nice=5)
    composer: RealtimeSettings = RealtimeSettings("nice", nice=10)
    video: RealtimeSettings = RealtimeSettings("nice", nice=2)
    recorder: RealtimeSettings = RealtimeSettings("nice", nice=5)
    link: RealtimeSettings = RealtimeSettings("nice", nice=1)

    def __post_init__(self) -> None:
        for name in (f.name for f in fields(self)):
            s = getattr(self, name)
            if s.policy == "fifo" and s.priority >= LOOP_PRIORITY:
                raise ValueError(f"{name}: SCHED_FIFO {s.priority} would not be below the control loop's {LOOP_PRIORITY}")

    def when(self, realtime: bool) -> ChildRealtime:
        """These settings, or all ``off`` when the runtime runs without realtime settings."""
        off = RealtimeSettings()
        return self if realtime else ChildRealtime(**{f.name: off for f in fields(self)})


def light_loop_process(in_process_work: dict[str, bool]) -> bool:
    """Whether the loop's process may lift its other threads to ``SCHED_FIFO`` :data:`LOOP_PROCESS_THREADS_PRIORITY`.

    ``in_process_work``: for each kind of bulk work (the stand-in's physics and rendering, the video pipeline, the
    operator link's parsing of untrusted input, the policy's inference, the recorder's writer) whether it runs in
    this process. Any of them at ``SCHED_FIFO`` would take its core from the stand-in's physics; so only a process
    with none of them lifts.
    """
    return not any(in_process_work.values())
