"""RecordingWriter and the reader: round trip, ordering, filters, rotation, flushing."""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from egcvmap_stream.clock import SystemClock
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import (
    PeriodicFlusher,
    RecordingError,
    RecordingWriter,
    expand_paths,
    kind_of_topic,
    part_path,
    read_messages,
    read_metadata,
    summarize,
    topic_matches,
)
from egcvmap_stream.recording.channels import METRICS_SCHEMA_NAME, sender_time_ns
from egcvmap_stream.recording.recovery import scan_file

TILE = "1202102332221212210"
REGION = TILE[:12]
TRIPS = f"egcvmap/v1/trips/{REGION}/{TILE}"
UPDATE = f"egcvmap/v1/tiles/{REGION}/{TILE}/update"
DIFF = f"egcvmap/v1/tiles/{REGION}/{TILE}/diff"
ERRORS = f"egcvmap/v1/errors/{REGION}/{TILE}"
METRICS = "egcvmap/v1/workers/w-1/metrics"
LIVELINESS = "egcvmap/v1/workers/w-1"
S = 1_000_000_000


def payload(i: int, size: int = 64) -> bytes:
    """A msgpack map with incompressible padding, so file sizes grow with messages."""
    return msgpack.packb({"i": i, "pad": random.Random(i).randbytes(size)})


def test_kind_of_topic() -> None:
    assert kind_of_topic(TRIPS) == MessageKind.TRIP_BATCH
    assert kind_of_topic(f"egcvmap/v1/ingest/{REGION}/{TILE}") == MessageKind.TRIP_BATCH
    assert kind_of_topic(UPDATE) == MessageKind.TILE_UPDATE
    assert kind_of_topic(f"egcvmap/v1/tiles/{REGION}/{TILE}/state") == MessageKind.TILE_UPDATE
    assert kind_of_topic(DIFF) == MessageKind.TILE_DIFF
    assert kind_of_topic(ERRORS) == MessageKind.ERROR_REPORT
    assert kind_of_topic(METRICS) == "metrics"
    for other in (LIVELINESS, "egcvmap/v2/trips/a/b", "other/topic", f"egcvmap/v1/tiles/{REGION}/{TILE}/x"):
        assert kind_of_topic(other) == "raw"


def test_topic_matches_key_expression_wildcards() -> None:
    assert topic_matches("egcvmap/v1/**", TRIPS)
    assert topic_matches("egcvmap/**/update", UPDATE)
    assert topic_matches("egcvmap/v1/tiles/*/*/update", UPDATE)
    assert not topic_matches("egcvmap/v1/tiles/*/*/update", DIFF)
    assert topic_matches("egcvmap/v1/workers/w-$*/metrics", METRICS)
    assert topic_matches("egcvmap/v1/trips/**", "egcvmap/v1/trips")
    assert not topic_matches("egcvmap/v1/*", TRIPS)
    assert topic_matches(TRIPS, TRIPS)
    assert not topic_matches("a/**", "a/@x/b")
    assert topic_matches("a/@x/*", "a/@x/b")


def test_sender_time_from_payload() -> None:
    assert sender_time_ns(msgpack.packb({"sent_at_ns": 5, "created_at_ns": 7})) == 5
    assert sender_time_ns(msgpack.packb({"created_at_ns": 7})) == 7
    assert sender_time_ns(msgpack.packb({"created_at_ns": -1})) is None
    assert sender_time_ns(msgpack.packb([1, 2])) is None
    assert sender_time_ns(b"\xc1not msgpack") is None


def test_round_trip_keeps_bytes_times_sequences_channels_schemas_metadata(tmp_path: Path) -> None:
    from egcvmap_stream import codec

    path = tmp_path / "rec.mcap"
    written = [
        (TRIPS, payload(0), 10 * S, 9 * S),
        (TRIPS, b"\xc1 not msgpack at all", 11 * S, 11 * S),
        (UPDATE, payload(2), 12 * S, 12 * S - 5),
        (DIFF, payload(3), 13 * S, 13 * S - 5),
        (ERRORS, payload(4), 14 * S, 14 * S),
        (METRICS, msgpack.packb({"received": 3}), 15 * S, 15 * S),
        (LIVELINESS, b"", 16 * S, 16 * S),
        (TRIPS, payload(7), 17 * S, 16 * S),
    ]
    meta = {"egcvmap.worker": {"fuser": "classical", "window": "10"}}
    with RecordingWriter(path, metadata=meta) as writer:
        writer.add_metadata("egcvmap.software", {"version": "0.1.0"})
        for topic, data, log_ns, pub_ns in written:
            writer.write(topic, data, log_ns, pub_ns)

    got = list(read_messages([path]))
    assert [(m.topic, m.payload, m.log_time_ns, m.publish_time_ns) for m in got] == written
    assert [m.sequence for m in got if m.topic == TRIPS] == [1, 2, 3]
    assert all(m.sequence == 1 for m in got if m.topic != TRIPS)
    assert [m.kind for m in got] == [
        MessageKind.TRIP_BATCH, MessageKind.TRIP_BATCH, MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF,
        MessageKind.ERROR_REPORT, "metrics", "raw", MessageKind.TRIP_BATCH
    ]
    assert {m.file for m in got} == {path}
    assert read_metadata([path]) == {**meta, "egcvmap.software": {"version": "0.1.0"}}

    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(written)
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)
    channels = {c.topic: c for c in summary.channels.values()}
    assert len(channels) == 6
    for kind, topic in [(MessageKind.TRIP_BATCH, TRIPS), (MessageKind.TILE_UPDATE, UPDATE),
                        (MessageKind.TILE_DIFF, DIFF), (MessageKind.ERROR_REPORT, ERRORS)]:
        channel = channels[topic]
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "msgpack"
        assert channel.metadata["kind"] == kind
        assert schema.encoding == "jsonschema"
        assert schema.name == f"egcvmap.{kind}/1"
        assert schema.data == codec.schema_document(kind)
    assert summary.schemas[channels[METRICS].schema_id].name == METRICS_SCHEMA_NAME
    assert json.loads(summary.schemas[channels[METRICS].schema_id].data)["type"] == "object"
    assert channels[LIVELINESS].schema_id == 0
    assert {m.schema_name for m in got if m.topic == UPDATE} == {"egcvmap.tile_update/1"}


def test_explicit_kind_makes_its_own_channel(tmp_path: Path) -> None:
    key = f"egcvmap/v1/ingest/{REGION}/{TILE}"
    with RecordingWriter(tmp_path / "k.mcap") as writer:
        writer.write(key, payload(0), 1, 1)
        writer.write(key, payload(1), 2, 2, kind=MessageKind.INGEST_REPLY)
        writer.write(key, payload(2), 3, 3, kind=MessageKind.INGEST_REPLY)
        with pytest.raises(ValueError, match="unknown message kind"):
            writer.write(key, payload(3), 4, 4, kind="nonsense")
    got = list(read_messages([tmp_path / "k.mcap"]))
    expected = [(MessageKind.TRIP_BATCH, 1), (MessageKind.INGEST_REPLY, 1), (MessageKind.INGEST_REPLY, 2)]
    assert [(m.kind, m.sequence) for m in got] == expected


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "x.mcap", compression="bz2")
    with RecordingWriter(tmp_path / "x.mcap") as writer:
        with pytest.raises(ValueError):
            writer.write(TRIPS, b"", -1, 0)
        with pytest.raises(ValueError):
            writer.add_metadata("m", {"k": 1})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="closed"):
        writer.write(TRIPS, b"", 1, 1)


def _write(path: Path, items: list[tuple[str, int, bytes]]) -> None:
    with RecordingWriter(path, chunk_size=256) as writer:
        for topic, log_ns, data in items:
            writer.write(topic, data, log_ns, log_ns)


def test_many_files_merge_in_log_time_order_ties_by_file_then_write_order(tmp_path: Path) -> None:
    a = [(TRIPS, 5, b"a5"), (TRIPS, 1, b"a1"), (UPDATE, 3, b"a3x"), (TRIPS, 3, b"a3y"), (TRIPS, 9, b"a9")]
    b = [(TRIPS, 2, b"b2"), (DIFF, 3, b"b3"), (TRIPS, 4, b"b4"), (TRIPS, 9, b"b9")]
    _write(tmp_path / "a.mcap", a)
    _write(tmp_path / "b.mcap", b)
    got = [m.payload for m in read_messages([tmp_path / "a.mcap", tmp_path / "b.mcap"])]
    assert got == [b"a1", b"b2", b"a3x", b"a3y", b"b3", b"b4", b"a5", b"a9", b"b9"]
    reversed_order = [m.payload for m in read_messages([tmp_path / "b.mcap", tmp_path / "a.mcap"])]
    assert reversed_order == [b"a1", b"b2", b"b3", b"a3x", b"a3y", b"b4", b"a5", b"b9", b"a9"]
    # a directory stands for its files, sorted
    assert [m.payload for m in read_messages([tmp_path])] == got


def test_topic_and_time_filters(tmp_path: Path) -> None:
    topics = [TRIPS, UPDATE, DIFF, TRIPS, ERRORS, UPDATE, METRICS]
    items = [(t, i * S, payload(i)) for i, t in enumerate(topics)]
    _write(tmp_path / "f.mcap", items)
    paths = [tmp_path / "f.mcap"]

    def times(**kwargs: object) -> list[int]:
        return [m.log_time_ns // S for m in read_messages(paths, **kwargs)]  # type: ignore[arg-type]

    assert times() == list(range(7))
    assert times(topics=["egcvmap/v1/trips/**"]) == [0, 3]
    assert times(topics=["egcvmap/v1/tiles/*/*/update", ERRORS]) == [1, 4, 5]
    assert times(topics=["egcvmap/v1/tiles/**"], start_ns=2 * S, end_ns=5 * S) == [2]
    assert times(start_ns=3 * S) == [3, 4, 5, 6]
    assert times(end_ns=3 * S) == [0, 1, 2]
    assert times(topics=["nothing/**"]) == []
    assert times(kinds=["tile_update", "metrics"]) == [1, 5, 6]
    assert times(kinds=MessageKind.TILE_DIFF, topics=["egcvmap/**"]) == [2]


def test_rotation_by_size_gives_complete_files_with_the_same_metadata(tmp_path: Path) -> None:
    base = tmp_path / "rot.mcap"
    meta = {"egcvmap.worker": {"fuser": "classical"}}
    with RecordingWriter(base, metadata=meta, chunk_size=2_000, rotate_bytes=20_000) as writer:
        for i in range(300):
            writer.write(TRIPS if i % 3 else UPDATE, payload(i, 400), i * 1_000_000, i * 1_000_000)
        paths = writer.paths
    assert len(paths) >= 3
    assert paths == [part_path(base, i + 1) for i in range(len(paths))]
    assert paths[0].name == "rot-0001.mcap" and not base.exists()
    for path in paths:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            assert reader.get_summary() is not None
            records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            assert records.pop("egcvmap.counts")["part"] == str(paths.index(path) + 1)
            assert records == meta
    assert expand_paths([base]) == paths
    got = list(read_messages([base]))
    assert [msgpack.unpackb(m.payload)["i"] for m in got] == list(range(300))
    assert [m.sequence for m in got if m.topic == TRIPS] == list(range(1, 201))
    assert len({m.file for m in got}) == len(paths)
    assert summarize([base]).messages == 300


def test_rotation_by_duration(tmp_path: Path) -> None:
    base = tmp_path / "dur.mcap"
    with RecordingWriter(base, rotate_ns=10 * S) as writer:
        for i in range(35):
            writer.write(TRIPS, payload(i), i * S, i * S)
    assert len(writer.paths) == 4
    per_file = [summarize([p]).messages for p in writer.paths]
    assert per_file == [10, 10, 10, 5]


def test_flushes_once_the_oldest_pending_message_is_an_interval_old(tmp_path: Path) -> None:
    path = tmp_path / "flush.mcap"
    writer = RecordingWriter(path, flush_interval_ns=S)
    try:
        for i in range(10):
            writer.write(TRIPS, payload(i), i * S // 10, 0)
        assert len(scan_file(path).messages) == 0  # still in the open chunk
        writer.write(TRIPS, payload(10), S, 0)
        assert len(scan_file(path).messages) == 11
        writer.write(TRIPS, payload(11), S + 1, 0)
        writer.poll(S + 1 + S // 2)
        assert len(scan_file(path).messages) == 11
        writer.poll(2 * S + 1)
        assert len(scan_file(path).messages) == 12
        assert writer.stats.flushes == 2
    finally:
        writer.close()


def test_unfinished_file_is_recovered_or_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "open.mcap"
    writer = RecordingWriter(path)
    try:
        for i in range(5):
            writer.write(TRIPS, payload(i), i, i)
        writer.flush()
        writer.write(TRIPS, payload(5), 5, 5)  # not flushed: lost if the writer died now
        with pytest.raises(RecordingError):
            list(read_messages([path], recover=False))
        with caplog.at_level(logging.WARNING):
            got = list(read_messages([path]))
        assert [m.log_time_ns for m in got] == [0, 1, 2, 3, 4]
        assert "recovered 5 messages" in caplog.text
        assert summarize([path]).files[0].finished is False
    finally:
        writer.close()
    assert summarize([path]).messages == 6


def test_missing_recording_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such recording"):
        list(read_messages([tmp_path / "absent.mcap"]))


def test_concurrent_writers_share_one_file_safely(tmp_path: Path) -> None:
    path = tmp_path / "threads.mcap"
    topics = [TRIPS, UPDATE, METRICS]
    with RecordingWriter(path, chunk_size=1_000) as writer:

        def run(t: int) -> None:
            for i in range(300):
                writer.write(topics[i % 3], payload(t * 1000 + i), t * 1000 + i, 0)

        threads = [threading.Thread(target=run, args=(t,)) for t in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    got = list(read_messages([path]))
    assert sorted(msgpack.unpackb(m.payload)["i"] for m in got) == sorted(
        t * 1000 + i for t in range(4) for i in range(300)
    )
    for topic in topics:
        assert sorted(m.sequence for m in got if m.topic == topic) == list(range(1, 401))


def test_periodic_flusher_flushes_an_idle_writer(tmp_path: Path) -> None:
    path = tmp_path / "idle.mcap"
    writer = RecordingWriter(path, flush_interval_ns=50_000_000)
    with writer, PeriodicFlusher(writer, SystemClock(), period_s=0.01):
        now = time.time_ns()
        writer.write(TRIPS, payload(0), now, now)
        _wait_for_messages(path, 1)


def _wait_for_messages(path: Path, n: int) -> None:
    deadline = time.monotonic() + 30
    while len(scan_file(path).messages) < n:
        assert time.monotonic() < deadline, "never flushed"
        time.sleep(0.01)


def test_wire_recorder_port_with_its_own_flusher(tmp_path: Path) -> None:
    path = tmp_path / "port.mcap"
    with RecordingWriter(path, flush_interval_ns=50_000_000, flush_clock=SystemClock()) as writer:
        now = time.time_ns()
        writer.record(TRIPS, MessageKind.TRIP_BATCH, msgpack.packb({"sent_at_ns": 42}), now, None)
        writer.record(UPDATE, MessageKind.TILE_UPDATE, msgpack.packb({"created_at_ns": 43}), now + 1, now)
        writer.record(TRIPS, MessageKind.TRIP_BATCH, b"\xc1", now + 2, None)
        _wait_for_messages(path, 3)
    got = list(read_messages([path], recover=False))
    assert [(m.kind, m.publish_time_ns) for m in got] == [
        (MessageKind.TRIP_BATCH, 42), (MessageKind.TILE_UPDATE, now), (MessageKind.TRIP_BATCH, now + 2)
    ]
    assert [m.sequence for m in got] == [1, 1, 2]
