"""What comes off the wire is escaped in logs, forbidden msgpack constructs are refused anywhere,
and a selector's version number is ASCII digits only."""

from __future__ import annotations

import logging

import msgpack
import pytest
from road_trips import BEFORE, TILE, road_batch

from egcvmap_stream import codec
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.limits import MAX_INT64, parse_version_text, printable
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox

BATCH = road_batch(TILE, BEFORE, 0)


def _with(**extra: object) -> bytes:
    message = msgpack.unpackb(codec.encode_trip_batch(BATCH))
    message.update(extra)
    return msgpack.packb(message)


@pytest.mark.parametrize("ext", [msgpack.ExtType(5, b""), msgpack.ExtType(0, b""), msgpack.ExtType(7, b"ab")])
def test_extension_types_are_refused_also_inside_unknown_fields(ext: msgpack.ExtType) -> None:
    for payload in (_with(padding=ext), _with(padding={"deep": [1, ext]})):
        with pytest.raises(InvalidMessage, match=r"payload: .*ext") as caught:
            codec.decode_trip_batch(payload)
        assert caught.value.reason == "invalid_message"
    report = msgpack.unpackb(codec.encode_error_report(
        codec.decode_error_report(codec.encode_error_report(_report()))))
    report["x"] = msgpack.ExtType(1, b"")
    with pytest.raises(InvalidMessage, match="extension type 1"):
        codec.decode_error_report(msgpack.packb(report))


def _report() -> codec.ErrorReport:
    from egcvmap_stream.domain import ErrorReport

    return ErrorReport("egcvmap/v1/trips/x", "invalid_key", "", 0)


def _duplicated(payload: bytes, key: bytes) -> bytes:
    """``payload`` (a map written with a fixmap header) with ``key`` written twice: the map's
    count goes up by one and the first key/value pair starting with ``key`` is repeated."""
    at = payload.index(key)
    value_end = len(msgpack.packb(msgpack.unpackb(payload)[key[1:].decode()]))
    pair = payload[at: at + len(key) + value_end]
    assert 0x80 <= payload[0] < 0x8F
    return bytes([payload[0] + 1]) + payload[1:at] + pair + payload[at:]


def test_a_map_repeating_a_key_is_refused_at_any_level() -> None:
    payload = codec.encode_trip_batch(BATCH)
    twice = _duplicated(payload, b"\xa7trip_id")
    assert len(msgpack.unpackb(twice)) == len(msgpack.unpackb(payload))  # the last one would win
    with pytest.raises(InvalidMessage, match="map key 'trip_id' appears more than once"):
        codec.decode_trip_batch(twice)
    nested = _with(padding=msgpack.packb({"a": 1})).replace(b"\x81\xa1a\x01", b"\x82\xa1a\x01\xa1a\x02")
    with pytest.raises(InvalidMessage):
        codec.decode_trip_batch(nested)
    message = msgpack.unpackb(payload)
    message["elements"][0] = {"cls": "lane_divider", "points": message["elements"][0]["points"]}
    element = msgpack.packb(message)
    with pytest.raises(InvalidMessage, match="map key 'cls' appears more than once"):
        codec.decode_trip_batch(element.replace(b"\x82\xa3cls\xaclane_divider",
                                                b"\x83\xa3cls\xaclane_divider\xa3cls\xa9stop_line", 1))


@pytest.mark.parametrize("text", ["²", "𝟎", "٣", "1²", "", "-1", "+1", " 1", "1 ", "0x1", "1" * 20,
                                  "9" * 4301, str(MAX_INT64 + 1)])
def test_a_version_number_takes_ascii_digits_only(text: str) -> None:
    with pytest.raises(InvalidMessage, match=r"since: .*not a version number") as caught:
        parse_version_text(text, "since")
    assert len(str(caught.value)) < 200


def test_version_numbers_in_ascii_are_read() -> None:
    texts = ("0", "7", "0012", str(MAX_INT64))
    assert [parse_version_text(t, "since") for t in texts] == [0, 7, 12, MAX_INT64]


def test_printable_escapes_control_characters_and_bounds_the_length() -> None:
    assert printable("egcvmap/v1/trips/a") == "egcvmap/v1/trips/a"
    forged = "x\nCRITICAL forged line\x1b[31m"
    assert printable(forged) == "x\\nCRITICAL forged line\\x1b[31m"
    assert len(printable("a\n" * 1000, 100)) <= 103


def test_a_key_with_a_newline_and_ansi_escapes_is_logged_on_one_escaped_line(caplog) -> None:
    outbox, sent = list_outbox()
    loop = WorkerLoop(WorkerConfig("log-1", metrics_interval_s=0), UpdaterConfig(), ClassicalFuser(), outbox,
                      clock=FakeClock(BATCH.captured_at_ns), inline_fusion=True)
    key = trips_key(TILE)[:-3] + "\nCRITICAL root: forged\x1b[2J"
    with caplog.at_level(logging.WARNING, logger="egcvmap_stream.worker.loop"):
        loop.offer(Received(key, codec.encode_trip_batch(BATCH), None, 0))
        loop.step()
    messages = [r.getMessage() for r in caplog.records]
    assert messages and all("\n" not in m and "\x1b" not in m for m in messages)
    assert any("\\nCRITICAL root: forged\\x1b[2J" in m for m in messages)
    assert [kind for _, _, kind in sent] == [MessageKind.ERROR_REPORT]
