"""The policy's mood over Zenoh (``teleop/mood``, std_msgs/String): switches live, refuses bad samples (issue #7)."""

from __future__ import annotations

import ast
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")  # PolicySource.set_mood checks moods with policy.flow.inference

import zenoh  # noqa: E402

from drivers.protocol import ProtocolError, decode_string, encode_string  # noqa: E402
from drivers.session import session_config  # noqa: E402
from drivers.testing import REPO_ROOT, DriverProcess, free_port, wait_for  # noqa: E402
from kinematics.description import RobotDescription  # noqa: E402
from kinematics.targets import BodyTargets  # noqa: E402
from sim_backend import SimBackend, SimConfig  # noqa: E402
from teleop_rt.mood_zenoh import MoodZenoh, MoodZenohConfig, MoodZenohError  # noqa: E402
from teleop_rt.operator.moods import LinkMoods  # noqa: E402
from teleop_rt.policy_source import PolicySource, PolicySourceConfig  # noqa: E402

GOOD = encode_string("happy")
MALFORMED = b"\x00\x01\x00\x00\x09\x00\x00\x00hap"  # length 9, three bytes: truncated
UNKNOWN = encode_string("joyful")
OVERSIZED = encode_string("happy" + " " * 400)  # a valid String, but over the 256-byte cap

# A foreign publisher in its own process: plain zenoh + the project's CDR; one hex payload per stdin line.
PUBLISHER = """
import sys, zenoh
from drivers.session import session_config
s = zenoh.open(session_config(connect=[sys.argv[1]]))
try:
    pub = s.declare_publisher(sys.argv[2])
    print("ready", flush=True)
    for line in sys.stdin:
        pub.put(bytes.fromhex(line.strip()))
        print("put", flush=True)
finally:
    s.close()
"""


class StubChunker:
    """The mood part of an AsyncChunker; every step is the rest head."""

    def __init__(self, mood: str = "calm") -> None:
        self.mood = mood

    def set_mood(self, mood: str) -> None:
        from policy.flow.inference import check_mood

        check_mood(mood)
        self.mood = mood

    def next(self, state: object, target: object, stamp_ns: int = 0) -> BodyTargets:
        return BodyTargets(head_orientation=np.array([0.0, 0.0, 0.0, 1.0]), stamp_ns=stamp_ns)

    def close(self) -> None:
        pass


@pytest.fixture()
def source(description: RobotDescription) -> Iterator[PolicySource]:
    with SimBackend(description, SimConfig(realtime=False)) as sim:
        src = PolicySource(description, sim, StubChunker(), PolicySourceConfig(threaded=False))
        yield src
        src.close()


class Publisher:
    """The PUBLISHER script as a child process (always killed)."""

    def __init__(self, endpoint: str, key: str = "teleop/mood") -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, endpoint, key], cwd=REPO_ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "ready"

    def put(self, payload: bytes) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(payload.hex() + "\n")
        self.proc.stdin.flush()
        assert self.proc.stdout.readline().strip() == "put"

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


def put_until(pub: Publisher, payload: bytes, cond: Any, what: str) -> None:
    """Put ``payload`` until ``cond()``: the first puts may precede the subscriber's route reaching the publisher."""

    def again() -> bool:
        if cond():
            return True
        pub.put(payload)
        time.sleep(0.02)
        return bool(cond())

    wait_for(again, 20.0, what)


def test_string_cdr_round_trip_and_malformed() -> None:
    assert decode_string(encode_string("curious")) == "curious"
    assert decode_string(encode_string("happy") + b"\x00\x00") == "happy"  # alignment padding some middlewares add
    for bad in (b"", b"junk", MALFORMED, encode_string("happy") + b"xx", b"\x00\x01\x00\x00\x03\x00\x00\x00\xff\xfe\x00"):
        with pytest.raises(ProtocolError):
            decode_string(bad)
    with pytest.raises(TypeError):
        encode_string(3)  # type: ignore[arg-type]


def test_handle_applies_known_moods_and_rejects_the_rest(source: PolicySource, caplog: pytest.LogCaptureFixture) -> None:
    mood = MoodZenoh(source)  # handle() needs no session
    assert mood.handle(encode_string(" Sad ")) == "sad" and source.mood == "sad"
    for payload, counter in (
        (OVERSIZED, "rejected_oversized"),
        (MALFORMED, "rejected_malformed"),
        (UNKNOWN, "rejected_unknown"),
        (encode_string(""), "rejected_unknown"),
    ):
        assert mood.handle(payload) is None
        assert source.mood == "sad"  # unchanged
        assert mood.last_rejection is not None and mood.last_rejection.startswith(counter)
    assert mood.counters == {"received": 5, "applied": 1, "rejected_oversized": 1, "rejected_malformed": 1, "rejected_unknown": 2}
    assert "mood on 'teleop/mood' refused (rejected_oversized)" in caplog.text  # the first refusal is logged with its reason


def test_bad_configs_are_refused() -> None:
    for bad in ("", "a//b", "/teleop/mood"):
        with pytest.raises(ValueError, match="not a Zenoh key expression"):
            MoodZenohConfig(key=bad)
    with pytest.raises(ValueError, match="max_bytes"):
        MoodZenohConfig(max_bytes=0)


def test_a_busy_endpoint_is_a_clear_error_and_leaves_nothing_open(source: PolicySource) -> None:
    port = free_port()
    other = zenoh.open(session_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        mood = MoodZenoh(source, MoodZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
        with pytest.raises(MoodZenohError, match="cannot open the Zenoh session"):
            mood.start()
        assert mood._session is None and mood._subscriber is None
        mood.close()  # idempotent
    finally:
        other.close()


def test_a_publisher_process_switches_the_mood_and_bad_samples_are_counted(source: PolicySource) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with MoodZenoh(source, MoodZenohConfig(listen=(endpoint,))) as mood:
        pub = Publisher(endpoint)
        try:
            put_until(pub, GOOD, lambda: source.mood == "happy", "the mood to switch to happy")
            applied = mood.counters["applied"]
            for payload, counter in ((MALFORMED, "rejected_malformed"), (UNKNOWN, "rejected_unknown"), (OVERSIZED, "rejected_oversized")):
                pub.put(payload)
                wait_for(lambda counter=counter: mood.counters[counter] == 1, 10.0, counter)  # the route is up: each put arrives once
                assert source.mood == "happy"
            pub.put(encode_string("fear"))
            wait_for(lambda: source.mood == "fear", 10.0, "the mood to switch to fear")
            assert mood.counters["applied"] == applied + 1
        finally:
            pub.close()
    assert mood._session is None  # closed on exit


class FakeLink:
    """The part of OperatorLinkServer PolicySource reads."""

    def __init__(self) -> None:
        self.sample: Any = None

    def poll_events(self) -> list[Any]:
        return []

    def latest(self) -> Any:
        return self.sample


class Sample:
    def __init__(self, mood: str) -> None:
        self.mood = mood


def test_a_zenoh_mood_is_not_undone_by_the_apps_repeated_action_name(description: RobotDescription) -> None:
    link = FakeLink()
    with SimBackend(description, SimConfig(realtime=False)) as sim:
        src = PolicySource(description, sim, StubChunker(), PolicySourceConfig(threaded=False), moods=LinkMoods(link))
        link.sample = Sample("curious")
        src.poll(0)
        assert src.mood == "curious"  # the app's ActionName switched it
        MoodZenoh(src).handle(encode_string("sad"))
        for k in range(1, 4):
            link.sample = Sample("curious")  # the app repeats its ActionName in every frame
            src.poll(k * 100_000_000)
        assert src.mood == "sad"
        link.sample = Sample("angry")  # a change on the app wins again
        src.poll(500_000_000)
        assert src.mood == "angry"
        src.close()


def _status_of(stdout: str) -> dict[str, Any]:
    line = [ln for ln in stdout.splitlines() if ln.startswith("teleop-rt: stopped; ")][-1]
    return dict(ast.literal_eval(line[len("teleop-rt: stopped; ") :]))


def test_the_autonomous_command_hears_the_mood_key() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [
        sys.executable,
        "-m",
        "teleop_rt",
        "--log-level",
        "WARNING",
        "autonomous",
        "--mood",
        "calm",
        "--duration",
        "6",
        "--port",
        str(free_port()),
        "--no-realtime",
        "--mood-listen",
        endpoint,
    ]
    proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    s = zenoh.open(session_config(connect=[endpoint]))  # a second session in this process publishes
    try:
        pub = s.declare_publisher("teleop/mood")
        while proc.poll() is None:  # until it stops by itself: the runtime's session must not keep it alive
            for payload in (MALFORMED, UNKNOWN, OVERSIZED, GOOD):
                pub.put(payload)
            time.sleep(0.05)
        out, err = proc.communicate(timeout=60)
    finally:
        s.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    status = _status_of(out)
    assert status["mood"] == "happy" and status["policy_error"] is None
    counters = status["mood_zenoh"]
    assert counters["key"] == "teleop/mood" and counters["applied"] >= 1
    assert counters["rejected_malformed"] >= 1 and counters["rejected_unknown"] >= 1 and counters["rejected_oversized"] >= 1


def test_the_autonomous_command_refuses_a_busy_mood_endpoint_and_a_bad_key() -> None:
    port = free_port()
    other = zenoh.open(session_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        busy = subprocess.run(
            [
                sys.executable,
                "-m",
                "teleop_rt",
                "autonomous",
                "--duration",
                "1",
                "--port",
                str(free_port()),
                "--no-realtime",
                "--mood-listen",
                f"tcp/127.0.0.1:{port}",
            ],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        other.close()
    assert busy.returncode == 2 and "cannot open the Zenoh session" in busy.stderr and "Traceback" not in busy.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "teleop_rt", "autonomous", "--mood-key", "a//b", "--duration", "1"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "--mood-key" in bad.stderr and "Traceback" not in bad.stderr


def test_the_runtime_with_the_zenoh_backend_hears_the_mood_key(description: RobotDescription) -> None:
    from drivers.backend import ZenohBackend, ZenohBackendConfig
    from teleop_rt.loop import LoopConfig
    from teleop_rt.operator.server import OperatorLinkConfig
    from teleop_rt.runtime import Runtime, RuntimeConfig
    from video import VideoConfig

    sim_ep, mood_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    config = RuntimeConfig(
        backend="zenoh",
        autonomous=True,
        mood="calm",
        link=OperatorLinkConfig(port=0),
        loop=LoopConfig(realtime=False),
        video=VideoConfig(enabled=False),
        mood_zenoh=MoodZenohConfig(listen=(mood_ep,)),
    )
    with DriverProcess(["sim", "--listen", sim_ep, "--cameras", "none"]):
        backend = ZenohBackend(description, ZenohBackendConfig(connect=(sim_ep,)))
        runtime = Runtime(config, backend=backend)
        with runtime:
            assert runtime.mood_zenoh is not None and runtime.policy is not None
            pub = Publisher(mood_ep)
            try:
                put_until(
                    pub,
                    encode_string("bored"),
                    lambda: runtime.policy is not None and runtime.policy.mood == "bored",
                    "the mood to switch to bored",
                )
                pub.put(UNKNOWN)
                wait_for(
                    lambda: runtime.mood_zenoh is not None and runtime.mood_zenoh.counters["rejected_unknown"] == 1,
                    10.0,
                    "the unknown mood's rejection",
                )
                assert runtime.policy.mood == "bored"
            finally:
                pub.close()
        assert runtime.mood_zenoh._session is None  # closed by stop()


def test_interpolating_two_ears_at_pi_stays_within_pi() -> None:
    """Found by the transformer's roll-outs (its ears saturate at the clip, pi): (1 - w) pi + w pi can round past pi.

    (A PolicySource fix tested here, beside the other PolicySource mood tests.)
    """
    import math

    from teleop_rt.policy_source import interpolate_targets

    a = BodyTargets(head_orientation=np.array([0.0, 0.0, 0.0, 1.0]), ears=(math.pi, -math.pi))
    for w in np.linspace(0.0, 0.99, 100):
        t = interpolate_targets(a, a, float(w), 0)
        assert abs(t.ears[0]) <= math.pi and abs(t.ears[1]) <= math.pi


def test_a_threaded_source_steps_only_once_started_and_cannot_restart(description: RobotDescription) -> None:
    with SimBackend(description, SimConfig(realtime=False)) as sim:
        src = PolicySource(description, sim, StubChunker(), PolicySourceConfig(threaded=True))  # no thread yet
        with pytest.raises(RuntimeError, match="start"):
            src.poll(0)
        assert src.start() is src and src.start() is src  # idempotent
        src.poll(0)
        assert src.wait_idle(60.0) and src.steps == 1 and src.error is None
        src.close()
        with pytest.raises(RuntimeError, match="closed"):
            src.start()
