"""The policy's inference in its own process (issue #13): real processes, real Zenoh, the bundled checkpoint."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")

from drivers.testing import REPO_ROOT, wait_for  # noqa: E402
from kinematics.description import load_description  # noqa: E402
from policy.flow.errors import CheckpointError  # noqa: E402
from teleop_rt.child_restart import RestartPolicy  # noqa: E402
from teleop_rt.loop import LoopConfig  # noqa: E402
from teleop_rt.measure.standin import wait_alive  # noqa: E402
from teleop_rt.operator.server import OperatorLinkConfig  # noqa: E402
from teleop_rt.policy_link import PolicyProcess  # noqa: E402
from teleop_rt.policy_wire import MAX_CHUNK_BYTES, ChunkReply, ChunkRequest, PolicyWireError  # noqa: E402
from teleop_rt.runtime import Runtime, RuntimeConfig  # noqa: E402
from video import VideoConfig  # noqa: E402

HANG_S = 300.0  # hang guards only: nothing here is a timing assertion


def _chunk(rows: int = 16, width: int = 38, fill: float = 0.1, version: int = 1, mood: int = 0) -> bytes:
    head = struct.pack("<4sBBHHIqf", b"TPCH", version, mood, rows, width, 7, 1, 1.0)
    return head + np.full((rows, width), fill, dtype="<f8").tobytes()


BAD_CHUNKS = {
    "nan": (_chunk(fill=float("nan")), "non_finite"),
    "inf": (_chunk(fill=float("inf")), "non_finite"),
    "huge": (_chunk(fill=1e6), "out_of_range"),
    "short_rows": (_chunk(rows=15), "wrong_shape"),
    "wrong_width": (_chunk(width=37), "wrong_shape"),
    "truncated": (_chunk()[:-8], "wrong_shape"),
    "version": (_chunk(version=2), "version"),
    "garbage": (b"not a chunk at all, just some bytes", "malformed"),
    "oversized": (b"\0" * (MAX_CHUNK_BYTES + 1), "oversized"),
}


def test_request_and_chunk_round_trip() -> None:
    rng = np.random.default_rng(0)
    req = ChunkRequest.of("happy", rng.normal(size=(3, 32)), rng.normal(size=(3, 7)), 123, 9)
    back = ChunkRequest.decode(req.encode())
    assert back.mood == "happy" and back.stamp_ns == 123 and back.request_id == 9
    assert np.array_equal(back.state, req.state) and np.array_equal(back.target, req.target)
    rep = ChunkReply("fear", rng.normal(size=(16, 38)), 9, 123, 4.5)
    got = ChunkReply.decode(rep.encode(), rows=16)
    assert got.mood == "fear" and got.request_id == 9 and np.array_equal(got.actions, rep.actions)


@pytest.mark.parametrize("name", sorted(BAD_CHUNKS))
def test_bad_chunks_are_refused(name: str) -> None:
    with pytest.raises(PolicyWireError):
        ChunkReply.decode(BAD_CHUNKS[name][0], rows=16)


def test_bad_requests_are_refused() -> None:
    with pytest.raises(PolicyWireError):
        ChunkRequest.of("joy", np.zeros((1, 32)), np.zeros((1, 7)), 0, 0)
    with pytest.raises(PolicyWireError):
        ChunkRequest.of("calm", np.full((1, 32), np.nan), np.zeros((1, 7)), 0, 0)
    with pytest.raises(PolicyWireError):
        ChunkRequest.of("calm", np.zeros((2, 32)), np.zeros((1, 7)), 0, 0)
    good = ChunkRequest.of("calm", np.zeros((2, 32)), np.zeros((2, 7)), 0, 0).encode()
    for raw in (good[:-1], good + b"\0" * 8, b"TPRQ", good.replace(b"TPRQ", b"XXXX")):
        with pytest.raises(PolicyWireError):
            ChunkRequest.decode(raw)


def test_a_bad_checkpoint_is_a_clear_error_at_start(tmp_path: Path) -> None:
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"this is no checkpoint")
    process = PolicyProcess(bad)
    with pytest.raises(CheckpointError, match="could not load the checkpoint"):
        process.start()
    assert not process.alive


def test_autonomous_through_the_inference_process_holds_when_it_dies_is_restarted_and_leaves_no_child() -> None:
    description = load_description()
    config = RuntimeConfig(
        backend="standin",
        link=OperatorLinkConfig(port=0, allow_legacy=True),
        loop=LoopConfig(realtime=False),
        stream_cameras=(),
        video=VideoConfig(enabled=False),
        autonomous=True,
        mood="curious",
    )
    runtime = Runtime(config)
    assert runtime.policy_process is not None  # the stand-in's layout: inference leaves the loop's process
    neck = [description.index(n) for n in description.joint_names if n.startswith("neck")]
    try:
        runtime.start()
        pp, policy = runtime.policy_process, runtime.policy
        assert policy is not None
        wait_alive(runtime.backend, HANG_S)
        state0 = runtime.backend.read_state()
        assert state0 is not None
        q0 = state0.position.copy()

        def status() -> dict[str, Any]:
            return dict(runtime.last_status or {})

        def moved() -> bool:
            s = runtime.backend.read_state()
            return s is not None and float(np.max(np.abs(s.position[neck] - q0[neck]))) > np.radians(1) and policy.steps >= 20

        wait_for(moved, HANG_S, "the policy (in its process) moves the stand-in's neck", detail=status)
        wait_for(lambda: status().get("mode") == "active" and "policy" in status(), HANG_S, "the active mode in the status", detail=status)
        assert policy.error is None and status()["policy"]["process"]["alive"] and status()["policy"]["child"]["chunks"] >= 2
        assert pp.counts()["chunks"] >= 2  # chunks that came over Zenoh into this process

        # hostile chunks on the chunk key and requests on the request key: refused and counted, the policy goes on
        session = pp._session  # the link's own Zenoh session: its puts reach its own subscriber through Zenoh
        for raw, _ in BAD_CHUNKS.values():
            session.put(pp.keys.chunk, raw)
        for raw in (b"garbage", ChunkRequest.of("calm", np.zeros((1, 32)), np.zeros((1, 7)), 0, 0).encode()[:-4]):
            session.put(pp.keys.request, raw)
        expected: dict[str, int] = {}
        for _, reason in BAD_CHUNKS.values():
            expected[reason] = expected.get(reason, 0) + 1
        wait_for(lambda: pp.rejected == expected, HANG_S, "the hostile chunks refused by reason", detail=lambda: pp.rejected)
        wait_for(lambda: status()["policy"]["child"].get("rejected", 0) >= 2, HANG_S, "the hostile requests refused by the child")
        steps = policy.steps
        wait_for(lambda: policy.steps > steps + 10, HANG_S, "steps after the hostile messages")
        assert policy.error is None and policy.waiting is None

        # the robot stops for a moment (the stand-in SIGSTOPped: its joint states stop, a backend fault): the loop holds;
        # when it is back the policy, still on time, asks to re-engage by itself (no operator to ask in autonomous mode)
        standin = runtime.standin
        assert standin is not None and standin.process.proc is not None
        engagements = runtime.loop.counters.engagements
        os.kill(standin.process.proc.pid, signal.SIGSTOP)
        try:
            wait_for(lambda: status().get("mode") == "fault", HANG_S, "the backend fault while the stand-in is stopped", detail=status)
        finally:
            os.kill(standin.process.proc.pid, signal.SIGCONT)
        wait_for(
            lambda: runtime.loop.counters.engagements > engagements and status().get("mode") == "active",
            HANG_S,
            "the policy re-engaged after the backend recovered",
            detail=status,
        )

        # the inference process stops answering (SIGSTOP: alive, silent): the robot holds, the status says why ...
        assert pp.process.proc is not None
        os.kill(pp.process.proc.pid, signal.SIGSTOP)
        try:

            def silent() -> bool:
                s = status()
                return s.get("mode") != "active" and "silent" in (s.get("policy", {}).get("failure") or "")

            wait_for(silent, HANG_S, "the hold while the inference process is silent", detail=status)
        finally:
            os.kill(pp.process.proc.pid, signal.SIGCONT)
        # ... and when it speaks again the steps come back
        steps = policy.steps
        wait_for(lambda: pp.failure() is None and policy.steps > steps + 5, HANG_S, "steps after the silence", detail=status)

        # the inference process dies: the source goes stale, the robot holds, the status says why ...
        first_pid = pp.process.proc.pid
        pp.process.sigkill()

        def held() -> bool:
            s = status()
            failure = s.get("policy", {}).get("failure") or ""
            return s.get("mode") != "active" and "exited (code -9)" in failure

        wait_for(held, HANG_S, "the hold after the inference process died", detail=status)
        assert runtime.loop.supervisor.holds >= 1 and runtime.loop_error is None
        # ... then the watcher starts another on the same endpoint; its first status clears the failure and the policy
        # drives the robot again by itself, as after any hold in autonomous mode
        wait_for(lambda: status()["policy"]["process"]["restarts"] == 1, HANG_S, "the inference process restarted", detail=status)
        engagements = runtime.loop.counters.engagements
        steps = policy.steps
        wait_for(
            lambda: pp.failure() is None and policy.steps > steps + 5 and status().get("mode") == "active",
            HANG_S,
            "steps from the restarted inference process",
            detail=status,
        )
        process = status()["policy"]["process"]
        assert process["alive"] and process["pid"] != first_pid and process["last_restart"]["cause"] == "killed by SIGKILL"
        assert runtime.loop.counters.engagements > engagements and runtime.loop_error is None
    finally:
        runtime.stop()
    assert runtime.policy_process is not None and not runtime.policy_process.alive


def test_a_hung_inference_process_is_killed_and_restarted_then_the_budget_runs_out() -> None:
    restart = RestartPolicy(backoff_s=0.1, max_restarts=1, hang_s=2.0)  # one restart within the window, then final
    pp = PolicyProcess(restart=restart).start()
    try:
        first = pp.process.proc
        assert first is not None
        os.kill(first.pid, signal.SIGSTOP)  # alive, silent: after hang_s the watcher kills it and starts another
        wait_for(lambda: pp.watcher.status()["restarts"] == 1 and pp.failure() is None, HANG_S, "the hung child replaced")
        process = pp.status_fields()["policy"]["process"]
        assert process["hangs"] == 1 and process["pid"] != first.pid and first.poll() == -signal.SIGKILL
        assert process["last_restart"]["cause"].startswith("hung: no sign of life for ")
        pp.process.sigkill()  # a second death within the window: not restarted, and the status says it is final
        wait_for(lambda: "not restarted again" in (pp.failure() or ""), HANG_S, "the final failure")
        assert pp.watcher.status()["gave_up"] and pp.watcher.status()["restarts"] == 1 and not pp.alive
    finally:
        pp.stop()
    assert not pp.alive


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not reaped by a dead parent's init yet) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_the_inference_process_does_not_outlive_its_parent() -> None:
    sig = signal.SIGKILL  # no chance to clean up (SIGTERM of a parent without a handler ends it the same way; Ctrl-C of
    # the runtime goes through Runtime.stop(), the test above)
    script = (
        "import sys, time\n"
        "from teleop_rt.policy_link import PolicyProcess\n"
        "p = PolicyProcess().start()\n"
        "print(p.process.proc.pid, flush=True)\n"
        "time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline()
        child = int(line)
        assert _alive(child)
        parent.send_signal(sig)
        parent.wait(HANG_S)
        wait_for(lambda: not _alive(child), HANG_S, f"the inference process gone after {sig.name} of its parent")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)


class PausableHealth:
    """The lock-step stand-in, whose health can be made to report a fault for a while (a driver that stalls)."""

    def __init__(self, sim: Any) -> None:
        self.sim = sim
        self.faulted = False

    def health(self) -> list[Any]:
        from kinematics.robot_interface import ComponentHealth

        return [ComponentHealth("test.fault", False, "paused")] if self.faulted else self.sim.health()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)


def test_the_policy_re_engages_after_a_backend_fault_while_its_steps_stayed_on_time(backend: Any, policy: Any) -> None:
    from teleop_rt.loop_factory import build_loop
    from teleop_rt.policy_chunks import LocalChunkService
    from teleop_rt.policy_source import PolicySource, PolicySourceConfig
    from teleop_rt.supervisor import Mode
    from teleop_rt.timing import SyntheticClock

    description = load_description()
    flaky = PausableHealth(backend)
    source = PolicySource.from_service(description, flaky, LocalChunkService(policy, seed=0), "calm", PolicySourceConfig(seed=0))  # type: ignore[arg-type]  # duck-typed backend
    clock = SyntheticClock(start_ns=5_000_000_000, read_ns=1)
    loop = build_loop(description, flaky, source, LoopConfig(rate_hz=120.0), clock=clock)  # type: ignore[arg-type]
    modes = []
    for tick in range(120 * 4):
        flaky.faulted = 120 <= tick < 150  # 0.25 s of fault after 1 s, the policy's steps on time throughout
        modes.append(loop.tick(clock.t_ns).mode)
        backend.step(1.0 / 120.0)
        clock.t_ns += round(1e9 / 120.0)
    assert Mode.FAULT in modes[120:150]
    assert loop.counters.engagements == 2 and modes[-1] is Mode.ACTIVE  # re-engaged by itself once the robot was back
    assert loop.supervisor.holds == 0  # never stale: the hold was the backend's
