"""A recording is ``identical`` only when whole: cut, gutted, empty, damaged files are told apart.

Real MCAP files: a worker loop's recording (``record_virtual_run``) and files written with
``RecordingWriter``, then cut, rewritten without some messages (metadata kept, as a tool
that filters messages does), or with bytes flipped inside a chunk.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.records import Message
from mcap.writer import CompressionType, Writer
from test_replay import CONFIG, _inputs

from egcvmap_stream.cli import main
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import RecordingWriter, read_messages
from egcvmap_stream.recording.completeness import COMPLETE, CORRUPT, INCOMPLETE, assess
from egcvmap_stream.recording.counts import COUNTS
from egcvmap_stream.recording.recovery import scan_file
from egcvmap_stream.replay.runner import NotReplayable, check_recording
from egcvmap_stream.worker.virtual import record_virtual_run

STATE = "egcvmap/v1/tiles/120203233230/1202032332303131012/state"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("complete") / "virtual.mcap"
    record_virtual_run(path, _inputs(), updater_config=CONFIG, fuser=ClassicalFuser(), fuser_name="classical")
    return path


def rewritten(source: Path, target: Path, keep: Callable[[str, Message, int], int],
              drop_counts: bool = False) -> Path:
    """``source`` written again, each message ``keep(kind, message, index)`` times (0: dropped)."""
    scanned = scan_file(source)
    with target.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="a message filter")
        for record in scanned.metadata:
            if not (drop_counts and record.name == COUNTS):
                writer.add_metadata(record.name, dict(record.metadata))
        schemas = {i: writer.register_schema(s.name, s.encoding, bytes(s.data))
                   for i, s in scanned.schemas.items()}
        channels = {i: writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0),
                                               dict(c.metadata)) for i, c in scanned.channels.items()}
        for index, message in enumerate(scanned.messages):
            kind = scanned.channels[message.channel_id].metadata["kind"]
            for _ in range(int(keep(kind, message, index))):
                writer.add_message(channels[message.channel_id], message.log_time, bytes(message.data),
                                   message.publish_time, message.sequence)
        writer.finish()
    return target


def check(path: Path, *extra: str) -> int:
    return main(["replay", "--check", str(path), "--no-progress", *extra])


def test_a_closed_recording_is_complete_and_identical(recording: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    completeness = assess([recording])
    assert completeness.status == COMPLETE and completeness.problems == ()
    assert completeness.messages == sum(1 for _ in read_messages([recording]))
    assert check(recording) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "identical"


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.9])
def test_a_cut_recording_is_incomplete(recording: Path, tmp_path: Path, fraction: float,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[:int(len(data) * fraction)])
    assert check(cut) == 3
    out = capsys.readouterr().out
    assert "incomplete: " in out and "cut (no footer)" in out and "identical" not in out


def test_the_last_updates_and_diffs_removed_is_incomplete(recording: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    scanned = scan_file(recording)
    outputs = [i for i, m in enumerate(scanned.messages)
               if scanned.channels[m.channel_id].metadata["kind"]
               in (MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF)]
    last_two = set(outputs[-2:])
    gutted = rewritten(recording, tmp_path / "gutted.mcap", lambda kind, m, i: i not in last_two)
    completeness = assess([gutted])
    assert completeness.status == INCOMPLETE
    assert any("tile_update on" in p and "of" in p for p in completeness.problems)
    assert any("tile_diff on" in p for p in completeness.problems)
    assert check(gutted) == 3
    assert "incomplete: " in capsys.readouterr().out


def test_a_dropped_message_mid_file_is_incomplete(tmp_path: Path) -> None:
    path = tmp_path / "replies.mcap"
    with RecordingWriter(path, fsync=False) as writer:
        for i in range(5):
            writer.write(STATE, f"reply {i}".encode(), 1_000 + i, 1_000 + i, kind=MessageKind.TILE_UPDATE)
    assert assess([path]).status == COMPLETE
    dropped = rewritten(path, tmp_path / "dropped.mcap", lambda kind, m, i: m.sequence != 3)
    completeness = assess([dropped])
    assert completeness.status == INCOMPLETE
    assert completeness.problems == (
        f"{dropped}: tile_update on {STATE}: 4 of 5 messages (missing sequence 3)",)


def test_an_empty_recording_is_incomplete(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    RecordingWriter(empty, fsync=False).close()
    assert assess([empty]).problems == ("the recording holds no messages",)
    zero = tmp_path / "zero.mcap"
    zero.write_bytes(b"")
    assert assess([zero]).status == INCOMPLETE
    assert check(zero) == 3  # nothing to replay is no pass
    assert capsys.readouterr().out.startswith("incomplete: ")


def test_flipped_bytes_inside_a_chunk_are_corrupt_without_a_crash(recording: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    data = bytearray(recording.read_bytes())
    middle = len(data) // 3
    for offset in range(middle, middle + 16):
        data[offset] ^= 0x5A
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(NotReplayable, match="damaged record"):
        check_recording([damaged])
    assert check(damaged) == 4
    captured = capsys.readouterr()
    assert captured.out.startswith("corrupt: ") and "Traceback" not in captured.err
    assert check(damaged, "--json") == 4
    assert json.loads(capsys.readouterr().out)["status"] == "corrupt"


def test_rotated_parts_must_all_be_there(tmp_path: Path) -> None:
    base = tmp_path / "rotated.mcap"
    with RecordingWriter(base, rotate_ns=10, fsync=False) as writer:
        for i in range(9):
            writer.write(STATE, b"x", 100 * i, 100 * i, kind=MessageKind.TILE_UPDATE)
    parts = writer.paths
    assert len(parts) >= 3 and assess(parts).status == COMPLETE
    middle = assess([parts[0], *parts[2:]])
    assert middle.status == INCOMPLETE and any("part(s) 2 of" in p for p in middle.problems)
    last = assess(parts[:-1])
    assert last.status == INCOMPLETE and any("last part is missing" in p for p in last.problems)


def test_an_uncounted_recording_is_incomplete_unless_allowed(recording: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    older = rewritten(recording, tmp_path / "older.mcap", lambda kind, m, i: True, drop_counts=True)
    assert check(older) == 3
    assert "no counts record" in capsys.readouterr().out
    assert check(older, "--allow-uncounted") == 0
    assert "identical (files without counts" in capsys.readouterr().out
    assert assess([older], allow_uncounted=True).uncounted == (older,)


def test_extra_messages_against_the_counts_are_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "one.mcap"
    with RecordingWriter(path, fsync=False) as writer:
        writer.write(STATE, b"x", 1, 1, kind=MessageKind.TILE_UPDATE)
    doubled = rewritten(path, tmp_path / "doubled.mcap", lambda kind, m, i: 2)
    completeness = assess([doubled])
    assert completeness.status == CORRUPT
    assert completeness.problems == (f"{doubled}: tile_update on {STATE}: 2 messages, its counts say 1",)


def test_recover_prints_a_readable_report(recording: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "recovered.mcap"
    assert main(["replay", "--recover", str(cut), "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("recovered ") and f"from {cut} into {out}" in line and "RecoveryReport" not in line
    assert check(out) == 3  # a recovered recording is a cut one: no counts record
    nothing = tmp_path / "nothing.mcap"
    nothing.write_bytes(data[:40])
    assert main(["replay", "--recover", str(nothing), "--out", str(tmp_path / "n.mcap")]) == 3
    assert "nothing recovered" in capsys.readouterr().err


def test_a_report_on_a_damaged_chunk_is_a_one_line_error(recording: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    data = bytearray(recording.read_bytes())
    middle = len(data) // 3
    for offset in range(middle, middle + 16):
        data[offset] ^= 0x5A
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    assert main(["replay", "--report", str(damaged)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"egcvmap replay: {damaged}: damaged recording") and "Traceback" not in err
