"""Read recordings: many files merged in log-time order, topic and time filters, recovery.

Order: messages come in ``log_time_ns`` order across all files; equal log times keep the
order of the files as given (after expanding rotated parts) and, within a file, the
order they were written in. That order is what replay feeds the updater, so it is part of
determinism.

Unfinished files (the recorder was killed, or is still writing) have no summary. With
``recover=True`` they are scanned record by record and every message of every whole chunk
is used, with a warning naming how many; with ``recover=False`` they raise
``RecordingError``.
"""

from __future__ import annotations

import heapq
import logging
import os
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema

from egcvmap_stream.errors import EgcvmapError
from egcvmap_stream.recording.channels import kind_of_topic, topic_matches
from egcvmap_stream.recording.counts import COUNTS
from egcvmap_stream.recording.recovery import ScannedFile, scan_file

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike[str]


class RecordingError(EgcvmapError):
    """A recording that cannot be read as asked (missing, or unfinished without recovery)."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One recorded payload, bytes exactly as received.

    ``kind``: the channel's message kind (``trip_batch``, ``tile_update``, ``tile_diff``,
    ``error_report``, ``ingest_reply``, ``metrics``, ``raw``, ``foxglove_geojson``);
    ``schema_name``: its schema id, ``""`` when schemaless; ``sequence``: per channel,
    from 1; ``file``: the file it was read from.
    """

    topic: str
    kind: str
    schema_name: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    file: Path


def expand_paths(paths: Iterable[PathLike]) -> list[Path]:
    """Files of the given recordings, in order.

    A file stands for itself; a directory for its ``*.mcap`` files, sorted; a name that
    does not exist for its rotated parts ``<stem>-NNNN.mcap``, sorted.
    """
    files: list[Path] = []
    for item in paths:
        path = Path(item)
        if path.is_dir():
            found = sorted(path.glob("*.mcap"))
        elif path.exists():
            found = [path]
        else:
            found = sorted(path.parent.glob(f"{path.stem}-[0-9][0-9][0-9][0-9]{path.suffix or '.mcap'}"))
        if not found:
            raise RecordingError(f"{path}: no such recording")
        files.extend(found)
    return files


def _kind(channel: Channel) -> str:
    return channel.metadata.get("kind") or kind_of_topic(channel.topic)


@dataclass(frozen=True, slots=True)
class _Selection:
    topics: tuple[str, ...] | None
    kinds: frozenset[str] | None
    start_ns: int | None
    end_ns: int | None

    def channel(self, channel: Channel) -> bool:
        return (self.topics is None or any(topic_matches(p, channel.topic) for p in self.topics)) and (
            self.kinds is None or _kind(channel) in self.kinds
        )

    def time(self, log_time: int) -> bool:
        return (self.start_ns is None or log_time >= self.start_ns) and (
            self.end_ns is None or log_time < self.end_ns
        )


def _record(
    path: Path, schema: Schema | None, channel: Channel, message: Message
) -> RecordedMessage:
    return RecordedMessage(
        topic=channel.topic,
        kind=_kind(channel),
        schema_name=schema.name if schema is not None else "",
        payload=bytes(message.data),
        log_time_ns=message.log_time,
        publish_time_ns=message.publish_time,
        sequence=message.sequence,
        file=path,
    )


def _is_finished(path: Path) -> bool:
    with open(path, "rb") as stream:
        try:
            make_reader(stream).get_summary()
        # Any failure to read the footer and summary means the file was not finished.
        except Exception:
            return False
    return True


#: The first bytes of every MCAP file (the format's magic, version 0).
_MCAP_MAGIC = b"\x89MCAP0\r\n"


def _scan(path: Path, recover: bool) -> ScannedFile:
    with path.open("rb") as file:
        head = file.read(len(_MCAP_MAGIC))
    if not _MCAP_MAGIC.startswith(head):  # a cut recording starts with the magic, or a part of it
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    if not recover:
        raise RecordingError(f"{path}: unfinished or truncated recording (read it with recovery)")
    scanned = scan_file(path)
    logger.warning(
        "%s: unfinished recording, recovered %d messages%s",
        path,
        len(scanned.messages),
        f" (reading stopped at {scanned.error})" if scanned.error else "",
    )
    return scanned


def _finished_messages(path: Path, selection: _Selection) -> Iterator[RecordedMessage]:
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)  # a damaged chunk is an error, not data
        summary = reader.get_summary()
        topics: list[str] | None = None
        if summary is not None and (selection.topics is not None or selection.kinds is not None):
            topics = sorted({c.topic for c in summary.channels.values() if selection.channel(c)})
            if not topics:
                return
        messages = reader.iter_messages(
            topics=topics, log_time_order=True, starting_at=selection.start_ns, ending_before=selection.end_ns
        )
        while True:
            try:
                schema, channel, message = next(messages)
            except StopIteration:
                return
            # A damaged chunk can fail anywhere in the MCAP reader (a bad channel id, CRC,
            # zstd): one readable error instead of whatever the parser raised.
            except Exception as error:
                what = f"{type(error).__name__}: {error}"
                raise RecordingError(f"{path}: damaged recording ({what})") from error
            if selection.channel(channel):
                yield _record(path, schema, channel, message)


def _scanned_messages(scanned: ScannedFile, selection: _Selection) -> Iterator[RecordedMessage]:
    chosen = []
    for message in scanned.messages:
        channel = scanned.channels.get(message.channel_id)
        if channel is not None and selection.channel(channel) and selection.time(message.log_time):
            chosen.append((channel, message))
    chosen.sort(key=lambda pair: pair[1].log_time)  # stable: equal times keep write order
    for channel, message in chosen:
        yield _record(scanned.path, scanned.schemas.get(channel.schema_id), channel, message)


def _file_messages(path: Path, selection: _Selection, recover: bool) -> Iterator[RecordedMessage]:
    if _is_finished(path):
        yield from _finished_messages(path, selection)
    else:
        yield from _scanned_messages(_scan(path, recover), selection)


def read_messages(
    paths: Iterable[PathLike],
    *,
    topics: Sequence[str] | None = None,
    kinds: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    recover: bool = True,
) -> Iterator[RecordedMessage]:
    """Messages of all ``paths`` (see ``expand_paths``) merged in log-time order.

    ``topics``: key expressions (``egcvmap/v1/trips/**``, ``*`` one chunk, ``$*`` inside a
    chunk; exact topics match themselves); a message is kept when any matches. ``kinds``:
    keep only channels of these kinds (``trip_batch``, ...). Log times kept:
    ``start_ns <= log_time_ns < end_ns``. ``recover``: read unfinished files as far as they
    are whole (else ``RecordingError``).
    """
    selection = _Selection(
        topics=None if topics is None else ((topics,) if isinstance(topics, str) else tuple(topics)),
        kinds=None if kinds is None else frozenset([kinds] if isinstance(kinds, str) else kinds),
        start_ns=start_ns,
        end_ns=end_ns,
    )
    files = expand_paths(paths)
    streams = [_file_messages(path, selection, recover) for path in files]
    yield from heapq.merge(*streams, key=lambda m: m.log_time_ns)


def read_metadata(paths: Iterable[PathLike], *, recover: bool = True) -> dict[str, dict[str, str]]:
    """Metadata records of all files by name; a later file's record of a name replaces an earlier.

    The per-file counts record (``recording.counts``) is left out: ``recording.completeness``
    reads it.
    """
    merged: dict[str, dict[str, str]] = {}
    for path in expand_paths(paths):
        records: Iterable[Metadata]
        if _is_finished(path):
            with open(path, "rb") as stream:
                records = list(make_reader(stream).iter_metadata())
        else:
            records = _scan(path, recover).metadata
        for record in records:
            if record.name == COUNTS:  # what one file holds, not the recording's metadata
                continue
            data = dict(record.metadata)
            if record.name in merged and merged[record.name] != data:
                logger.warning("%s: metadata %r differs from an earlier file's", path, record.name)
            merged[record.name] = data
    return merged


@dataclass(frozen=True, slots=True)
class TopicSummary:
    topic: str
    kind: str
    schema_name: str
    messages: int


@dataclass(frozen=True, slots=True)
class FileSummary:
    path: Path
    finished: bool
    messages: int
    start_ns: int | None
    end_ns: int | None
    error: str | None


@dataclass(frozen=True, slots=True)
class RecordingSummary:
    """Message counts per topic and the log-time range of a set of recording files."""

    files: tuple[FileSummary, ...]
    topics: tuple[TopicSummary, ...]
    messages: int
    start_ns: int | None
    end_ns: int | None


def _finished_summary(path: Path, counts: Counter[tuple[str, str, str]]) -> FileSummary:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    if summary is None or summary.statistics is None:  # written by another tool: count by reading
        times = []
        for message in _finished_messages(path, _Selection(None, None, None, None)):
            counts[(message.topic, message.kind, message.schema_name)] += 1
            times.append(message.log_time_ns)
        return FileSummary(path, True, len(times), min(times, default=None), max(times, default=None), None)
    stats = summary.statistics
    for channel_id, count in stats.channel_message_counts.items():
        channel = summary.channels[channel_id]
        schema = summary.schemas.get(channel.schema_id)
        counts[(channel.topic, _kind(channel), schema.name if schema else "")] += count
    empty = stats.message_count == 0
    return FileSummary(
        path,
        True,
        stats.message_count,
        None if empty else stats.message_start_time,
        None if empty else stats.message_end_time,
        None,
    )


def summarize(paths: Iterable[PathLike], *, recover: bool = True) -> RecordingSummary:
    """Counts per topic (from statistics where finished, by scanning where not) and time range."""
    counts: Counter[tuple[str, str, str]] = Counter()
    files: list[FileSummary] = []
    for path in expand_paths(paths):
        if _is_finished(path):
            files.append(_finished_summary(path, counts))
            continue
        scanned = _scan(path, recover)
        times = [m.log_time for m in scanned.messages if m.channel_id in scanned.channels]
        for message in scanned.messages:
            channel = scanned.channels.get(message.channel_id)
            if channel is not None:
                schema = scanned.schemas.get(channel.schema_id)
                counts[(channel.topic, _kind(channel), schema.name if schema else "")] += 1
        first, last = min(times, default=None), max(times, default=None)
        files.append(FileSummary(path, False, len(times), first, last, scanned.error))
    starts = [f.start_ns for f in files if f.start_ns is not None]
    ends = [f.end_ns for f in files if f.end_ns is not None]
    return RecordingSummary(
        files=tuple(files),
        topics=tuple(TopicSummary(t, k, s, n) for (t, k, s), n in sorted(counts.items())),
        messages=sum(f.messages for f in files),
        start_ns=min(starts, default=None),
        end_ns=max(ends, default=None),
    )
