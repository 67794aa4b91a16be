"""``teleop-rt measure fuzz``: a bounded campaign of mutated operator-link messages through a real server.

Messages are valid v1 / legacy messages mutated at random (values swapped
for NaN, huge numbers, wrong types, lone surrogates, deep nesting; keys
removed, added, duplicated; text truncated; bytes flipped and sent as binary
frames), plus a share left valid. They go over real WebSocket connections
to a real :class:`~teleop_rt.operator.server.OperatorLinkServer`; an oracle
(the same parsers run offline, plus the per-connection ``seq`` rule) says
what each should become. The campaign passes when:

* no connection handler crashed (no close 1011, no error logged by websockets);
* the server accepted exactly the messages the oracle accepts (so no
  rejected message moved anything: ``latest()`` only ever holds accepted samples);
* every other message is counted under a documented reason.

A broken rule found on the way (an unsound accepted sample, an undocumented
reason, a rejected message that moved ``latest()``) raises
:class:`OracleViolation`; ``teleop-rt measure fuzz`` prints ``FAIL: <what>``
and exits 1, as it does for a report that is not ok.

The in-suite property tests (``tests/test_fuzz_properties.py``) use the same
oracle with ``hypothesis`` at a bounded example count.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teleop_rt.operator import errors as R
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.legacy import LegacyControl, parse_legacy
from teleop_rt.operator.sample import BLEND_SHAPES, OperatorSample
from teleop_rt.operator.v1 import Episode, Hello, Ping, parse_v1
from teleop_rt.operator.wire import decode_json

#: Every reason a rejection may carry (the documented vocabulary).
REASONS = frozenset(v for k, v in vars(R).items() if k.isupper() and isinstance(v, str))

Q_ID = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_WEIRD: list[Any] = [
    None,
    True,
    False,
    0,
    -1,
    2**63,
    10**30,
    -(10**30),
    1e308,
    -1e308,
    1e-320,
    0.5,
    "",
    "x",
    "NaN",
    "\ud800",
    "\udfff",
    "\u00e9\u6f22\U0001f600",
    "a" * 2000,
    [],
    {},
    [[[[[[[[[[[]]]]]]]]]]],
    {"x": {"y": {"z": {}}}},
    [1, 2, 3],
    {"x": 1.0, "y": 2.0},
]
_TEXT_INJECTIONS = ["NaN", "Infinity", "-Infinity", "1e999", '"\\ud800"', '"\\udc00x"', "[" * 200 + "]" * 200, "tru", '"\\u0000"']


def valid_v1_sample(seq: int) -> dict[str, Any]:
    """A complete valid v1 sample (head, both controllers, face, gaze, mood, target, buttons)."""
    pose = {"position": {"x": 0.1, "y": 1.6, "z": 0.2}, "orientation": dict(Q_ID), "tracked": True}
    hand = {**copy.deepcopy(pose), "trigger": 0.2, "grip": 0.0}
    return {
        "type": "sample",
        "seq": seq,
        "sent_ns": 1_718_000_000_000_000_000 + seq,
        "head": pose,
        "left": hand,
        "right": copy.deepcopy(hand),
        "face": {name: 0.3 for name in BLEND_SHAPES},
        "gaze": {"orientation": dict(Q_ID)},
        "mood": "calm",
        "target_object": copy.deepcopy(pose),
        "buttons": {"recentre": False},
    }


def valid_legacy_frame() -> dict[str, Any]:
    pose = {"position": {"x": 0.1, "y": 1.0, "z": 0.3}, "rotation": dict(Q_ID)}
    return {
        "TargetObject": copy.deepcopy(pose),
        "LeftHand": copy.deepcopy(pose),
        "RightHand": copy.deepcopy(pose),
        "Head": {"position": {"x": 0.0, "y": 1.6, "z": 0.0}, "rotation": dict(Q_ID)},
        "Eye": {"rotation": dict(Q_ID)},
        "ActionName": "Happy",
        "FacialExpression": {name: 0.1 for name in BLEND_SHAPES},
    }


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _delete(obj: Any, path: tuple[Any, ...]) -> None:
    for p in path[:-1]:
        obj = obj[p]
    if isinstance(obj, dict):
        obj.pop(path[-1], None)


def mutate(base: dict[str, Any], rng: np.random.Generator) -> str | bytes:
    """One mutated message (text, or bytes for a binary frame)."""
    obj = copy.deepcopy(base)
    for _ in range(int(rng.integers(1, 4))):
        paths = _paths(obj)
        op = rng.integers(0, 4)
        if not paths or op == 3:
            obj[str(rng.choice(["teleport", "type", "seq", "Head", "x", "\u00e9"]))] = _WEIRD[int(rng.integers(len(_WEIRD)))]
        elif op == 0:
            _set(obj, paths[int(rng.integers(len(paths)))], copy.deepcopy(_WEIRD[int(rng.integers(len(_WEIRD)))]))
        elif op == 1:
            _delete(obj, paths[int(rng.integers(len(paths)))])
        else:
            path = paths[int(rng.integers(len(paths)))]
            if path and isinstance(path[-1], str):
                _set(obj, path, float(rng.normal(0.0, 10.0 ** rng.integers(0, 12))))
    text = json.dumps(obj)  # escapes lone surrogates as \ud800, as a real client's JSON library would
    kind = rng.random()
    if kind < 0.15:  # a token of text somewhere: NaN, 1e999, a lone surrogate escape, deep nesting, a torn literal
        i = int(rng.integers(0, len(text)))
        text = text[:i] + str(rng.choice(_TEXT_INJECTIONS)) + text[i:]
    elif kind < 0.25:
        text = text[: int(rng.integers(0, len(text)))]
    elif kind < 0.30:  # a duplicated key
        text = text.replace('"x":', '"x": 1, "x":', 1)
    elif kind < 0.36:  # flipped bytes, as a binary frame
        data = bytearray(text.encode("utf-8"))
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        return bytes(data)
    return text


class OracleViolation(AssertionError):
    """The link broke a rule the campaign checks: a parser let bad input through, a rejection carried an
    undocumented reason, or a rejected message moved the server's newest sample. (An AssertionError, so a
    property test fails on it; raised, not asserted, so it holds under ``python -O`` too.)"""


def _require(ok: bool, what: str) -> None:
    if not ok:
        raise OracleViolation(what)


def check_accepted(sample: OperatorSample) -> None:
    """What an accepted sample guarantees: finite values, unit quaternions, bounded positions.

    Raises:
        OracleViolation: it does not (a parser let bad input through).
    """
    poses = [sample.head] + [c.pose for c in (sample.left, sample.right) if c is not None]
    if sample.target_object is not None:
        poses.append(sample.target_object)
    for pose in poses:
        _require(
            bool(np.all(np.isfinite(pose.position)) and np.all(np.abs(pose.position) <= 100.0)),
            f"accepted a position that is not finite or beyond 100 m: {pose.position}",
        )
        _require(
            bool(np.all(np.isfinite(pose.orientation))) and abs(float(np.linalg.norm(pose.orientation)) - 1.0) < 1e-6,
            f"accepted an orientation that is not a unit quaternion: {pose.orientation}",
        )
    for c in (sample.left, sample.right):
        if c is not None:
            _require(0.0 <= c.trigger <= 1.0 and 0.0 <= c.grip <= 1.0, f"accepted a trigger/grip outside [0, 1]: {c.trigger}, {c.grip}")
    if sample.gaze is not None:
        _require(abs(float(np.linalg.norm(sample.gaze)) - 1.0) < 1e-6, f"accepted a gaze that is not a unit quaternion: {sample.gaze}")
    _require(all(math.isfinite(v) for v in sample.face.values()), f"accepted a blend-shape that is not finite: {sample.face}")


def _documented(exc: RejectedMessage) -> str:
    _require(exc.reason in REASONS, f"a rejection with an undocumented reason: {exc.reason!r}")
    return exc.reason


def oracle_v1(message: str | bytes, receive_ns: int = 1) -> tuple[str, Any]:
    """What the server must make of a message on an identified v1 connection: ("accepted"|"event"|"pong"|reason, parsed).

    Raises:
        OracleViolation: an accepted sample is unsound, or a rejection's reason is undocumented.
    """
    if isinstance(message, bytes):
        return R.BINARY_MESSAGE, None
    try:
        parsed = parse_v1(decode_json(message), receive_ns)
    except RejectedMessage as exc:
        return _documented(exc), None
    if isinstance(parsed, OperatorSample):
        check_accepted(parsed)
        return "accepted", parsed
    if isinstance(parsed, Hello):
        return R.UNEXPECTED_HELLO, None
    if isinstance(parsed, Episode):
        return "event", parsed
    _require(isinstance(parsed, Ping), f"parse_v1 returned a {type(parsed).__name__}")
    return "pong", parsed


def oracle_legacy(message: str | bytes, receive_ns: int = 1) -> tuple[str, Any]:
    """The same for the authors' app's connection (raises the same)."""
    try:
        parsed = parse_legacy(message, receive_ns, 0)
    except RejectedMessage as exc:
        return _documented(exc), None
    if isinstance(parsed, LegacyControl):
        return "event", parsed
    check_accepted(parsed)
    return "accepted", parsed


@dataclass
class FuzzReport:
    """What a campaign did."""

    messages: int = 0
    accepted: int = 0
    expected_accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    expected_rejected: Counter[str] = field(default_factory=Counter)
    handler_crashes: int = 0  # closes with 1011 / errors websockets logged
    reconnects: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.handler_crashes == 0 and self.accepted == self.expected_accepted and self.rejected == self.expected_rejected

    def lines(self) -> list[str]:
        rate = self.messages / self.seconds if self.seconds else 0.0
        out = [
            f"fuzzed {self.messages} message(s) in {self.seconds:.1f} s ({rate:.0f}/s) over real WebSocket connections",
            f"  handler crashes: {self.handler_crashes}; reconnects: {self.reconnects}",
            f"  accepted {self.accepted} (oracle: {self.expected_accepted}); rejected {sum(self.rejected.values())} (oracle: {sum(self.expected_rejected.values())})",
        ]
        out += [
            f"    {reason}: {n} (oracle {self.expected_rejected.get(reason, 0)})"
            for reason, n in sorted((self.rejected | self.expected_rejected).items())
        ]
        out.append("PASS: 0 crashes, every rejection counted, only oracle-accepted samples reached the loop" if self.ok else "FAIL")
        return out


class _ErrorCounter(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1


def run_campaign(messages: int, seed: int = 0, batch: int = 500) -> FuzzReport:
    """Send ``messages`` fuzzed messages (60 % v1, 40 % legacy) through a real server; see the module docstring."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from teleop_rt.operator.server import OperatorLinkConfig, OperatorLinkServer

    rng = np.random.default_rng(seed)
    report = FuzzReport()
    errors = _ErrorCounter()
    ws_log = logging.getLogger("websockets")
    ws_log.addHandler(errors)
    token = "fuzz-campaign-token"
    t0 = time.monotonic()
    server = OperatorLinkServer(OperatorLinkConfig(port=0, token=token, allow_legacy=True, log_interval_s=60.0)).start()
    quiet = logging.getLogger("teleop_rt.operator.server")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # one warning per reason per minute would still be thousands of lines
    try:
        url = f"ws://127.0.0.1:{server.port}"
        n_v1 = int(messages * 0.6)
        seq = 0

        def session_v1() -> Any:
            ws = connect(url, open_timeout=30, close_timeout=2, max_size=2**20)
            ws.send(json.dumps({"type": "hello", "version": 1, "token": token, "client": "fuzz"}))
            reply = ws.recv(timeout=30)
            if not _is_welcome(reply):  # the campaign cannot start: not a finding about the messages
                ws.close()
                raise RuntimeError(f"the server did not welcome the fuzz client: {reply!r:.300}")
            return ws

        ws = session_v1()
        last_seq = -1
        sent = 0
        while sent < n_v1:
            k = min(batch, n_v1 - sent)
            for _ in range(k):
                seq += 1
                base = (
                    valid_v1_sample(seq)
                    if rng.random() < 0.8
                    else {"type": str(rng.choice(["episode", "ping", "hello"])), "action": "start", "t": 1, "version": 1, "token": token}
                )
                message: str | bytes = json.dumps(base) if rng.random() < 0.2 else mutate(base, rng)
                verdict, parsed = oracle_v1(message)
                if verdict == "accepted":
                    if parsed.seq > last_seq:
                        last_seq = parsed.seq
                        report.expected_accepted += 1
                    else:
                        report.expected_rejected[R.SEQ_NOT_INCREASING] += 1
                elif verdict not in ("event", "pong"):
                    report.expected_rejected[verdict] += 1
                ws.send(message)
            sent += k
            report.messages += k
            ws.send(json.dumps({"type": "ping", "t": sent}))  # the newest reply: when it is back, the batch is handled
            try:
                while True:
                    reply = json.loads(ws.recv(timeout=60))
                    if reply.get("type") == "pong" and reply.get("t") == sent:
                        break
            except ConnectionClosed as exc:
                if exc.rcvd is not None and exc.rcvd.code == 1011:
                    report.handler_crashes += 1
                report.reconnects += 1
                ws = session_v1()
                last_seq = -1  # seq is per connection
            latest = server.latest()
            if latest is not None and latest.protocol == "v1":  # nothing rejected moved it
                _require(
                    latest.seq == last_seq,
                    f"the newest sample has seq {latest.seq}, the newest accepted one {last_seq}: a rejected message moved it",
                )
        ws.close()
        # Legacy: the v1 operator is gone, the app may connect; no replies, so wait on the counters.
        deadline = time.monotonic() + 30
        while server.active_protocol is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        lws = connect(url, open_timeout=30, close_timeout=2, max_size=2**20)
        lws.send("Hello from Unity!")
        before = server.stats()
        base_total = before.accepted + sum(before.rejected.values())
        legacy_expected = 0
        while report.messages < messages:
            k = min(batch, messages - report.messages)
            for _ in range(k):
                message = json.dumps(valid_legacy_frame()) if rng.random() < 0.2 else mutate(valid_legacy_frame(), rng)
                verdict, _ = oracle_legacy(message)
                if verdict == "accepted":
                    report.expected_accepted += 1
                    legacy_expected += 1
                elif verdict != "event":
                    report.expected_rejected[verdict] += 1
                    legacy_expected += 1
                lws.send(message)
            report.messages += k
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                st = server.stats()
                if st.accepted + sum(st.rejected.values()) - base_total >= legacy_expected:
                    break
                time.sleep(0.005)
        lws.close()
        stats = server.stats()
        report.accepted = stats.accepted
        report.rejected = Counter({k: v for k, v in stats.rejected.items() if v})
    finally:
        server.stop()
        quiet.setLevel(level)
        ws_log.removeHandler(errors)
    report.handler_crashes += errors.count
    report.seconds = time.monotonic() - t0
    return report


def _is_welcome(reply: str | bytes) -> bool:
    try:
        parsed = json.loads(reply)
    except ValueError:
        return False
    return isinstance(parsed, dict) and parsed.get("type") == "welcome"


def register(measure_stages: Any) -> Any:
    """Add ``fuzz`` to the ``measure`` stage sub-parsers."""
    from kinematics.support.cli_args import int_in, seed

    p = measure_stages.add_parser(
        "fuzz", help="mutated operator-link messages through a real server: 0 handler crashes, every rejection counted"
    )
    p.add_argument(
        "--messages", type=int_in(100, 10_000_000, "a number of messages"), default=100_000, help="messages to send (default 100000)"
    )
    p.add_argument("--seed", type=seed, default=0, help="seed of the mutations")
    p.set_defaults(func=_cmd)
    return p


def _cmd(args: Any) -> int:
    try:
        report = run_campaign(args.messages, args.seed)
    except OracleViolation as exc:
        print(f"FAIL: {exc}")
        return 1
    print("\n".join(report.lines()))
    return 0 if report.ok else 1
