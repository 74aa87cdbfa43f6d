"""What a recorded topic carries: message kinds from key expressions, and their schema records.

A recording has one MCAP channel per (message kind, key expression); the topic is the
zenoh key expression the payload travelled on. The kind follows from the key:

==============================================  ================
``egcvmap/v1/trips/<region>/<tile>``            ``trip_batch``
``egcvmap/v1/ingest/<region>/<tile>``           ``trip_batch``
``egcvmap/v1/tiles/<region>/<tile>/update``     ``tile_update``
``egcvmap/v1/tiles/<region>/<tile>/state``      ``tile_update``
``egcvmap/v1/tiles/<region>/<tile>/diff``       ``tile_diff``
``egcvmap/v1/errors/**``                        ``error_report``
``egcvmap/v1/workers/<worker_id>/metrics``      ``metrics``
anything else                                   ``raw``
==============================================  ================

Wire kinds get the JSON Schema file of their message (schema encoding ``jsonschema``,
schema name the message's own schema id such as ``egcvmap.trip_batch/1``) and message
encoding ``msgpack``. ``raw`` channels are schemaless (schema id 0) with an empty message
encoding: the bytes are kept, their format is unknown.
"""

from __future__ import annotations

import functools
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import msgpack

from egcvmap_stream.keyexpr import PREFIX
from egcvmap_stream.protocol import MessageKind

#: Kinds whose schema is one of the wire message schemas in ``schemas/``.
WIRE_KINDS: Final = (MessageKind.TRIP_BATCH, MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF,
                     MessageKind.ERROR_REPORT, MessageKind.INGEST_REPLY)
METRICS: Final = "metrics"
RAW: Final = "raw"
#: Every kind a channel of a recording can have (besides visualization channels).
KINDS: Final = (*WIRE_KINDS, METRICS, RAW)

#: The kind of a ``tiles/<region>/<tile>/<last chunk>`` topic.
_TILE_KINDS: Final = {"update": MessageKind.TILE_UPDATE, "state": MessageKind.TILE_UPDATE,
                      "diff": MessageKind.TILE_DIFF}

MSGPACK: Final = "msgpack"
JSONSCHEMA: Final = "jsonschema"

METRICS_SCHEMA_NAME: Final = "egcvmap.worker_metrics/1"
_METRICS_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": METRICS_SCHEMA_NAME,
    "description": (
        "A tile worker's counters and latency summaries, as a msgpack map from metric name "
        "to a number or a nested map of numbers."
    ),
    "type": "object",
    "additionalProperties": {"type": ["number", "object", "string", "null"]},
}


@dataclass(frozen=True, slots=True)
class SchemaRecord:
    """An MCAP schema record's content: ``name`` (schema id), ``encoding`` and ``data``."""

    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """How one topic is written: its kind, message encoding and schema (None: schemaless)."""

    topic: str
    kind: str
    message_encoding: str
    schema: SchemaRecord | None


def kind_of_topic(topic: str) -> str:
    """The message kind a key expression carries, ``raw`` when it is none of ours."""
    chunks = topic.split("/")
    if len(chunks) < 3 or "/".join(chunks[:2]) != PREFIX:
        return RAW
    family, rest = chunks[2], chunks[3:]
    if family in ("trips", "ingest") and len(rest) == 2:
        return MessageKind.TRIP_BATCH
    if family == "tiles" and len(rest) == 3:
        return _TILE_KINDS.get(rest[2], RAW)
    if family == "errors" and rest:
        return MessageKind.ERROR_REPORT
    if family == "workers" and len(rest) == 2 and rest[1] == "metrics":
        return METRICS
    return RAW


def _wire_schema(kind: MessageKind) -> SchemaRecord:
    from egcvmap_stream import codec

    return SchemaRecord(name=codec.SCHEMA_NAMES[kind], encoding=JSONSCHEMA, data=codec.schema_document(kind))


@functools.cache
def schema_for(kind: str) -> SchemaRecord | None:
    """The schema record for ``kind``; None for ``raw`` (schemaless)."""
    if kind in WIRE_KINDS:
        return _wire_schema(MessageKind(kind))
    if kind == METRICS:
        data = json.dumps(_METRICS_SCHEMA, indent=2, sort_keys=True).encode()
        return SchemaRecord(name=METRICS_SCHEMA_NAME, encoding=JSONSCHEMA, data=data)
    if kind == RAW:
        return None
    raise ValueError(f"unknown message kind {kind!r}; expected one of {', '.join(KINDS)}")


def channel_spec(topic: str, kind: str | None = None) -> ChannelSpec:
    """The channel for ``topic``; ``kind`` overrides the kind derived from the key."""
    resolved = kind_of_topic(topic) if kind is None else kind
    schema = schema_for(resolved)
    return ChannelSpec(
        topic=topic,
        kind=resolved,
        message_encoding="" if resolved == RAW else MSGPACK,
        schema=schema,
    )


def _chunk_matches(pattern: str, chunk: str) -> bool:
    if pattern == "*":
        return not chunk.startswith("@")
    if "$*" not in pattern:
        return pattern == chunk
    if chunk.startswith("@") and not pattern.startswith("@"):
        return False
    regex = ".*".join(re.escape(part) for part in pattern.split("$*"))
    return re.fullmatch(regex, chunk, flags=re.DOTALL) is not None


def _chunks_match(pattern: Sequence[str], topic: Sequence[str]) -> bool:
    if not pattern:
        return not topic
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(
            _chunks_match(rest, topic[i:])
            for i in range(len(topic) + 1)
            if not any(chunk.startswith("@") for chunk in topic[:i])
        )
    return bool(topic) and _chunk_matches(head, topic[0]) and _chunks_match(rest, topic[1:])


def topic_matches(pattern: str, topic: str) -> bool:
    """Whether ``topic`` lies in the key expression ``pattern``.

    Zenoh's wildcards: ``*`` one whole chunk, ``**`` any number of chunks (none included),
    ``$*`` any text inside one chunk; chunks starting with ``@`` match only verbatim.
    """
    return _chunks_match(pattern.split("/"), topic.split("/"))


#: Top-level fields of wire messages that carry the sender's time, in order of preference.
_SENDER_TIME_FIELDS: Final = ("sent_at_ns", "created_at_ns", "received_at_ns")


def sender_time_ns(payload: bytes) -> int | None:
    """The sender's own time in a msgpack wire message, if it is a map that carries one.

    Reads only the top-level keys, skipping values (elements) without building them.
    """
    unpacker = msgpack.Unpacker(raw=False)
    found: dict[str, int] = {}
    try:
        unpacker.feed(payload)
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if isinstance(key, str) and key in _SENDER_TIME_FIELDS:
                value = unpacker.unpack()
                if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**64:
                    found[key] = value
                    if key == _SENDER_TIME_FIELDS[0]:
                        break
            else:
                unpacker.skip()
    except (ValueError, TypeError, msgpack.UnpackException):  # not msgpack, not a map, cut short
        pass
    return next((found[name] for name in _SENDER_TIME_FIELDS if name in found), None)
