"""The shared area of the link process: seqlock slots, the event ring, the sample's binary layout (teleop_rt/link_shm.py, link_wire.py)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.testing import REPO_ROOT
from teleop_rt.link_shm import MappedFile, Region, Ring, Slot, Word
from teleop_rt.link_wire import AreaView, Layout, config_from_json, config_to_json, decode_event, decode_sample, encode_event, encode_sample
from teleop_rt.operator import OperatorLinkConfig, parse_legacy, parse_v1
from teleop_rt.operator.events import OperatorEvent
from teleop_rt.operator.wire import decode_json
from tests.helpers import Q_ID, face, legacy_frame, v1_sample


@pytest.fixture()
def area() -> MappedFile:
    mapped = MappedFile.create(Layout.build().size)
    mapped.unlink()
    return mapped


def test_a_slot_gives_each_payload_once_and_refuses_what_does_not_fit(area: MappedFile) -> None:
    slot = Slot(area.buf, Region(0, 64))
    assert slot.read(0) is None  # never written
    seq = slot.write(b"first")
    assert slot.read(0) == (seq, b"first")
    assert slot.read(seq) is None  # nothing newer
    with pytest.raises(ValueError, match="over the slot"):
        slot.write(b"x" * 49)
    assert slot.read(0) == (seq, b"first")  # unchanged


def test_a_writer_that_died_mid_write_leaves_nothing_to_read_and_a_torn_payload_is_never_taken(area: MappedFile) -> None:
    slot = Slot(area.buf, Region(0, 64))
    seq = slot.write(b"good")
    seq_word = np.frombuffer(area.buf, dtype=np.uint64, count=1, offset=0)
    seq_word[0] = seq + 1  # odd: a writer stopped in the middle
    assert slot.read(0) is None and slot.busy == 1  # gave up at once, did not wait
    seq_word[0] = seq + 2  # even again, but the payload no longer matches its CRC
    area.buf[16:20] = b"evil"
    assert slot.read(0) is None
    assert slot.write(b"next") > seq + 2 and slot.read(seq)[1] == b"next"  # type: ignore[index]


_WRITER = """
import sys
from pathlib import Path
from teleop_rt.link_shm import MappedFile, Region, Slot, Word
area = MappedFile.attach(Path(sys.argv[1]), int(sys.argv[2]))
slot, stop = Slot(area.buf, Region(0, 4096)), Word(area.buf, Region(4096, 8))
i = 0
while not stop.get():
    i += 1
    slot.write(bytes([i % 251]) * (100 + i % 3000))
"""


def test_a_reader_beside_a_writing_process_only_ever_sees_whole_payloads() -> None:
    """The real arrangement: the writer is another process (on another core when there is one), the reader never waits."""
    size = 8192
    area = MappedFile.create(size)
    slot, stop = Slot(area.buf, Region(0, 4096)), Word(area.buf, Region(4096, 8))
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(area.path), str(size)], cwd=REPO_ROOT)
    seen, known = 0, 0
    try:
        while seen < 500:
            assert writer.poll() is None, "the writer died"
            got = slot.read(known)
            if got is None:
                time.sleep(0.0001)
                continue
            known, data = got
            assert len(set(data)) == 1 and len(data) >= 100  # one write's payload, whole
            seen += 1
    finally:
        stop.set(1)
        writer.wait(60)
        area.unlink()


def test_the_ring_keeps_order_and_counts_what_its_reader_missed(area: MappedFile) -> None:
    ring = Ring(area.buf, Region(0, 8 + 64 * 4), 64)
    assert ring.records == 4 and ring.take() == []
    for i in range(3):
        ring.append(f"e{i}".encode())
    assert ring.take() == [b"e0", b"e1", b"e2"]
    for i in range(3, 10):
        ring.append(f"e{i}".encode())
    assert ring.take() == [b"e6", b"e7", b"e8", b"e9"] and ring.lost == 3
    with pytest.raises(ValueError):
        ring.append(b"x" * 64)


def _rich_v1() -> dict:
    controller = {"position": {"x": 0.2, "y": 1.2, "z": 0.3}, "orientation": dict(Q_ID), "tracked": True, "trigger": 0.25, "grip": 0.75}
    return v1_sample(
        7,
        sent_ns=1_718_000_000_000_000_007,
        right=controller,
        left={**controller, "tracked": False},
        buttons={"recentre": True},
        mood="fear",
        face=face(0.3),
        gaze={"orientation": dict(Q_ID)},
    )


@pytest.mark.parametrize(
    "sample",
    [
        parse_v1(decode_json(json.dumps(_rich_v1())), 123),
        parse_v1(decode_json(json.dumps(v1_sample(1))), 5),
        parse_legacy(json.dumps(legacy_frame("happy", 0.9)), 42, 3),
    ],
    ids=["v1-everything", "v1-head-only", "legacy"],
)
def test_the_sample_layout_gives_back_the_parsed_sample(sample) -> None:
    record = decode_sample(encode_sample(sample, 9, 11_000_000))
    assert (record.index, record.gap_ns) == (9, 11_000_000)
    back = record.sample
    for name in ("receive_ns", "protocol", "seq", "sent_ns", "face", "mood", "recentre"):
        assert getattr(back, name) == getattr(sample, name), name
    for name in ("head", "target_object"):
        a, b = getattr(sample, name), getattr(back, name)
        assert (a is None) == (b is None)
        if a is not None:
            assert np.array_equal(a.position, b.position) and np.array_equal(a.orientation, b.orientation) and a.tracked == b.tracked
            assert not b.position.flags.writeable
    for side in ("left", "right"):
        a, b = getattr(sample, side), getattr(back, side)
        assert (a is None) == (b is None)
        if a is not None:
            assert (a.trigger, a.grip, a.pose.tracked) == (b.trigger, b.grip, b.pose.tracked)
            assert np.array_equal(a.pose.position, b.pose.position)
    assert (sample.gaze is None) == (back.gaze is None)
    assert decode_sample(encode_sample(sample, 1, None)).gap_ns is None
    with pytest.raises(ValueError):
        decode_sample(b"\0" * 10)


def test_events_and_the_configuration_cross_over_and_bad_ones_are_refused() -> None:
    event = OperatorEvent("episode_start", 5, "legacy", 3, "sad", "x" * 2000)
    raw = encode_event(event, 500)
    assert len(raw) <= 500
    back = decode_event(raw)
    assert (back.kind, back.receive_ns, back.protocol, back.connection, back.mood) == ("episode_start", 5, "legacy", 3, "sad")
    for bad in (b'{"kind": "explode", "p": "v1"}', b"[]", b'{"kind": "connected", "p": "v1", "t": "soon", "c": 1}'):
        with pytest.raises(ValueError):
            decode_event(bad)
    config = OperatorLinkConfig(port=0, token="secret-token-123", allow_legacy=True, allowed_origins=("https://a",))
    assert config_from_json(config_to_json(config)) == config
    with pytest.raises(ValueError):
        config_from_json('{"port": 70000}')
    with pytest.raises(ValueError):
        config_from_json('{"shell": "rm -rf"}')


def test_both_ends_see_the_same_regions(area: MappedFile) -> None:
    other = MappedFile.attach(area.path, Layout.build().size) if area.path.exists() else None
    assert other is None  # the creator removed the name: a second mapping by name is impossible once the child has it
    a = AreaView(area.buf)
    a.heartbeat.set(77)
    assert AreaView(area.buf).heartbeat.get() == 77
