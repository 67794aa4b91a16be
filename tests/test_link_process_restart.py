"""A dead link process is started again (teleop_rt/child_restart.py, teleop_rt/link_proxy.py), and that moves nothing.

Real children, real WebSockets, the in-process MuJoCo stand-in: the child is SIGKILLed while the operator drives; the
robot holds and brakes; a new child listens on the same port; a new session is held until it engages, as a first one.
"""

from __future__ import annotations

import os
import secrets
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.testing import wait_for
from kinematics.rotations import axis_angle_to_quaternion
from teleop_rt.child_restart import RestartPolicy
from teleop_rt.demo.operator_client import OperatorClient, OperatorClientConfig
from teleop_rt.demo.trace import OperatorTrace
from teleop_rt.link_proxy import RESTART_SEND_GAP_NS, LinkProcess
from teleop_rt.loop import LoopConfig
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig
from teleop_rt.supervisor import Mode, SafetySupervisor, SupervisorConfig
from tests.test_e2e_teleop import Operator, measured, still

FAST = RestartPolicy(backoff_s=0.05, backoff_max_s=0.2, max_restarts=5, window_s=60.0)


def _mode(runtime: Runtime) -> Mode | None:
    decision = runtime.loop.last_decision
    return None if decision is None else decision.mode


def _link_children() -> set[int]:
    """Pids of this process's children that run ``teleop_rt.link_process`` (not zombies)."""
    return children_running("teleop_rt.link_process")


def children_running(module: str) -> set[int]:
    """Pids of this process's children whose command line names ``module`` (not zombies)."""
    found = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            status = (entry / "status").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        ppid = next((line.split()[1] for line in status.splitlines() if line.startswith("PPid:")), "")
        if ppid == str(os.getpid()) and module.encode() in cmdline and "State:\tZ" not in status:
            found.add(int(entry.name))
    return found


def test_the_restart_gap_keeps_a_hold_the_runtime_began_from_resuming_by_itself() -> None:
    """A hold that began on a late tick resumes by itself on the next fresh sample; one across a restart must not."""
    ms = 1_000_000
    for gap, resumes in ((None, True), (RESTART_SEND_GAP_NS, False)):
        sup = SafetySupervisor(SupervisorConfig(stale_after_s=0.1, auto_resume_max_s=2.0))
        assert sup.update(0, 0, engage_requested=True, backend_ok=True).engaged_now
        assert sup.update(10 * ms, 10 * ms, engage_requested=False, backend_ok=True).mode is Mode.ACTIVE
        assert sup.update(200 * ms, None, engage_requested=False, backend_ok=True).mode is Mode.HOLD  # a late tick, no sample
        assert sup.hold_cause == "loop late"
        decision = sup.update(700 * ms, 695 * ms, engage_requested=False, backend_ok=True, send_gap_ns=gap)
        assert decision.resumed is resumes and (decision.mode is Mode.ACTIVE) is resumes


@pytest.fixture()
def runtime_and_token() -> Iterator[tuple[Runtime, str]]:
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False), link_process=True, link_restart=FAST
    )
    with Runtime(config) as runtime:
        assert isinstance(runtime.link, LinkProcess)
        yield runtime, token
    assert not runtime.link.alive and not _link_children()


def test_a_killed_link_process_comes_back_on_its_port_and_the_robot_waits_for_a_new_engage(
    runtime_and_token: tuple[Runtime, str],
) -> None:
    runtime, token = runtime_and_token
    link = runtime.link
    assert isinstance(link, LinkProcess) and link.pid is not None
    port, first_pid = link.port, link.pid
    operator = Operator(runtime, token)
    with operator.client:
        assert wait_for(lambda: _mode(runtime) is Mode.ACTIVE)
        operator.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 1.2))
        assert wait_for(lambda: measured(runtime, "neck_yaw") > 0.3)  # moving when the link dies
        os.kill(first_pid, signal.SIGKILL)
        assert wait_for(lambda: _mode(runtime) is Mode.HOLD)
        assert wait_for(lambda: runtime.loop.last_command is not None and float(np.max(np.abs(runtime.loop.last_command.velocity))) < 1e-6)
        assert measured(runtime, "neck_yaw") < 1.1  # braked where it was, not carried on to the target
        assert wait_for(lambda: link.watcher.restarts == 1 and link.alive)
    assert link.port == port and link.pid != first_pid
    status = wait_for(
        lambda: (s := runtime.last_status) is not None and s["link_process"]["restarts"] == 1 and s["link_process"]["alive"] and s
    )
    fields = status["link_process"]
    assert fields["last_restart"]["cause"] == "killed by SIGKILL" and fields["last_restart"]["exit_code"] == -signal.SIGKILL, fields
    assert fields["gave_up"] is False and fields["exit_code"] is None and "detail" not in fields
    held_at = measured(runtime, "neck_yaw")
    # A new session on the same port that sends samples but has not engaged (no re-centre): the robot stays held.
    quiet = OperatorClient(
        OperatorClientConfig(url=f"ws://127.0.0.1:{port}", token=token, rate_hz=60.0, recentre_first=False), trace=OperatorTrace()
    )
    with quiet:
        assert wait_for(lambda: link.stats().accepted > 30)  # its samples reach the new child
        time.sleep(1.0)  # longer than the supervisor's auto-resume window would need: nothing resumes by itself
        assert _mode(runtime) is Mode.HOLD
        assert abs(measured(runtime, "neck_yaw") - held_at) < 0.01
    # A session that engages (re-centres on its first samples, as a first connection does) drives again.
    operator2 = Operator(runtime, token)
    operator2.state = still(head_q=axis_angle_to_quaternion([0, 0, 1], 0.5))
    with operator2.client:
        assert wait_for(lambda: _mode(runtime) is Mode.ACTIVE)
        assert runtime.loop.counters.engagements == 2
        assert wait_for(lambda: abs(measured(runtime, "neck_yaw")) < 0.02)  # re-centred: the neck heads back to neutral


def test_the_restart_budget_runs_out_and_the_status_says_it_is_final() -> None:
    token = secrets.token_urlsafe(12)
    policy = RestartPolicy(backoff_s=0.05, backoff_max_s=0.1, max_restarts=1, window_s=600.0)
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False), link_process=True, link_restart=policy
    )
    with Runtime(config) as runtime:
        link = runtime.link
        assert isinstance(link, LinkProcess) and link.pid is not None
        os.kill(link.pid, signal.SIGKILL)
        assert wait_for(lambda: link.watcher.restarts == 1 and link.alive)
        assert link.pid is not None
        os.kill(link.pid, signal.SIGTERM)
        assert wait_for(lambda: link.watcher.gave_up)
        status = wait_for(lambda: (s := runtime.last_status) is not None and s["link_process"]["gave_up"] and s)
        fields = status["link_process"]
        assert fields["alive"] is False and fields["restarts"] == 1, fields
        assert fields["last_restart"]["cause"] in ("exit code 0", "killed by SIGTERM"), fields
        assert "not restarted again" in fields["detail"] and "the robot holds" in fields["detail"]
        assert _mode(runtime) is not Mode.ACTIVE
        assert not link.alive and link.watcher.restarts == 1  # it stays down
    assert not _link_children()


def test_a_hung_link_process_is_killed_and_restarted_and_the_status_says_why() -> None:
    """SIGSTOP: the child runs but beats no more. After ``hang_s`` the watcher kills it and starts another."""
    token = secrets.token_urlsafe(12)
    policy = RestartPolicy(backoff_s=0.05, backoff_max_s=0.2, max_restarts=5, window_s=60.0, hang_s=1.5)
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False), link_process=True, link_restart=policy
    )
    with Runtime(config) as runtime:
        link = runtime.link
        assert isinstance(link, LinkProcess) and link.pid is not None
        hung = link.pid
        os.kill(hung, signal.SIGSTOP)
        try:
            assert wait_for(lambda: link.watcher.restarts == 1 and link.alive and link.pid != hung)
        finally:
            try:
                os.kill(hung, signal.SIGCONT)  # only if the test failed before the watcher killed it
            except ProcessLookupError:
                pass
        status = wait_for(lambda: (s := runtime.last_status) is not None and s["link_process"]["restarts"] == 1 and s)
        fields = status["link_process"]
        assert fields["hangs"] == 1 and fields["alive"] is True, fields
        assert fields["last_restart"]["cause"].startswith("hung: no sign of life for"), fields
        assert "SIGKILL" in fields["last_restart"]["cause"], fields
    assert not _link_children()


@pytest.mark.parametrize("hang_s", [0.5, 0.0, -1.0, float("nan"), True, "10"])
def test_a_bad_hang_timeout_is_refused(hang_s: object) -> None:
    with pytest.raises(ValueError, match="hang_s"):
        RestartPolicy(hang_s=hang_s)  # type: ignore[arg-type]  # the wrong values are the point


def test_a_restarted_link_process_leaves_nothing_behind() -> None:
    before = {p.name for p in Path("/dev/shm").glob("teleop-rt-link-*")}
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(
        link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False), link_process=True, link_restart=FAST
    )
    with Runtime(config) as runtime:
        link = runtime.link
        assert isinstance(link, LinkProcess)
        for n in (1, 2):
            pid = link.pid
            assert pid is not None
            os.kill(pid, signal.SIGKILL)
            assert wait_for(lambda n=n: link.watcher.restarts == n and link.alive)
        assert {p.name for p in Path("/dev/shm").glob("teleop-rt-link-*")} == before
    assert not link.alive and link.process is None
    assert {p.name for p in Path("/dev/shm").glob("teleop-rt-link-*")} == before
    assert not _link_children()


@pytest.mark.parametrize("backoff", [0.05, 0.5], ids=["child-starting", "in-backoff"])
def test_stop_during_a_restart_leaves_no_child(backoff: float) -> None:
    """Stop while the new child starts (it is killed, or killed once ready) or during the backoff: nothing is left."""
    link = LinkProcess(OperatorLinkConfig(port=0, token="t" * 16), restart=RestartPolicy(backoff_s=backoff, backoff_max_s=1.0)).start()
    try:
        assert link.pid is not None
        os.kill(link.pid, signal.SIGKILL)
        assert wait_for(lambda: link.starting if backoff < 0.1 else link.watcher.restarting)
    finally:
        link.stop()
    assert not link.alive and link.process is None and not _link_children()
    time.sleep(backoff + 0.5)  # past when a forgotten watcher would have restarted it
    assert not _link_children() and link.watcher.restarts == 0
