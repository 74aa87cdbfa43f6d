"""Is a recording whole? Every file read record by record and held against its counts.

``assess(paths)`` reads each file from the start with CRC checks (``recovery.scan_file``)
and says:

* ``corrupt``: a record cannot be read although the file ends with MCAP's closing magic
  (a damaged chunk, not a cut), or a file holds messages its counts record does not list;
* ``incomplete``: a file was cut (no footer), has no counts record (not closed, or
  written before recordings were counted: ``allow_uncounted`` accepts those), holds fewer
  messages on a channel than its counts say, misses a sequence number, lacks a rotated
  part, or the whole recording holds no message at all;
* ``complete`` otherwise.

A file that does not start like an MCAP file is a ``RecordingError``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel

from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.recording.channels import kind_of_topic
from egcvmap_stream.recording.counts import COUNTS, FileCounts, decode_counts
from egcvmap_stream.recording.reader import PathLike, RecordingError, expand_paths
from egcvmap_stream.recording.recovery import scan_file

COMPLETE, INCOMPLETE, CORRUPT = "complete", "incomplete", "corrupt"
_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True, slots=True)
class Completeness:
    """``status`` (``complete``, ``incomplete``, ``corrupt``), why, and how many messages were read."""

    status: str
    problems: tuple[str, ...]
    messages: int
    uncounted: tuple[Path, ...]

    @property
    def complete(self) -> bool:
        return self.status == COMPLETE


def assess(paths: Iterable[PathLike], allow_uncounted: bool = False) -> Completeness:
    corrupt: list[str] = []
    incomplete: list[str] = []
    uncounted: list[Path] = []
    parts: dict[str, list[FileCounts]] = defaultdict(list)
    total = 0
    for path in expand_paths(paths):
        size = path.stat().st_size
        with open(path, "rb") as stream:
            head = stream.read(len(_MAGIC))
            stream.seek(max(0, size - len(_MAGIC)))
            tail = stream.read(len(_MAGIC)) if size >= 2 * len(_MAGIC) else b""
        if len(head) < len(_MAGIC) and _MAGIC.startswith(head):
            incomplete.append(f"{path}: cut ({size} bytes)")
            continue
        if head != _MAGIC:
            raise RecordingError(f"{path}: not an MCAP file")
        scanned = scan_file(path)
        total += len(scanned.messages)
        if scanned.error is not None and tail == _MAGIC:
            corrupt.append(f"{path}: damaged record ({scanned.error})")
            continue
        if not scanned.finished:
            incomplete.append(f"{path}: cut (no footer)"
                              + (f": reading stopped at {scanned.error}" if scanned.error else ""))
            continue
        records = [m for m in scanned.metadata if m.name == COUNTS]
        if not records:
            uncounted.append(path)
            if not allow_uncounted:
                incomplete.append(f"{path}: no counts record (recorded by an older version or another "
                                  "tool; --allow-uncounted checks it anyway)")
            continue
        try:
            counts = decode_counts(records[-1].metadata)
        except InvalidMessage as exc:
            corrupt.append(f"{path}: {exc}")
            continue
        parts[counts.recording].append(counts)
        observed: dict[tuple[str, str], list[int]] = defaultdict(list)
        for message in scanned.messages:
            channel = scanned.channels.get(message.channel_id)
            if channel is None:
                corrupt.append(f"{path}: a message on channel {message.channel_id}, which is not declared")
                break
            observed[(_kind(channel), channel.topic)].append(message.sequence)
        _hold_to_counts(path, counts, observed, corrupt, incomplete)
    for recording, files in parts.items():
        _hold_parts(recording, files, incomplete)
    if total == 0 and not corrupt:
        incomplete.append("the recording holds no messages")
    status = CORRUPT if corrupt else INCOMPLETE if incomplete else COMPLETE
    return Completeness(status, tuple(corrupt + incomplete), total, tuple(uncounted))


def _kind(channel: Channel) -> str:
    return channel.metadata.get("kind") or kind_of_topic(channel.topic)


def _hold_to_counts(path: Path, counts: FileCounts, observed: dict[tuple[str, str], list[int]],
                    corrupt: list[str], incomplete: list[str]) -> None:
    listed = {(c.kind, c.topic): c for c in counts.channels}
    for key in sorted(observed.keys() - listed.keys()):
        corrupt.append(f"{path}: {len(observed[key])} {key[0]} messages on {key[1]}, a channel its counts "
                       "do not list")
    for key, count in sorted(listed.items()):
        sequences = sorted(observed.get(key, []))
        expected = list(range(count.first_sequence, count.last_sequence + 1))
        if sequences == expected and len(expected) == count.messages:
            continue
        where = f"{path}: {count.kind} on {count.topic}"
        if len(sequences) > count.messages or not set(sequences) <= set(expected):
            corrupt.append(f"{where}: {len(sequences)} messages, its counts say {count.messages}")
        else:
            missing = sorted(set(expected) - set(sequences))
            incomplete.append(f"{where}: {len(sequences)} of {count.messages} messages (missing sequence "
                              f"{', '.join(map(str, missing[:5]))}{' ...' if len(missing) > 5 else ''})")


def _hold_parts(recording: str, files: list[FileCounts], incomplete: list[str]) -> None:
    numbers = sorted(f.part for f in files)
    last = max((f.part for f in files if f.last_part), default=None)
    wanted = list(range(1, (last or numbers[-1]) + 1))
    if last is None:
        incomplete.append(f"recording {recording}: its last part is missing (have parts "
                          f"{', '.join(map(str, numbers))})")
    elif numbers != wanted:
        missing = sorted(set(wanted) - set(numbers))
        incomplete.append(f"recording {recording}: part(s) {', '.join(map(str, missing))} of {last} missing")
        return
    next_sequence: dict[tuple[str, str], int] = defaultdict(lambda: 1)
    for counts in sorted(files, key=lambda f: f.part):
        for channel in counts.channels:
            key = (channel.kind, channel.topic)
            if channel.first_sequence != next_sequence[key]:
                incomplete.append(f"recording {recording} part {counts.part}: {channel.kind} on "
                                  f"{channel.topic} starts at sequence {channel.first_sequence}, not "
                                  f"{next_sequence[key]}")
            next_sequence[key] = channel.last_sequence + 1
