"""Reading what survives of an unfinished MCAP file, and rewriting it as a finished one.

A recorder killed mid-recording leaves a file without summary and footer, possibly cut
inside a chunk. Scanning its records from the start and stopping at the first one that
cannot be read recovers every message of every chunk that reached the file whole: a chunk
is decompressed and CRC-checked as a unit, so a cut chunk yields nothing rather than
garbage.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from egcvmap_stream.recording.writer import LIBRARY

logger = logging.getLogger(__name__)


@dataclass(slots=True)
class ScannedFile:
    """Every record read from the start of a file until its end or the first bad record."""

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    messages: list[Message] = field(default_factory=list)
    finished: bool = False
    error: str | None = None


def scan_file(path: Path) -> ScannedFile:
    """Read ``path`` sequentially, keeping everything before the first unreadable record.

    ``finished`` tells whether the footer was reached; ``error`` describes where reading
    stopped otherwise. Never raises for damaged content (only for a missing file).
    """
    scanned = ScannedFile(path=path)
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Message):
                    scanned.messages.append(record)
                elif isinstance(record, Channel):
                    scanned.channels[record.id] = record
                elif isinstance(record, Schema):
                    scanned.schemas[record.id] = record
                elif isinstance(record, Metadata):
                    scanned.metadata.append(record)
                elif isinstance(record, Footer):
                    scanned.finished = True
        # A damaged tail can fail in the MCAP parser, struct, zstd, lz4 or UTF-8 decoding;
        # whatever the cause, reading stops there and what came before stands.
        except Exception as error:
            scanned.finished = False
            scanned.error = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
    return scanned


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What ``recover_file`` read and wrote."""

    source: Path
    destination: Path
    messages: int
    channels: int
    metadata: int
    source_finished: bool
    error: str | None


def recover_file(source: str | os.PathLike[str], destination: str | os.PathLike[str]) -> RecoveryReport:
    """Write every readable record of ``source`` into a new, finished MCAP ``destination``.

    Schemas, channels (topics, encodings, channel metadata), metadata records and messages
    (payloads, log and publish times, sequence numbers) are kept, messages in their
    original write order.
    """
    src, dst = Path(source), Path(destination)
    if src.resolve() == dst.resolve():
        raise ValueError("recover_file needs a destination other than its source")
    scanned = scan_file(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(dst, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library=LIBRARY)
        for record in scanned.metadata:
            writer.add_metadata(record.name, dict(record.metadata))
        schema_ids = {
            old_id: writer.register_schema(schema.name, schema.encoding, bytes(schema.data))
            for old_id, schema in scanned.schemas.items()
        }
        channel_ids = {
            old_id: writer.register_channel(
                topic=channel.topic,
                message_encoding=channel.message_encoding,
                schema_id=schema_ids.get(channel.schema_id, 0),
                metadata=dict(channel.metadata),
            )
            for old_id, channel in scanned.channels.items()
        }
        written = 0
        for message in scanned.messages:
            channel_id = channel_ids.get(message.channel_id)
            if channel_id is None:
                continue
            writer.add_message(
                channel_id=channel_id,
                log_time=message.log_time,
                data=bytes(message.data),
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
            written += 1
        writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    report = RecoveryReport(
        source=src,
        destination=dst,
        messages=written,
        channels=len(channel_ids),
        metadata=len(scanned.metadata),
        source_finished=scanned.finished,
        error=scanned.error,
    )
    if scanned.error is not None:
        logger.warning("%s: recovered %d messages before: %s", src, written, scanned.error)
    return report
