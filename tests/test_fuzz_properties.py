"""Property-based fuzzing (hypothesis) of the operator link's parsers and the dataset readers, at a bounded example count.

Properties: arbitrary JSON, bytes and Unicode (lone surrogates included), and
mutations of valid v1 / legacy messages, either parse into a sample that
keeps the parser's guarantees (finite, unit quaternions, bounded) or are
rejected with a documented reason; nothing else ever escapes. The dataset
readers (journals, the Unity importer, ``validate``) turn any bytes into a
result or their own error. Then a real server takes a short campaign
(``teleop-rt measure fuzz`` runs the long one) with 0 handler crashes and
every rejection counted. The whole file stays around half a minute.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinematics.description import RobotDescription
from policy.dataset import LeRobotWriter, build_features, validate
from policy.dataset.journal import JournalError, read_journal, recover
from policy.dataset.synthetic import synthetic_row
from teleop_rt.measure.fuzz import (
    REASONS,
    OracleViolation,
    check_accepted,
    mutate,
    oracle_legacy,
    oracle_v1,
    run_campaign,
    valid_legacy_frame,
    valid_v1_sample,
)
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.sample import ControllerInput, OperatorSample, TrackedPose
from teleop_rt.operator.wire import decode_json
from teleop_rt.recording.unity_import import UnityImportError, read_unity_frames

FAST = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# Unicode including lone surrogates (category Cs), which st.text() leaves out by default.
any_char = st.characters(codec=None, categories=None) | st.sampled_from(["\ud800", "\udfff", "\x00", "\u2028", "\U0001f600"])
any_text = st.text(alphabet=any_char, max_size=60)
json_leaf = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | any_text
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=5) | st.dictionaries(any_text, c, max_size=5), max_leaves=25)
V1_KEYS = [
    "type",
    "seq",
    "sent_ns",
    "head",
    "position",
    "orientation",
    "tracked",
    "left",
    "right",
    "face",
    "gaze",
    "mood",
    "buttons",
    "x",
    "w",
]
LEGACY_KEYS = ["Head", "rotation", "position", "LeftHand", "RightHand", "Eye", "ActionName", "FacialExpression", "TargetObject", "x", "w"]


def _dumps(value: object) -> str:
    return json.dumps(value, allow_nan=True)  # NaN / Infinity literals too: clients send them


def _check_v1(message: str | bytes) -> None:
    verdict, _ = oracle_v1(message)  # raises on anything but a documented rejection or a sound sample
    assert verdict in REASONS or verdict in ("accepted", "event", "pong")


def _check_legacy(message: str | bytes) -> None:
    verdict, _ = oracle_legacy(message)
    assert verdict in REASONS or verdict in ("accepted", "event")


@FAST
@given(st.one_of(json_value.map(_dumps), any_text, st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
def test_decode_json_returns_or_rejects(text: str) -> None:
    try:
        decode_json(text)
    except RejectedMessage as exc:
        assert exc.reason in REASONS


@FAST
@given(st.one_of(json_value.map(_dumps), any_text, st.binary(max_size=300)))
def test_v1_parser_on_arbitrary_input(message: str | bytes) -> None:
    _check_v1(message)


@FAST
@given(st.one_of(json_value.map(_dumps), any_text, st.binary(max_size=300)))
def test_legacy_parser_on_arbitrary_input(message: str | bytes) -> None:
    _check_legacy(message)


@st.composite
def mutated(draw: st.DrawFn, base: dict, keys: list[str]) -> str:
    """A valid message with a few keys anywhere in it replaced, removed or added."""
    obj = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 4))):
        node = obj
        for _depth in range(draw(st.integers(0, 3))):
            children = [k for k, v in node.items() if isinstance(v, dict)] if isinstance(node, dict) else []
            if not children:
                break
            node = node[draw(st.sampled_from(children))]
        key = draw(st.sampled_from(list(node) + keys))
        action = draw(st.sampled_from(["set", "delete"]))
        if action == "delete":
            node.pop(key, None)
        else:
            node[key] = draw(json_value)
    return _dumps(obj)


@FAST
@given(st.integers(0, 2**40).flatmap(lambda seq: mutated(valid_v1_sample(seq), V1_KEYS)))
def test_v1_parser_on_mutated_samples(message: str) -> None:
    _check_v1(message)


@FAST
@given(mutated(valid_legacy_frame(), LEGACY_KEYS))
def test_legacy_parser_on_mutated_frames(message: str) -> None:
    _check_legacy(message)


@FAST
@given(st.integers(0, 2**32 - 1))
def test_the_campaigns_own_mutations(seed: int) -> None:
    rng = np.random.default_rng(seed)
    _check_v1(mutate(valid_v1_sample(1), rng))
    _check_legacy(mutate(valid_legacy_frame(), rng))


# ------------------------------------------------------------------ dataset readers


@pytest.fixture(scope="module")
def features(description: RobotDescription) -> dict:
    return build_features(description.joint_names)


def _journal_text(features: dict, rows: int) -> bytes:
    row = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in synthetic_row(features, 0).items()}
    lines = [
        json.dumps({"journal": "teleop-rt/1", "recording_id": "fz", "mood": "sad", "start_unix_ns": 1, "source": "operator", "fps": 10})
    ]
    lines += [json.dumps({"r": row})] * rows + [json.dumps({"end": {"rows": rows, "dropped": 0}})]
    return ("\n".join(lines) + "\n").encode()


@SLOW
@given(data=st.data())
def test_journal_reader_and_recovery_on_damaged_journals(
    tmp_path_factory: pytest.TempPathFactory, features: dict, data: st.DataObject
) -> None:
    raw = bytearray(_journal_text(features, 3))
    for _ in range(data.draw(st.integers(0, 6))):  # flips, cuts, insertions anywhere
        i = data.draw(st.integers(0, len(raw) - 1))
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        if op == "flip":
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "cut":
            del raw[i:]
            if not raw:
                break
        else:
            raw[i:i] = data.draw(st.binary(min_size=1, max_size=20) | st.sampled_from([b"\n", b'{"r": 1}\n', b'{"end": "x"}\n', b"[1]\n"]))
    root = tmp_path_factory.mktemp("journal")
    path = root / ".recording" / "fz.jsonl"
    path.parent.mkdir(parents=True)
    path.write_bytes(bytes(raw))
    try:
        read_journal(path)
    except JournalError:
        pass
    writer = LeRobotWriter(root, features)
    messages = recover(writer)  # a recovered episode or a discard, one message; never an exception
    assert len(messages) == 1 and validate(root) == [], messages
    shutil.rmtree(root)


@SLOW
@given(
    lines=st.lists(
        st.one_of(
            st.just(json.dumps(valid_legacy_frame())),
            mutated(valid_legacy_frame(), LEGACY_KEYS),
            any_text.map(lambda t: t.replace("\n", " ")),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_unity_reader_on_arbitrary_lines(tmp_path_factory: pytest.TempPathFactory, lines: list[str]) -> None:
    path = tmp_path_factory.mktemp("unity") / "rec.jsonl"
    path.write_bytes("\n".join(lines).encode("utf-8", "surrogatepass"))
    for skip in (False, True):
        try:
            frames = read_unity_frames(path, mood="calm", skip_bad=skip, skipped=[])
        except UnityImportError:
            continue
        assert all(np.all(np.isfinite(s.head.orientation)) for _, s, _ in frames)


@pytest.fixture(scope="module")
def good_dataset(tmp_path_factory: pytest.TempPathFactory, features: dict) -> Path:
    root = tmp_path_factory.mktemp("good") / "ds"
    w = LeRobotWriter(root, features)
    for ep in range(2):
        w.append_episode([synthetic_row(features, k) for k in range(4)], "happy", recording_id=f"r{ep}")
    return root


@SLOW
@given(data=st.data())
def test_validate_reports_any_damage_without_raising(
    tmp_path_factory: pytest.TempPathFactory, good_dataset: Path, data: st.DataObject
) -> None:
    root = tmp_path_factory.mktemp("bad") / "ds"
    shutil.copytree(good_dataset, root)
    files = sorted(p for p in root.rglob("*") if p.is_file() and ".recording" not in p.parts)
    victim = data.draw(st.sampled_from(files))
    raw = bytearray(victim.read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, max(0, len(raw) - 1)))
        if data.draw(st.booleans()) and raw:
            raw[i] = data.draw(st.integers(0, 255))
        else:
            del raw[i:]
    victim.write_bytes(bytes(raw))
    problems = validate(root)  # a list of sentences, never an exception
    assert isinstance(problems, list) and all(isinstance(p, str) for p in problems)
    if bytes(raw) != (good_dataset / victim.relative_to(root)).read_bytes() and victim.parts[-3] == "data":  # checksummed
        assert problems, f"{victim.relative_to(root)} damaged, validate says valid"
    shutil.rmtree(root.parent)


# ------------------------------------------------------------------ the oracle's own checks


def _sample(position: list[float], orientation: list[float], trigger: float = 0.0, face: float = 0.3) -> OperatorSample:
    pose = TrackedPose(np.array(position), np.array(orientation))
    return OperatorSample(1, "v1", 1, None, pose, ControllerInput(pose, trigger=trigger), None, {"DimplerL": face})


def test_the_oracle_names_what_a_parser_let_through() -> None:
    # A real check (kept under python -O), with the offending value in the message, not a bare assert.
    check_accepted(_sample([0.1, 1.6, 0.2], [0.0, 0.0, 0.0, 1.0]))
    for bad, words in [
        (_sample([float("nan"), 1.6, 0.2], [0.0, 0.0, 0.0, 1.0]), "position that is not finite"),
        (_sample([0.1, 1e6, 0.2], [0.0, 0.0, 0.0, 1.0]), "beyond 100 m"),
        (_sample([0.1, 1.6, 0.2], [0.0, 0.0, 0.0, 2.0]), "not a unit quaternion"),
        (_sample([0.1, 1.6, 0.2], [0.0, 0.0, 0.0, 1.0], trigger=1.5), "trigger/grip outside [0, 1]"),
        (_sample([0.1, 1.6, 0.2], [0.0, 0.0, 0.0, 1.0], face=float("inf")), "blend-shape that is not finite"),
    ]:
        with pytest.raises(OracleViolation, match=re.escape(words)):
            check_accepted(bad)


# ------------------------------------------------------------------ a short campaign through a real server


def test_a_short_campaign_through_a_real_server() -> None:
    report = run_campaign(1500, seed=15)
    assert report.handler_crashes == 0, report.lines()
    assert report.accepted == report.expected_accepted and report.rejected == report.expected_rejected, report.lines()
    assert report.expected_accepted > 100 and sum(report.rejected.values()) > 500  # both sides exercised
