"""Write wire traffic to MCAP: chunked, compressed, flushed at least once per interval, rotated.

``RecordingWriter`` keeps payload bytes exactly as given, one channel per (kind, topic),
per-channel sequence numbers starting at 1 and continuing across rotated files, and the
recording's metadata in every file. Times are explicit ``int`` nanoseconds: ``log_time_ns``
(when the recorder received the message), ``publish_time_ns`` (when the sender sent it)
and ``now_ns`` (the writer's own clock for flush and rotation decisions; defaults to
``log_time_ns``).

Completeness: every file it finishes ends with a counts record (``recording.counts``):
the recording's id, the part number, whether it is the last part, and per channel how
many messages the file holds with their first and last sequence number. A cut file lacks
it; a file whose messages were removed afterwards no longer matches it.

Crash safety: a chunk that reached the file survives a SIGKILL of the writer. The writer
closes its chunk and flushes (and by default fsyncs) the file once the oldest unflushed
message is ``flush_interval_ns`` old, on the next ``write`` or ``poll``; call ``poll``
(or run a ``PeriodicFlusher``) while no messages arrive.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Final

from mcap.writer import CompressionType, Writer

from egcvmap_stream import __version__
from egcvmap_stream.clock import Clock
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording.channels import ChannelSpec, SchemaRecord, channel_spec, sender_time_ns
from egcvmap_stream.recording.counts import COUNTS, ChannelCount, FileCounts, encode_counts

logger = logging.getLogger(__name__)

LIBRARY: Final = f"egcvmap-stream/{__version__}"
_COMPRESSIONS: Final = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_UINT32: Final = 0xFFFFFFFF


def part_path(path: Path, index: int) -> Path:
    """The ``index``-th (1-based) file of a rotated recording: ``<stem>-0001.mcap``, ..."""
    return path.with_name(f"{path.stem}-{index:04d}{path.suffix or '.mcap'}")


@dataclass(frozen=True, slots=True)
class WriterStats:
    """Totals so far: messages, bytes on disk (closed files plus the open one), files."""

    messages: int
    bytes: int
    files: int
    flushes: int


class RecordingWriter:
    """MCAP recording of wire payloads; thread-safe; a context manager.

    ``path``: the file, or with ``rotate_bytes``/``rotate_ns`` the name its numbered parts
    derive from (``part_path``). ``metadata``: named string maps written into every file
    (``add_metadata`` adds more). ``compression``: ``zstd`` (default), ``lz4`` or ``none``.
    ``chunk_size``: uncompressed bytes after which a chunk is closed early.
    ``rotate_bytes``: start a new file once the current one reached this size (it can
    exceed it by at most one chunk and the summary). ``rotate_ns``: start a new file once
    the current one spans this long by ``now_ns``. ``foxglove``: also write a GeoJSON
    channel per tile for every decodable ``tile_update`` (see ``foxglove``).
    ``flush_clock``: run a ``PeriodicFlusher`` on this clock until ``close``, so an idle
    writer still flushes within about ``flush_interval_ns``; it must tell the same time as
    the ``now_ns`` (by default the log times) of the writes.

    ``record(key, kind, payload, log_time_ns, publish_time_ns)`` and ``close()`` make it the
    worker's ``WireRecorder``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        compression: str = "zstd",
        chunk_size: int = 1024 * 1024,
        flush_interval_ns: int = 1_000_000_000,
        rotate_bytes: int | None = None,
        rotate_ns: int | None = None,
        fsync: bool = True,
        foxglove: bool = False,
        flush_clock: Clock | None = None,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSIONS)}, got {compression!r}")
        if chunk_size <= 0 or flush_interval_ns <= 0:
            raise ValueError("chunk_size and flush_interval_ns must be positive")
        if (rotate_bytes is not None and rotate_bytes <= 0) or (rotate_ns is not None and rotate_ns <= 0):
            raise ValueError("rotate_bytes and rotate_ns must be positive when given")
        self._base = Path(path)
        self._compression = _COMPRESSIONS[compression]
        self._chunk_size = chunk_size
        self._flush_interval_ns = flush_interval_ns
        self._rotate_bytes = rotate_bytes
        self._rotate_ns = rotate_ns
        self._rotating = rotate_bytes is not None or rotate_ns is not None
        self._fsync = fsync
        self._foxglove = foxglove
        self._metadata: dict[str, dict[str, str]] = {}
        for name, data in (metadata or {}).items():
            self._metadata[name] = _checked_metadata(name, data)
        self._lock = threading.Lock()
        self._specs: dict[tuple[str | None, str], ChannelSpec] = {}
        self._sequences: dict[tuple[str, str], int] = {}
        self._paths: list[Path] = []
        self._closed_bytes = 0
        self._messages = 0
        self._flushes = 0
        self._closed = False
        self._file: IO[bytes]
        self._writer: Writer
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[tuple[str, str], int] = {}
        self._recording_id = uuid.uuid4().hex
        self._part_counts: dict[tuple[str, str], list[int]] = {}  # [messages, first, last sequence]
        self._part_started_ns: int | None = None
        self._pending_since_ns: int | None = None
        self._open_part()
        self._flusher: PeriodicFlusher | None = None
        if flush_clock is not None:
            period_s = min(0.25, flush_interval_ns / 4e9)
            self._flusher = PeriodicFlusher(self, flush_clock, period_s).start()

    # -- public API -----------------------------------------------------------------

    @property
    def paths(self) -> list[Path]:
        """Every file this writer has created so far, in order."""
        with self._lock:
            return list(self._paths)

    @property
    def stats(self) -> WriterStats:
        with self._lock:
            current = 0 if self._closed else self._file.tell()
            return WriterStats(self._messages, self._closed_bytes + current, len(self._paths), self._flushes)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add (or replace, for later files) a named metadata record; written at once."""
        checked = _checked_metadata(name, data)
        with self._lock:
            self._check_open()
            self._metadata[name] = checked
            self._writer.add_metadata(name, checked)

    def write(
        self,
        topic: str,
        payload: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        *,
        kind: str | None = None,
        now_ns: int | None = None,
    ) -> None:
        """Record ``payload`` (bytes kept exactly) on ``topic``; ``kind`` overrides the key's kind."""
        _check_time("log_time_ns", log_time_ns)
        _check_time("publish_time_ns", publish_time_ns)
        now = log_time_ns if now_ns is None else now_ns
        with self._lock:
            self._check_open()
            self._rotate_if_due(now)
            spec = self._spec(topic, kind)
            self._add(spec, bytes(payload), log_time_ns, publish_time_ns, now)
            if self._foxglove and spec.kind == MessageKind.TILE_UPDATE:
                self._add_foxglove(payload, log_time_ns, publish_time_ns, now)
            self._flush_if_due(now)

    def record(
        self, key: str, kind: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """``write`` on the ``kind`` channel of ``key``; without ``publish_time_ns``, the
        payload's own ``sent_at_ns``/``created_at_ns``/``received_at_ns``, else ``log_time_ns``."""
        if publish_time_ns is None:
            publish_time_ns = sender_time_ns(payload)
        self.write(key, payload, log_time_ns, log_time_ns if publish_time_ns is None else publish_time_ns,
                   kind=kind)

    def write_json(
        self,
        topic: str,
        schema: SchemaRecord,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        *,
        kind: str,
        now_ns: int | None = None,
    ) -> None:
        """Record a JSON message on a channel with its own schema (visualization channels)."""
        _check_time("log_time_ns", log_time_ns)
        _check_time("publish_time_ns", publish_time_ns)
        now = log_time_ns if now_ns is None else now_ns
        with self._lock:
            self._check_open()
            self._rotate_if_due(now)
            spec = self._specs.setdefault((kind, topic), ChannelSpec(topic, kind, "json", schema))
            self._add(spec, data, log_time_ns, publish_time_ns, now)
            self._flush_if_due(now)

    def poll(self, now_ns: int) -> None:
        """Flush or rotate if due by ``now_ns``; call it while no messages arrive."""
        with self._lock:
            if self._closed:
                return
            self._flush_if_due(now_ns)
            self._rotate_if_due(now_ns)

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the file now."""
        with self._lock:
            self._check_open()
            self._flush()

    def close(self) -> None:
        """Finish the file (summary, statistics, footer); idempotent."""
        if self._flusher is not None:
            self._flusher.stop()  # outside the lock: it polls under the lock
        with self._lock:
            if self._closed:
                return
            self._finish_part(last=True)
            self._closed = True
            logger.info("recording closed: %d messages in %d file(s)", self._messages, len(self._paths))

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals (called with the lock held) -------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("recording is closed")

    def _open_part(self) -> None:
        index = len(self._paths) + 1
        path = part_path(self._base, index) if self._rotating else self._base
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "wb")  # noqa: SIM115 - owned until _finish_part
        self._writer = Writer(self._file, chunk_size=self._chunk_size, compression=self._compression)
        self._writer.start(profile="", library=LIBRARY)
        for name, data in self._metadata.items():
            self._writer.add_metadata(name, data)
        self._paths.append(path)
        self._schema_ids = {}
        self._channel_ids = {}
        self._part_counts = {}
        self._part_started_ns = None
        self._pending_since_ns = None
        self._sync()
        logger.info("recording to %s", path)

    def _finish_part(self, last: bool) -> None:
        counts = FileCounts(self._recording_id, len(self._paths), last, tuple(
            ChannelCount(kind, topic, n, first, final)
            for (kind, topic), (n, first, final) in self._part_counts.items()))
        self._writer.flush()  # the last chunk first: the counts come after every message
        self._writer.add_metadata(COUNTS, encode_counts(counts))
        self._writer.finish()
        self._sync()
        self._closed_bytes += self._file.tell()
        self._file.close()

    def _sync(self) -> None:
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def _spec(self, topic: str, kind: str | None) -> ChannelSpec:
        spec = self._specs.get((kind, topic))
        if spec is None:
            spec = self._specs[(kind, topic)] = channel_spec(topic, kind)
        return spec

    def _channel_id(self, spec: ChannelSpec) -> int:
        key = (spec.kind, spec.topic)
        channel_id = self._channel_ids.get(key)
        if channel_id is None:
            schema_id = 0
            if spec.schema is not None:
                schema_id = self._schema_ids.get(spec.schema.name, 0)
                if not schema_id:
                    schema = spec.schema
                    schema_id = self._writer.register_schema(schema.name, schema.encoding, schema.data)
                    self._schema_ids[schema.name] = schema_id
            channel_id = self._writer.register_channel(
                topic=spec.topic,
                message_encoding=spec.message_encoding,
                schema_id=schema_id,
                metadata={"kind": spec.kind},
            )
            self._channel_ids[key] = channel_id
        return channel_id

    def _add(self, spec: ChannelSpec, data: bytes, log_time_ns: int, publish_time_ns: int, now: int) -> None:
        channel_id = self._channel_id(spec)
        key = (spec.kind, spec.topic)
        sequence = self._sequences.get(key, 0) + 1
        self._sequences[key] = sequence
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            data=data,
            publish_time=publish_time_ns,
            sequence=sequence & _UINT32,
        )
        counted = self._part_counts.get(key)
        if counted is None:
            self._part_counts[key] = [1, sequence & _UINT32, sequence & _UINT32]
        else:
            counted[0] += 1
            counted[2] = sequence & _UINT32
        self._messages += 1
        if self._part_started_ns is None:
            self._part_started_ns = now
        if self._pending_since_ns is None:
            self._pending_since_ns = now

    def _add_foxglove(self, payload: bytes, log_time_ns: int, publish_time_ns: int, now: int) -> None:
        from egcvmap_stream import codec
        from egcvmap_stream.errors import InvalidMessage
        from egcvmap_stream.recording import foxglove

        try:
            update = codec.decode_tile_update(bytes(payload))
        except InvalidMessage as error:
            logger.debug("no visualization for an undecodable tile update: %s", error)
            return
        message = foxglove.foxglove_message_for_update(update)
        kind = foxglove.GEOJSON_KIND
        spec = self._specs.setdefault(
            (kind, message.topic), ChannelSpec(message.topic, kind, "json", foxglove.GEOJSON_SCHEMA)
        )
        self._add(spec, message.data, log_time_ns, publish_time_ns, now)

    def _flush(self) -> None:
        self._writer.flush()
        self._sync()
        self._pending_since_ns = None
        self._flushes += 1

    def _flush_if_due(self, now: int) -> None:
        if self._pending_since_ns is not None and now - self._pending_since_ns >= self._flush_interval_ns:
            self._flush()

    def _rotate_if_due(self, now: int) -> None:
        if not self._rotating or self._part_started_ns is None:
            return
        by_size = self._rotate_bytes is not None and self._file.tell() >= self._rotate_bytes
        by_time = self._rotate_ns is not None and now - self._part_started_ns >= self._rotate_ns
        if by_size or by_time:
            self._finish_part(last=False)
            self._open_part()


def _checked_metadata(name: str, data: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise ValueError("metadata name must be a non-empty string")
    checked = dict(data)
    for key, value in checked.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(f"metadata {name!r}: keys and values must be strings, got {key!r}: {value!r}")
    return checked


def _check_time(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**64:
        raise ValueError(f"{name} must be an int of nanoseconds in [0, 2**64), got {value!r}")


class PeriodicFlusher:
    """A daemon thread calling ``writer.poll(clock.now_ns())`` every ``period_s``.

    For writers fed irregularly (a worker recording its own traffic): it bounds how long
    an unflushed message waits when nothing else arrives. Use as a context manager.
    """

    def __init__(self, writer: RecordingWriter, clock: Clock, period_s: float = 0.25) -> None:
        self._writer = writer
        self._clock = clock
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recording-flusher", daemon=True)

    def start(self) -> PeriodicFlusher:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            self._writer.poll(self._clock.now_ns())

    def __enter__(self) -> PeriodicFlusher:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
