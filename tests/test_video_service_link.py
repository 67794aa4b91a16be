"""The robot-head stream reaches a v1 headset through the real runtime, at its own rate, schema-valid."""

from __future__ import annotations

import json
import secrets
import time

import jsonschema
from websockets.sync.client import connect

from teleop_rt.loop import LoopConfig
from teleop_rt.operator.server import OperatorLinkConfig
from teleop_rt.runtime import Runtime, RuntimeConfig

SCHEMA = json.loads(open("teleop_rt/operator/schema/operator_v1.schema.json").read())


def test_robot_head_messages_reach_the_headset_faster_than_status() -> None:
    token = secrets.token_urlsafe(12)
    config = RuntimeConfig(link=OperatorLinkConfig(port=0, token=token), loop=LoopConfig(realtime=False))
    with Runtime(config) as runtime, connect(f"ws://127.0.0.1:{runtime.link.port}") as ws:
        ws.send(json.dumps({"type": "hello", "version": 1, "token": token}))
        counts = {"robot_head": 0, "status": 0}
        heads = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            message = ws.recv(timeout=2)
            if isinstance(message, bytes):
                continue
            parsed = json.loads(message)
            if parsed["type"] in counts:
                counts[parsed["type"]] += 1
            if parsed["type"] == "robot_head":
                heads.append(parsed)
    assert counts["robot_head"] > 2 * counts["status"] > 0, counts
    validator = jsonschema.Draft202012Validator({"$defs": SCHEMA["$defs"], "$ref": "#/$defs/server_message"})
    for message in heads[:5]:
        validator.validate(message)
    assert all(b["stamp_ns"] >= a["stamp_ns"] for a, b in zip(heads, heads[1:]))
    q = heads[-1]["orientation"]
    assert abs(sum(q[k] ** 2 for k in "xyzw") - 1.0) < 1e-4
    assert heads[-1]["braked"]  # nobody engaged yet: the robot holds, and the headset is told
