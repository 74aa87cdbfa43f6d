"""The counts record a recording file ends with: what it holds, per channel.

``RecordingWriter`` writes it into every file as it finishes it, as the metadata record
``egcvmap.counts``: the recording's id (one per writer, shared by its rotated parts), the
file's part number, whether it is the last part, and per channel (kind, topic) the number
of messages in this file with their first and last sequence number (sequences run from 1
per channel across the parts). A file without it was not closed (cut), or was written by
a build that did not count (or another tool); ``recording.completeness`` holds the
messages actually there against it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

from egcvmap_stream.errors import InvalidMessage

COUNTS = "egcvmap.counts"


@dataclass(frozen=True, slots=True)
class ChannelCount:
    kind: str
    topic: str
    messages: int
    first_sequence: int
    last_sequence: int


@dataclass(frozen=True, slots=True)
class FileCounts:
    recording: str
    part: int
    last_part: bool
    channels: tuple[ChannelCount, ...]

    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.channels)


def encode_counts(counts: FileCounts) -> dict[str, str]:
    channels = [[c.kind, c.topic, c.messages, c.first_sequence, c.last_sequence]
                for c in sorted(counts.channels, key=lambda c: (c.kind, c.topic))]
    return {"recording": counts.recording, "part": str(counts.part),
            "last_part": "true" if counts.last_part else "false", "messages": str(counts.messages),
            "channels": json.dumps(channels, separators=(",", ":"))}


def decode_counts(data: Mapping[str, str]) -> FileCounts:
    """The counts of a metadata record; ``InvalidMessage`` naming the field if it is malformed."""
    try:
        channels = tuple(ChannelCount(str(kind), str(topic), int(n), int(first), int(last))
                         for kind, topic, n, first, last in json.loads(data["channels"]))
        counts = FileCounts(data["recording"], int(data["part"]), data["last_part"] == "true", channels)
        declared = int(data["messages"])
    except (KeyError, ValueError, TypeError) as exc:
        raise InvalidMessage(COUNTS, f"malformed counts record ({type(exc).__name__}: {exc})") from exc
    if declared != counts.messages or counts.part < 1:
        raise InvalidMessage(COUNTS, "counts record does not add up")
    return counts
