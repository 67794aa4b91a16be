"""The loop process's other threads below the loop (drivers.realtime.lift_normal_threads, Runtime's lift).

Checked against what the kernel says (/proc, sched_getscheduler). The runtime's lift runs in a subprocess: it changes
the scheduling of every normal thread of its process, which must not happen to the test runner's own threads.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from drivers.realtime import RealtimeSettings, apply_realtime, lift_normal_threads
from teleop_rt.process_realtime import LOOP_PROCESS_THREADS_PRIORITY, light_loop_process
from tests.helpers import REPO_ROOT


def _waiting_thread(setup: RealtimeSettings | None = None) -> tuple[threading.Thread, threading.Event, list[int]]:
    """A thread that (optionally) applies ``setup`` to itself, then waits until released; its native id in the list."""
    release, ready = threading.Event(), threading.Event()
    ident: list[int] = []

    def run() -> None:
        if setup is not None:
            apply_realtime(setup)
        ident.append(threading.get_native_id())
        ready.set()
        release.wait(60)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(60)
    return thread, release, ident


def test_normal_threads_are_lifted_and_skipped_or_realtime_ones_are_left() -> None:
    target, release_target, (target_id,) = _waiting_thread()
    skipped, release_skipped, (skipped_id,) = _waiting_thread()
    fifo, release_fifo, (fifo_id,) = _waiting_thread(RealtimeSettings("fifo", priority=30))
    try:
        # everything of the test runner but the three threads is skipped, and one of the three too
        others = {int(t) for t in os.listdir("/proc/self/task")} - {target_id, fifo_id}
        lift = lift_normal_threads(12, skip=frozenset(others))
        if lift.refused:  # no CAP_SYS_NICE here: reported, nothing changed
            assert lift.lifted == 0 and os.sched_getscheduler(target_id) == os.SCHED_OTHER
            assert "SCHED_FIFO 12" in lift.refused[0]
            return
        assert lift.lifted == 1 and lift.as_dict() == {"policy": "SCHED_FIFO", "priority": 12, "lifted": 1, "refused": []}
        assert os.sched_getscheduler(target_id) == os.SCHED_FIFO and os.sched_getparam(target_id).sched_priority == 12
        assert os.sched_getscheduler(skipped_id) == os.SCHED_OTHER
        if os.sched_getscheduler(fifo_id) == os.SCHED_FIFO:  # it got its own 30: a realtime thread is not lowered
            assert os.sched_getparam(fifo_id).sched_priority == 30
    finally:
        for release in (release_target, release_skipped, release_fifo):
            release.set()
        for thread in (target, skipped, fifo):
            thread.join(60)


@pytest.mark.parametrize("priority", [0, 100, -1, True, 10.0, "10"])
def test_a_priority_outside_1_99_is_refused(priority: object) -> None:
    with pytest.raises(ValueError, match="1..99"):
        lift_normal_threads(priority)  # type: ignore[arg-type]  # the wrong types are the point


def test_only_a_process_without_bulk_work_lifts() -> None:
    light = {"stand-in": False, "video": False, "link": False, "policy": False, "recorder": False}
    assert light_loop_process(light)
    for kind in light:
        assert not light_loop_process({**light, kind: True}), kind


_RUNTIME_SCRIPT = """
import json, os, threading
from teleop_rt.loop import LoopConfig
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig

def policies():
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            out[int(tid)] = (os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority)
        except ProcessLookupError:
            pass
    return out

config = RuntimeConfig(backend=BACKEND, link=OperatorLinkConfig(port=0, token="t" * 16), loop=LoopConfig(realtime=True))
with Runtime(config) as runtime:
    lift = runtime.thread_lift
    seen = policies()
    main = threading.main_thread().native_id
    loop = runtime._thread.native_id
    print(json.dumps({
        "lift": None if lift is None else lift.as_dict(),
        "main": seen[main], "loop": seen.get(loop),
        "fifo10": sum(1 for p in seen.values() if p == (os.SCHED_FIFO, PRIORITY)),
        "fifo": os.SCHED_FIFO, "other": os.SCHED_OTHER,
    }))
"""


def _run_runtime(backend: str) -> dict[str, object]:
    script = _RUNTIME_SCRIPT.replace("BACKEND", repr(backend)).replace("PRIORITY", str(LOOP_PROCESS_THREADS_PRIORITY))
    env = dict(os.environ, LP_NUM_THREADS="1", MUJOCO_GL="egl")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=REPO_ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(line for line in proc.stdout.splitlines() if line.startswith("{"))
    report: dict[str, object] = json.loads(line)
    return report


def test_the_runtime_lifts_its_threads_below_the_loop_with_the_stand_in_as_a_child() -> None:
    got = _run_runtime("standin")
    lift = got["lift"]
    assert isinstance(lift, dict) and lift["priority"] == LOOP_PROCESS_THREADS_PRIORITY
    if lift["refused"]:  # not permitted here: it says so, and the threads run as they were
        assert lift["lifted"] == 0 and got["fifo10"] == 0
        return
    assert isinstance(lift["lifted"], int) and lift["lifted"] >= 3  # the command publisher, Zenoh's threads, the link proxy's
    assert got["fifo10"] >= lift["lifted"] - 2  # a few may have ended since (a start-up helper thread)
    assert got["main"] == [got["other"], 0]  # the caller's thread is left as it was
    assert got["loop"] == [got["fifo"], 50]  # the loop keeps its own, above them


def test_a_runtime_with_bulk_work_in_its_process_lifts_nothing() -> None:
    got = _run_runtime("sim")  # the in-process stand-in: its physics and rendering are threads of this process
    assert got["lift"] is None and got["fifo10"] == 0
