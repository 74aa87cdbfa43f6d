"""MCAP recording of the wire: write, read in log-time order, recover unfinished files.

Recordings use zstd-compressed chunks (the ``zstandard`` package, which ``mcap`` needs for
zstd); ``lz4`` works too where installed.
"""

from egcvmap_stream.recording.channels import KINDS, SchemaRecord, channel_spec, kind_of_topic, topic_matches
from egcvmap_stream.recording.reader import (
    RecordedMessage,
    RecordingError,
    RecordingSummary,
    expand_paths,
    read_messages,
    read_metadata,
    summarize,
)
from egcvmap_stream.recording.recovery import RecoveryReport, recover_file
from egcvmap_stream.recording.writer import PeriodicFlusher, RecordingWriter, WriterStats, part_path

__all__ = [
    "KINDS",
    "PeriodicFlusher",
    "RecordedMessage",
    "RecordingError",
    "RecordingSummary",
    "RecordingWriter",
    "RecoveryReport",
    "SchemaRecord",
    "WriterStats",
    "channel_spec",
    "expand_paths",
    "kind_of_topic",
    "part_path",
    "read_messages",
    "read_metadata",
    "recover_file",
    "summarize",
    "topic_matches",
]
