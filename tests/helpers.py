"""What several test files share: operator-link messages and clients, the CLI as a subprocess.

Waiting is ``drivers.testing.wait_for``; shared fixtures (the robot, a lock-step sim backend, the bundled
policy, an eye-display driver process) are in ``conftest.py``.

Builders return fresh dicts (deep copies of their defaults and overrides), so a test may mutate what it got.
A module that wants other defaults binds them with ``functools.partial`` instead of writing its own builder.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import time
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from drivers.testing import REPO_ROOT, wait_for
from teleop_rt.operator import BLEND_SHAPES, OperatorLinkServer
from teleop_rt.operator.wire import V1_SCHEMA_FILE, CompiledSchema

#: Hang guard for operator-link exchanges [s]: generous, only a failing test ever waits this long.
DEADLINE_S = 60.0
#: The identity quaternion as the wire (Unity axes) writes it.
Q_ID = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
#: A head position 1.6 m up (Unity: y up).
P_HEAD = {"x": 0.0, "y": 1.6, "z": 0.0}

_SERVER_MESSAGE = CompiledSchema(V1_SCHEMA_FILE, "server_message")


def face(value: float = 0.5) -> dict[str, float]:
    """All seven blend-shapes at ``value``."""
    return {name: value for name in BLEND_SHAPES}


def v1_sample(seq: int = 1, **overrides: Any) -> dict[str, Any]:
    """A valid v1 ``sample`` (the head only, at :data:`P_HEAD`); ``overrides`` replace or add top-level fields."""
    msg: dict[str, Any] = {
        "type": "sample",
        "seq": seq,
        "sent_ns": 1_718_000_000_000_000_000 + (seq if isinstance(seq, int) else 0),
        "head": {"position": dict(P_HEAD), "orientation": dict(Q_ID), "tracked": True},
    }
    msg.update(copy.deepcopy(overrides))
    return msg


def legacy_frame(mood: str = "calm", face_value: float = 0.5, **overrides: Any) -> dict[str, Any]:
    """A valid frame of the authors' app (every key it sends); ``overrides`` replace or add top-level keys."""
    frame: dict[str, Any] = {
        "TargetObject": {"position": {"x": 0.0, "y": 0.8, "z": 0.5}, "rotation": dict(Q_ID)},
        "LeftHand": {"position": {"x": -0.2, "y": 1.0, "z": 0.3}, "rotation": dict(Q_ID)},
        "RightHand": {"position": {"x": 0.2, "y": 1.0, "z": 0.3}, "rotation": dict(Q_ID)},
        "Head": {"rotation": dict(Q_ID)},
        "Eye": {"rotation": dict(Q_ID)},
        "ActionName": mood,
        "FacialExpression": face(face_value),
    }
    frame.update(copy.deepcopy(overrides))
    return frame


def client(server: OperatorLinkServer, **kwargs: Any) -> ClientConnection:
    """A real WebSocket client connected to ``server`` on the loopback."""
    return connect(f"ws://127.0.0.1:{server.port}", open_timeout=DEADLINE_S, close_timeout=1, **kwargs)


def recv_json(ws: ClientConnection) -> dict[str, Any]:
    """The next message: text, JSON, and valid against the schema's ``server_message``."""
    message = ws.recv(timeout=DEADLINE_S)
    assert isinstance(message, str)
    obj = json.loads(message)
    _SERVER_MESSAGE.check(obj)
    return obj


def v1_hello(ws: ClientConnection, token: str, name: str = "pytest") -> dict[str, Any]:
    """Say hello with ``token``; returns the ``welcome``."""
    ws.send(json.dumps({"type": "hello", "version": 1, "token": token, "client": name}))
    welcome = recv_json(ws)
    assert welcome["type"] == "welcome" and welcome["version"] == 1, welcome
    return welcome


def send_and_wait_v1(server: OperatorLinkServer, ws: ClientConnection, seq: int, **overrides: Any) -> None:
    """Send v1 sample ``seq`` and wait until the server's ``latest()`` is it."""
    previous = server.latest()
    ws.send(json.dumps(v1_sample(seq, **overrides)))
    wait_for(
        lambda: (s := server.latest()) is not previous and s is not None and s.protocol == "v1" and s.seq == seq,
        DEADLINE_S,
        f"sample {seq}",
    )


def expect_closed(ws: ClientConnection) -> ConnectionClosed:
    """Read until the server closes; returns how (``.rcvd.code``, ``.rcvd.reason``)."""
    with pytest.raises(ConnectionClosed) as info:
        while True:
            ws.recv(timeout=DEADLINE_S)
    return info.value


def run_cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    """``python -m teleop_rt ARGS`` from the repository root (this worktree's code), output captured."""
    return subprocess.run([sys.executable, "-m", "teleop_rt", *args], capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)


def require_steady_realtime_clock(window_s: float = 0.2, max_ppm: float = 100.0) -> None:
    """Skip unless the realtime clock runs with the monotonic one (within ``max_ppm`` over ``window_s``).

    Every process's wire clock is the realtime clock read once at its start-up, then advanced by the monotonic one
    (kinematics.support.clock.WireClock): on one machine two processes' wire clocks agree only while nothing slews
    the realtime clock. This VM's host was seen slewing it at 5000 ppm for minutes, during which "the offset on one
    machine contains 0" is not true of any implementation; such a test checks this first.
    """
    before = time.time_ns() - time.monotonic_ns()
    time.sleep(window_s)
    slew_ppm = abs(time.time_ns() - time.monotonic_ns() - before) / (window_s * 1e9) * 1e6
    if slew_ppm > max_ppm:
        pytest.skip(
            f"the realtime clock is being slewed against the monotonic one ({slew_ppm:.0f} ppm): wire clocks of one machine disagree"
        )
