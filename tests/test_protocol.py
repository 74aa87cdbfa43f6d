"""The wire vocabulary: each enum member is its wire string, byte for byte."""

from __future__ import annotations

import json

import msgpack

from egcvmap_stream import codec
from egcvmap_stream.domain import ErrorReport
from egcvmap_stream.protocol import TRANSIENT_REASONS, IngestStatus, MessageKind, Reason


def test_message_kinds_are_the_wire_strings() -> None:
    assert [k.value for k in MessageKind] == [
        "trip_batch", "tile_update", "tile_diff", "error_report", "ingest_reply", "worker_metrics"]
    assert MessageKind.TILE_UPDATE.encode() == b"tile_update"
    assert {str(k) for k in codec.SCHEMA_NAMES} == set(MessageKind) - {MessageKind.WORKER_METRICS}


def test_statuses_and_transient_reasons() -> None:
    assert [s.value for s in IngestStatus] == ["accepted", "duplicate", "rejected"]
    assert {"overloaded", "internal_error"} == TRANSIENT_REASONS


def test_an_enum_member_encodes_as_its_plain_string() -> None:
    as_enum = ErrorReport("egcvmap/v1/trips/a/b", Reason.STALE_TRIP, "old", 5, "v", "t")
    as_text = ErrorReport("egcvmap/v1/trips/a/b", "stale_trip", "old", 5, "v", "t")
    payload = codec.encode_error_report(as_enum)
    assert payload == codec.encode_error_report(as_text)
    assert msgpack.unpackb(payload)["reason"] == "stale_trip"
    assert json.dumps({"reason": Reason.STALE_TRIP}) == '{"reason": "stale_trip"}'
    assert f"{Reason.RATE_LIMITED}" == "rate_limited"


def test_decoded_codes_are_members() -> None:
    reply = codec.decode_ingest_reply(codec.encode_ingest_reply("rejected", "overloaded", "busy"))
    assert reply.status is IngestStatus.REJECTED and reply.reason is Reason.OVERLOADED
    report = codec.decode_error_report(codec.encode_error_report(
        ErrorReport("egcvmap/v1/trips/a/b", "rate_limited", "", 1)))
    assert report.reason is Reason.RATE_LIMITED
