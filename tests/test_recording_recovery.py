"""Crash safety: truncated files at random offsets, and a writer killed with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from egcvmap_stream.recording import RecordingWriter, read_messages, read_metadata, recover_file
from egcvmap_stream.recording.recovery import scan_file

TILE = "1202102332221212210"
TOPICS = (
    f"egcvmap/v1/trips/{TILE[:12]}/{TILE}",
    f"egcvmap/v1/tiles/{TILE[:12]}/{TILE}/update",
    "egcvmap/v1/workers/w-1/metrics",
    "egcvmap/v1/workers/w-1",
)
MS = 1_000_000


def _payload(rng: np.random.Generator, i: int) -> bytes:
    size = int(rng.integers(20, 600))
    return msgpack.packb({"i": i, "pad": rng.bytes(size)})


@pytest.fixture(scope="module")
def many_chunks(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[bytes], list[tuple[int, int]]]:
    """A finished recording of 600 messages in many chunks, its payloads, and its chunks.

    Chunks: ``(end offset, messages in all chunks up to and including it)``. Log times are
    strictly increasing, so a chunk's messages are those inside its time range.
    """
    path = tmp_path_factory.mktemp("chunks") / "many.mcap"
    rng = np.random.default_rng(20240611)
    payloads = [_payload(rng, i) for i in range(600)]
    writer = RecordingWriter(path, metadata={"m": {"k": "v"}}, chunk_size=4_000, flush_interval_ns=40 * MS)
    with writer:
        for i, data in enumerate(payloads):
            writer.write(TOPICS[i % len(TOPICS)], data, (1 + i) * 7 * MS, i * 7 * MS)
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 40
    cumulative, ends = 0, []
    for chunk in chunks:
        times = [(1 + i) * 7 * MS for i in range(len(payloads))]
        cumulative += sum(1 for t in times if chunk.message_start_time <= t <= chunk.message_end_time)
        ends.append((chunk.chunk_start_offset + chunk.chunk_length, cumulative))
    assert cumulative == len(payloads)
    return path, payloads, ends


def _expected(ends: list[tuple[int, int]], cut: int) -> int:
    return max((count for end, count in ends if end <= cut), default=0)


def test_truncated_at_random_offsets_recovers_every_complete_chunk(
    many_chunks: tuple[Path, list[bytes], list[tuple[int, int]]], tmp_path: Path
) -> None:
    path, payloads, ends = many_chunks
    data = path.read_bytes()
    rng = np.random.default_rng(7)
    cuts = sorted({int(c) for c in rng.integers(0, len(data) + 1, size=40)})
    # and the edges: nothing, the magic, exactly at chunk ends, one byte short of them
    cuts += [0, 5, 8, 9, len(data) - 1, len(data)]
    cuts += [end for end, _ in ends[::7]] + [end - 1 for end, _ in ends[::7]]
    assert len(cuts) >= 30
    for cut in cuts:
        cut_path = tmp_path / f"cut-{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        expected = len(payloads) if cut == len(data) else _expected(ends, cut)
        scanned = scan_file(cut_path)
        assert [bytes(m.data) for m in scanned.messages] == payloads[:expected], cut
        got = [m.payload for m in read_messages([cut_path])]
        assert got == payloads[:expected], cut
        fixed = tmp_path / f"fixed-{cut}.mcap"
        report = recover_file(cut_path, fixed)
        assert report.messages == expected
        with open(fixed, "rb") as stream:
            assert make_reader(stream).get_summary() is not None  # a finished file
        assert [m.payload for m in read_messages([fixed], recover=False)] == payloads[:expected]
        if expected:
            assert read_metadata([cut_path]) == {"m": {"k": "v"}}
        cut_path.unlink()
        fixed.unlink()


def test_recovered_file_keeps_channels_times_and_sequences(
    many_chunks: tuple[Path, list[bytes], list[tuple[int, int]]], tmp_path: Path
) -> None:
    path, _, ends = many_chunks
    cut = ends[len(ends) // 2][0] + 3
    truncated = tmp_path / "half.mcap"
    truncated.write_bytes(path.read_bytes()[:cut])
    report = recover_file(truncated, tmp_path / "half-fixed.mcap")
    assert not report.source_finished and report.error is not None
    original = list(read_messages([path]))[: report.messages]
    fixed = list(read_messages([tmp_path / "half-fixed.mcap"], recover=False))
    strip = [(m.topic, m.kind, m.schema_name, m.payload, m.log_time_ns, m.publish_time_ns, m.sequence)
             for m in original]
    assert strip == [(m.topic, m.kind, m.schema_name, m.payload, m.log_time_ns, m.publish_time_ns, m.sequence)
                     for m in fixed]


_CHILD = textwrap.dedent(
    """
    import os, sys, time
    import msgpack
    from egcvmap_stream.recording import RecordingWriter

    path, log_path = sys.argv[1], sys.argv[2]
    log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    writer = RecordingWriter(path, flush_interval_ns=200_000_000)
    flushes = 0
    i = 0
    while True:
        now = time.time_ns()
        data = msgpack.packb({"i": i, "pad": os.urandom(300)})
        writer.write("egcvmap/v1/workers/w-1/metrics", data, now, now)
        if writer.stats.flushes != flushes:
            flushes = writer.stats.flushes
            os.write(log, f"{i}\\n".encode())  # every message up to i is in the file
        i += 1
        time.sleep(0.001)
    """
)


@pytest.mark.integration
def test_sigkill_mid_recording_loses_at_most_the_unflushed_tail(tmp_path: Path) -> None:
    path, log_path = tmp_path / "killed.mcap", tmp_path / "flushed.log"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), str(log_path)])
    try:
        deadline = time.monotonic() + 60
        flushed: list[int] = []
        while time.monotonic() < deadline:
            if log_path.exists():
                flushed = [int(line) for line in log_path.read_text().split()]
            if len(flushed) >= 4 and flushed[-1] >= 150:
                break
            assert child.poll() is None, "writer process died on its own"
            time.sleep(0.05)
        else:
            pytest.fail("the writer never flushed enough")
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    flushed = [int(line) for line in log_path.read_text().split()]
    got = [msgpack.unpackb(m.payload)["i"] for m in read_messages([path])]
    assert got == list(range(len(got)))  # a gapless prefix
    assert len(got) >= flushed[-1] + 1  # everything flushed before the kill survived
    assert os.path.getsize(path) > 0
