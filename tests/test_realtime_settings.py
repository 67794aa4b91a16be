"""Realtime settings per process (drivers.realtime, teleop_rt.process_realtime): the spec form, bad specs refused,
and children that apply their own settings and report what they got, checked against what the kernel says."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import pytest

from drivers.backend import ZenohBackend, ZenohBackendConfig
from drivers.realtime import RealtimeSettings, apply_realtime, scheduling
from drivers.testing import DriverProcess, free_port, wait_for
from kinematics.description import load_description
from teleop_rt.process_realtime import LOOP_PRIORITY, ChildRealtime, loop_settings
from teleop_rt.standin import StandInProcess


@pytest.mark.parametrize(
    "spec, settings",
    [
        ("off", RealtimeSettings()),
        ("fifo:40", RealtimeSettings("fifo", priority=40)),
        ("nice:-5", RealtimeSettings("nice", nice=-5)),
        ("nice:10@0-1+mlock", RealtimeSettings("nice", nice=10, cpus=frozenset({0, 1}), lock_memory=True)),
        ("fifo:50@1,3", RealtimeSettings("fifo", priority=50, cpus=frozenset({1, 3}))),
    ],
)
def test_specs_read_and_write_back(spec: str, settings: RealtimeSettings) -> None:
    assert RealtimeSettings.parse(spec) == settings
    assert RealtimeSettings.parse(settings.spec()) == settings


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "fifo",
        "fifo:0",
        "fifo:100",
        "nice:20",
        "nice:-21",
        "rr:10",
        "fifo:40@",
        "fifo:40@3-1",
        "nice:1@x",
        "nice:1+mlock@0",
        "fifo:4" + "0" * 80,
        "off@99999",
    ],
)
def test_bad_specs_are_refused(spec: str) -> None:
    with pytest.raises(ValueError):
        RealtimeSettings.parse(spec)


def test_children_rank_below_the_loop_and_are_off_without_realtime() -> None:
    assert loop_settings().spec() == f"fifo:{LOOP_PRIORITY}+mlock"
    with pytest.raises(ValueError, match="below the control loop"):
        ChildRealtime(standin=RealtimeSettings("fifo", priority=LOOP_PRIORITY))
    assert {c.spec() for c in vars(ChildRealtime().when(False)).values()} == {"off"}
    assert ChildRealtime().when(True) == ChildRealtime()
    standin = StandInProcess(cameras=())
    args = standin.process.args
    assert args[args.index("--realtime") + 1] == ChildRealtime().standin.spec()


def test_a_thread_gets_the_nice_it_asks_for_and_says_so() -> None:
    got: dict[str, object] = {}
    mine = os.getpriority(os.PRIO_PROCESS, 0)

    def run() -> None:  # nice is per thread on Linux: the test's own thread keeps its own
        got["refused"] = apply_realtime(RealtimeSettings("nice", nice=7))
        got.update(scheduling())

    t = threading.Thread(target=run)
    t.start()
    t.join(30)
    assert got["refused"] == [] and got["policy"] == "SCHED_OTHER" and got["nice"] == 7
    assert os.getpriority(os.PRIO_PROCESS, 0) == mine  # the test's own thread was not changed by it


def _status(port: int) -> dict[str, object]:
    backend = ZenohBackend(load_description(), ZenohBackendConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    backend.connect()
    try:
        status: dict[str, object] | None = None

        def answered() -> bool:
            nonlocal status
            status = backend.driver_status("sim")
            return status is not None

        wait_for(answered, 60.0, "the driver's status reply")
        assert status is not None
        return status
    finally:
        backend.disconnect()


def test_a_driver_child_reports_the_nice_it_runs_with(tmp_path: Path) -> None:
    port = free_port()
    with DriverProcess(["--realtime", "nice:7", "sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]) as proc:
        realtime = _status(port)["realtime"]
        assert isinstance(realtime, dict)
        assert realtime["requested"] == "nice:7" and realtime["refused"] == []
        assert realtime["policy"] == "SCHED_OTHER" and realtime["nice"] == 7
        assert proc.proc is not None
        assert os.getpriority(os.PRIO_PROCESS, proc.proc.pid) == 7  # the kernel agrees (the main thread's id is the pid)
        # The demo's composer applies and reports its own, on the same Zenoh endpoint.
        composer = DriverProcess(
            ["--connect", f"tcp/127.0.0.1:{port}", "--out", str(tmp_path / "c.mp4"), "--duration", "0.5", "--realtime", "nice:9"],
            module="teleop_rt.demo.composer",
        )
        with composer:
            assert composer.proc is not None
            composer.proc.wait(120)
            wait_for(lambda: any(line.startswith("{") for line in composer.output), 30.0, "the composer's summary")
        summary = json.loads(next(line for line in composer.output if line.startswith("{")))
        assert summary["realtime"]["nice"] == 9 and summary["realtime"]["requested"] == "nice:9"


def test_a_fifo_driver_child_gets_it_or_says_it_was_refused() -> None:
    port = free_port()
    with DriverProcess(["--realtime", "fifo:10", "sim", "--listen", f"tcp/127.0.0.1:{port}", "--cameras", "none"]) as proc:
        realtime = _status(port)["realtime"]
        assert isinstance(realtime, dict) and proc.proc is not None
        kernel = os.sched_getscheduler(proc.proc.pid)
        if realtime["refused"]:  # no CAP_SYS_NICE here: it warned and runs with normal scheduling
            assert realtime["policy"] == "SCHED_OTHER" and kernel == os.SCHED_OTHER
            assert any("SCHED_FIFO" in line for line in proc.output)  # the one warning
        else:
            assert realtime["policy"] == "SCHED_FIFO" and realtime["priority"] == 10
            assert kernel == os.SCHED_FIFO and os.sched_getparam(proc.proc.pid).sched_priority == 10
