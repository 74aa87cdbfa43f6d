"""msgpack wire codec: domain values <-> bytes, validated like ``schemas/`` says.

Edge module. Decoding checks everything the JSON Schemas say, with the same limits
(``egcvmap_stream.limits``), plus rules a schema cannot express (distinct ring points,
unique element ids, version order, integers for times); any bad input raises
``InvalidMessage`` naming the field path and the reason, e.g.
``elements[3].points[7]: latitude 91.2 out of range [-85.05112878, 85.05112878]``.
Unknown fields are ignored (forward compatibility). Encoders check the domain values
they are given, so they never emit a message that the decoders reject.

General decoding unpacks the message and checks it field by field, its element lists
vectorised (``limits.elements_fast``: all points converted and range-checked in one
numpy pass; only when that pass finds anything unusual are the points walked one by
one, which yields the exact error or accepts, e.g. integers). Trip batches, decoded for
every trip a worker receives, have one fast path before it: ``trip_scan``'s compiled pass
reads valid ones straight from the bytes, in any conforming encoder's layout.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import accumulate
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from egcvmap_stream.domain import (
    Condition,
    ElementClass,
    ErrorReport,
    FloatArray,
    MapElement,
    TileDiff,
    TileUpdate,
    TripBatch,
)
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.limits import (
    CONTENT_HASH_RE,
    ELEMENT_ID_RE,
    FUSER_RE,
    ID_RE,
    MAX_COVERAGE_POINTS,
    MAX_DETAIL_LENGTH,
    MAX_ELEMENTS,
    MAX_INT64,
    MAX_KEY_LENGTH,
    MAX_PAYLOAD_BYTES,
    MAX_POINTS,
    MAX_TRIP_IDS,
    MODEL_ID_RE,
    UNPACK_MAX_ARRAY_LEN,
    UNPACK_MAX_BIN_LEN,
    UNPACK_MAX_EXT_LEN,
    UNPACK_MAX_MAP_LEN,
    UNPACK_MAX_STR_LEN,
    check_counter,
    check_elements,
    check_id_list,
    check_score,
    check_string,
    check_text,
    check_trip_elements,
    check_unique_ids,
    first_bad_coordinate,
    ids_of,
    kind_name,
    point_count,
    require,
)
from egcvmap_stream.protocol import IngestStatus, MessageKind, Reason
from egcvmap_stream.tiles import validate_tile
from egcvmap_stream.trip_scan import scan_trip_batch

#: Message kind -> the ``schema`` constant its messages carry.
SCHEMA_NAMES: dict[MessageKind, str] = {
    MessageKind.TRIP_BATCH: "egcvmap.trip_batch/1",
    MessageKind.TILE_UPDATE: "egcvmap.tile_update/1",
    MessageKind.TILE_DIFF: "egcvmap.tile_diff/1",
    MessageKind.ERROR_REPORT: "egcvmap.error_report/1",
    MessageKind.INGEST_REPLY: "egcvmap.ingest_reply/1",
}
SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"


@dataclass(frozen=True, slots=True)
class IngestReply:
    """Reply of the ingest queryable; ``reason`` is an error-report code, None when accepted."""

    status: IngestStatus
    reason: str | None
    detail: str


_CONDITION_BY_NAME = {c.value: c for c in Condition}
_REASONS = frozenset(Reason)
_REASON_NAMES = [r.value for r in Reason]


class _Forbidden(ValueError):
    """A msgpack construct the contract forbids anywhere, unknown fields included."""


def _no_extension(code: int, data: bytes) -> object:
    raise _Forbidden(f"msgpack extension type {code} ({len(data)} bytes) is not allowed")


def _unique_keys(pairs: Sequence[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):  # which value would win is not for the receiver to guess
        seen: set[Any] = set()
        for key, _ in pairs:
            if key in seen:
                raise _Forbidden(f"map key {key!r:.40} appears more than once")
            seen.add(key)
    return out


_UNPACK_OPTIONS: dict[str, Any] = dict(
    raw=False,
    strict_map_key=True,
    use_list=False,
    max_str_len=UNPACK_MAX_STR_LEN,
    max_bin_len=UNPACK_MAX_BIN_LEN,
    max_array_len=UNPACK_MAX_ARRAY_LEN,
    max_map_len=UNPACK_MAX_MAP_LEN,
    max_ext_len=UNPACK_MAX_EXT_LEN,
    ext_hook=_no_extension,
    object_pairs_hook=_unique_keys,
)
_UNPACK_ERRORS = (ValueError, TypeError, msgpack.UnpackException)


def _content_hash(value: object) -> str:
    return check_string(value, "content_hash", CONTENT_HASH_RE, "a SHA-256 hex digest")


# ---------------------------------------------------------------------------- decoding


def _unpack(payload: bytes, kind: MessageKind) -> dict[str, Any]:
    try:
        size = memoryview(payload).nbytes
    except TypeError:
        raise InvalidMessage("payload", f"payload must be bytes, got {type(payload).__name__}") from None
    if size > MAX_PAYLOAD_BYTES:
        raise InvalidMessage("payload", f"{size} bytes exceeds {MAX_PAYLOAD_BYTES}",
                             reason=Reason.PAYLOAD_TOO_LARGE)
    try:
        message = msgpack.unpackb(payload, **_UNPACK_OPTIONS)
    except msgpack.ExtraData:
        raise InvalidMessage("payload", "trailing bytes after the message") from None
    except _Forbidden as exc:
        raise InvalidMessage("payload", str(exc)) from None
    except _UNPACK_ERRORS as exc:
        raise InvalidMessage("payload", f"not a valid msgpack message ({type(exc).__name__}: {exc!s:.200})"
                             ) from None
    if type(message) is not dict:
        raise InvalidMessage("payload", f"expected a map, got {kind_name(message)}")
    schema = require(message, "schema")
    if schema != SCHEMA_NAMES[kind]:
        raise InvalidMessage("schema", f"expected {SCHEMA_NAMES[kind]!r}, got {schema!r:.80}")
    return message


def decode_trip_batch(payload: bytes) -> TripBatch:
    """A trip batch: the compiled fast path when it applies, else the general decoder."""
    return decode_trip_batch_plain(payload)[0]


def decode_trip_batch_plain(payload: bytes) -> tuple[TripBatch, bool]:
    """A trip batch, and whether its payload is *plain*: the fast path read it, so it holds
    the contract's fields only, each once (nothing a sender added), and decodes to the batch
    again; its numbers may be encoded as another conforming encoder writes them."""
    batch = scan_trip_batch(payload)
    return (batch, True) if batch is not None else (_decode_trip_batch(payload), False)


def _decode_trip_batch(payload: bytes) -> TripBatch:
    m = _unpack(payload, MessageKind.TRIP_BATCH)
    vehicle_id = check_string(require(m, "vehicle_id"), "vehicle_id", ID_RE, "an id")
    trip_id = check_string(require(m, "trip_id"), "trip_id", ID_RE, "an id")
    tile = validate_tile(require(m, "tile"), "tile")
    captured_at_ns = check_counter(require(m, "captured_at_ns"), "captured_at_ns")
    elements, coverage = check_trip_elements(m)
    raw_condition = m.get("condition")
    condition = Condition.UNKNOWN
    if raw_condition is not None:
        found = _CONDITION_BY_NAME.get(raw_condition) if type(raw_condition) is str else None
        if found is None:
            raise InvalidMessage("condition", f"unknown condition {raw_condition!r:.40}, expected one of "
                                 f"{sorted(_CONDITION_BY_NAME)}")
        condition = found
    raw_sent = m.get("sent_at_ns")
    sent_at_ns = None if raw_sent is None else check_counter(raw_sent, "sent_at_ns")
    return TripBatch(vehicle_id, trip_id, tile, captured_at_ns, elements, condition, coverage, sent_at_ns)


def decode_tile_update(payload: bytes) -> TileUpdate:
    m = _unpack(payload, MessageKind.TILE_UPDATE)
    tile = validate_tile(require(m, "tile"), "tile")
    version = check_counter(require(m, "version"), "version")
    raw_parent = require(m, "parent_version")
    parent_version = None if raw_parent is None else check_counter(raw_parent, "parent_version")
    if parent_version is not None and parent_version >= version:
        raise InvalidMessage("parent_version", f"{parent_version} is not below version {version}")
    created_at_ns = check_counter(require(m, "created_at_ns"), "created_at_ns")
    trip_ids = check_id_list(require(m, "trip_ids"), "trip_ids", ID_RE, MAX_TRIP_IDS, "an id")
    fuser = check_string(require(m, "fuser"), "fuser", FUSER_RE, "a fuser name")
    model_id = check_string(require(m, "model_id"), "model_id", MODEL_ID_RE, "a model id")
    content_hash = _content_hash(require(m, "content_hash"))
    elements = check_elements(m, "elements", map_element=True)
    check_unique_ids([("elements", ids_of(elements))])
    return TileUpdate(tile, version, parent_version, created_at_ns, trip_ids, fuser, model_id,
                      content_hash, elements, _lease_epoch(m))


def decode_tile_diff(payload: bytes) -> TileDiff:
    m = _unpack(payload, MessageKind.TILE_DIFF)
    tile = validate_tile(require(m, "tile"), "tile")
    from_version = check_counter(require(m, "from_version"), "from_version")
    to_version = check_counter(require(m, "to_version"), "to_version")
    if to_version <= from_version:
        raise InvalidMessage("to_version", f"{to_version} is not above from_version {from_version}")
    created_at_ns = check_counter(require(m, "created_at_ns"), "created_at_ns")
    added = check_elements(m, "added", map_element=True)
    removed = check_id_list(require(m, "removed"), "removed", ELEMENT_ID_RE, MAX_ELEMENTS,
                            "an element id")
    modified = check_elements(m, "modified", map_element=True)
    check_unique_ids([("added", ids_of(added)), ("modified", ids_of(modified)), ("removed", removed)])
    content_hash = _content_hash(require(m, "content_hash"))
    trip_ids = check_id_list(require(m, "trip_ids"), "trip_ids", ID_RE, MAX_TRIP_IDS, "an id")
    return TileDiff(tile, from_version, to_version, created_at_ns, added, removed, modified, content_hash,
                    trip_ids, _lease_epoch(m))


def _lease_epoch(m: dict[str, Any]) -> int | None:
    raw = m.get("lease_epoch")
    return None if raw is None else check_counter(raw, "lease_epoch")


def _reason(value: object, path: str) -> Reason:
    if not isinstance(value, str) or value not in _REASONS:
        raise InvalidMessage(path, f"unknown reason code {value!r:.40}"
                             f", expected one of {_REASON_NAMES}")
    return Reason(value)


def _optional_id(value: object, path: str) -> str | None:
    return None if value is None else check_string(value, path, ID_RE, "an id")


def decode_error_report(payload: bytes) -> ErrorReport:
    m = _unpack(payload, MessageKind.ERROR_REPORT)
    return ErrorReport(
        key=check_text(require(m, "key"), "key", MAX_KEY_LENGTH, min_length=1),
        reason=_reason(require(m, "reason"), "reason"),
        detail=check_text(require(m, "detail"), "detail", MAX_DETAIL_LENGTH),
        received_at_ns=check_counter(require(m, "received_at_ns"), "received_at_ns"),
        vehicle_id=_optional_id(m.get("vehicle_id"), "vehicle_id"),
        trip_id=_optional_id(m.get("trip_id"), "trip_id"),
        count=_report_count(m.get("count", 1)),
    )


def _report_count(value: object) -> int:
    count = check_counter(value, "count")
    if count < 1:
        raise InvalidMessage("count", "a report stands for at least 1 payload")
    return count


def decode_ingest_reply(payload: bytes) -> IngestReply:
    m = _unpack(payload, MessageKind.INGEST_REPLY)
    raw_status = require(m, "status")
    try:
        status = IngestStatus(raw_status)
    except (ValueError, TypeError):
        raise InvalidMessage("status", f"unknown status {raw_status!r:.40}, expected one of "
                             f"{[s.value for s in IngestStatus]}") from None
    raw_reason = require(m, "reason")
    if raw_reason is None and status is IngestStatus.REJECTED:
        raise InvalidMessage("reason", "a rejected reply needs a reason code")
    reason = None if raw_reason is None else _reason(raw_reason, "reason")
    detail = check_text(require(m, "detail"), "detail", MAX_DETAIL_LENGTH)
    return IngestReply(status, reason, detail)


# ---------------------------------------------------------------------------- encoding


def _int_out(value: object, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidMessage(path, f"expected an integer, got {type(value).__name__}")
    return check_counter(int(value), path)


def _score_out(value: object, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidMessage(path, f"expected a number, got {type(value).__name__}")
    return check_score(float(value), path)


def _points_out(
    points: FloatArray, path: str, closed: bool, max_points: int, in_range: bool = False
) -> list[list[float]]:
    """``points`` as lists for packing, checked; ``in_range``: coordinates already checked."""
    if len(points) > max_points:
        raise InvalidMessage(path, f"{len(points)} points, at most {max_points}")
    bad = None if in_range else first_bad_coordinate(points, path)
    if bad is not None:
        raise bad
    out: list[list[float]] = points.tolist()
    point_count(out, path, closed)
    return out


def _elements_out(elements: Sequence[MapElement], key: str, map_element: bool) -> list[dict[str, Any]]:
    if len(elements) > MAX_ELEMENTS:
        raise InvalidMessage(key, f"{len(elements)} items, at most {MAX_ELEMENTS}")
    for i, e in enumerate(elements):
        if not isinstance(e, MapElement) or not isinstance(e.cls, ElementClass):
            raise InvalidMessage(f"{key}[{i}]", f"expected a MapElement with an ElementClass, got "
                                 f"{type(e).__name__}")
    if not elements:
        return []
    # One range check and one conversion to lists over all points; a failure is looked
    # for element by element.
    everything = np.concatenate([e.points for e in elements])
    in_range = first_bad_coordinate(everything, key) is None
    lists = everything.tolist()
    ends = list(accumulate(len(e.points) for e in elements))
    return [
        _element_out(e, lists[end - len(e.points) : end], key, i, map_element, in_range)
        for i, (e, end) in enumerate(zip(elements, ends, strict=True))
    ]


def _element_out(
    e: MapElement, points: list[list[float]], key: str, i: int, map_element: bool, in_range: bool
) -> dict[str, Any]:
    """One element for packing (``points``: its points as lists): plain values pass a quick
    test, others the checks with paths."""
    score, element_id, support = e.score, e.element_id, e.support
    if not (
        in_range
        and (2 if not e.cls.is_closed else 3) <= len(points) <= MAX_POINTS
        and (not e.cls.is_closed or _plain_ring(points))
        and ((type(score) is float and 0.0 <= score <= 1.0) or (score is None and not map_element))
        and (not map_element or (type(element_id) is str and ELEMENT_ID_RE.fullmatch(element_id) is not None
                                 and type(support) is int and 0 <= support <= MAX_INT64))
    ):
        path = f"{key}[{i}]"
        points = _points_out(e.points, f"{path}.points", e.cls.is_closed, MAX_POINTS, in_range)
        if map_element:
            element_id = check_string(element_id, f"{path}.id", ELEMENT_ID_RE, "an element id")
            support = _int_out(support, f"{path}.support")
        if map_element or score is not None:
            score = _score_out(score, f"{path}.score")
    if map_element:
        return {"id": element_id, "cls": e.cls.value, "score": score, "support": support, "points": points}
    if score is None:
        return {"cls": e.cls.value, "points": points}
    return {"cls": e.cls.value, "score": score, "points": points}


def _plain_ring(points: list[list[float]]) -> bool:
    """Three distinct leading points and no repeated closing point (else: the full check)."""
    p0, p1, p2 = points[0], points[1], points[2]
    return p0 != p1 and p2 != p0 and p2 != p1 and points[-1] != p0


def _ids_out(ids: Sequence[str], path: str, pattern: Any, max_items: int, what: str) -> list[str]:
    if len(ids) > max_items:
        raise InvalidMessage(path, f"{len(ids)} items, at most {max_items}")
    return [check_string(v, f"{path}[{i}]", pattern, what) for i, v in enumerate(ids)]


def _text_out(value: object, path: str, max_length: int, min_length: int = 0) -> str:
    if type(value) is not str:
        raise InvalidMessage(path, f"expected a string, got {type(value).__name__}")
    return check_text(value[:max_length], path, max_length, min_length)


def _pack(message: dict[str, Any]) -> bytes:
    payload: bytes = msgpack.packb(message, use_bin_type=True)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InvalidMessage("payload", f"{len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}",
                             reason=Reason.PAYLOAD_TOO_LARGE)
    return payload


def encode_trip_batch(batch: TripBatch) -> bytes:
    if not isinstance(batch.condition, Condition):
        raise InvalidMessage("condition", f"expected a Condition, got {type(batch.condition).__name__}")
    message: dict[str, Any] = {
        "schema": SCHEMA_NAMES[MessageKind.TRIP_BATCH],
        "vehicle_id": check_string(batch.vehicle_id, "vehicle_id", ID_RE, "an id"),
        "trip_id": check_string(batch.trip_id, "trip_id", ID_RE, "an id"),
        "tile": validate_tile(batch.tile, "tile"),
        "captured_at_ns": _int_out(batch.captured_at_ns, "captured_at_ns"),
        "condition": batch.condition.value,
    }
    if batch.sent_at_ns is not None:
        message["sent_at_ns"] = _int_out(batch.sent_at_ns, "sent_at_ns")
    if batch.coverage is not None:
        message["coverage"] = _points_out(batch.coverage, "coverage", True, MAX_COVERAGE_POINTS)
    message["elements"] = _elements_out(batch.elements, "elements", map_element=False)
    return _pack(message)


def _version_pair(lower: int, upper: int, lower_path: str, upper_path: str) -> None:
    if lower >= upper:
        raise InvalidMessage(upper_path, f"{upper} is not above {lower_path} {lower}")


def encode_tile_update(update: TileUpdate) -> bytes:
    version = _int_out(update.version, "version")
    parent = None if update.parent_version is None else _int_out(update.parent_version, "parent_version")
    if parent is not None:
        _version_pair(parent, version, "parent_version", "version")
    elements = _elements_out(update.elements, "elements", map_element=True)
    check_unique_ids([("elements", [e["id"] for e in elements])])
    return _pack(_with_lease_epoch({
        "schema": SCHEMA_NAMES[MessageKind.TILE_UPDATE],
        "tile": validate_tile(update.tile, "tile"),
        "version": version,
        "parent_version": parent,
        "created_at_ns": _int_out(update.created_at_ns, "created_at_ns"),
        "trip_ids": _ids_out(update.trip_ids, "trip_ids", ID_RE, MAX_TRIP_IDS, "an id"),
        "fuser": check_string(update.fuser, "fuser", FUSER_RE, "a fuser name"),
        "model_id": check_string(update.model_id, "model_id", MODEL_ID_RE, "a model id"),
        "content_hash": _content_hash(update.content_hash),
        "elements": elements,
    }, update.lease_epoch))


def encode_tile_diff(diff: TileDiff) -> bytes:
    from_version = _int_out(diff.from_version, "from_version")
    to_version = _int_out(diff.to_version, "to_version")
    _version_pair(from_version, to_version, "from_version", "to_version")
    added = _elements_out(diff.added, "added", map_element=True)
    modified = _elements_out(diff.modified, "modified", map_element=True)
    removed = _ids_out(diff.removed, "removed", ELEMENT_ID_RE, MAX_ELEMENTS, "an element id")
    check_unique_ids([("added", [e["id"] for e in added]), ("modified", [e["id"] for e in modified]),
                 ("removed", removed)])
    return _pack(_with_lease_epoch({
        "schema": SCHEMA_NAMES[MessageKind.TILE_DIFF],
        "tile": validate_tile(diff.tile, "tile"),
        "from_version": from_version,
        "to_version": to_version,
        "created_at_ns": _int_out(diff.created_at_ns, "created_at_ns"),
        "added": added,
        "removed": removed,
        "modified": modified,
        "content_hash": _content_hash(diff.content_hash),
        "trip_ids": _ids_out(diff.trip_ids, "trip_ids", ID_RE, MAX_TRIP_IDS, "an id"),
    }, diff.lease_epoch))


def _with_lease_epoch(message: dict[str, Any], lease_epoch: int | None) -> dict[str, Any]:
    """``message`` with the optional ``lease_epoch`` last, omitted (the bytes as before) when None."""
    if lease_epoch is not None:
        message["lease_epoch"] = _int_out(lease_epoch, "lease_epoch")
    return message


def encode_error_report(report: ErrorReport) -> bytes:
    """Encode an error report; ``key`` and ``detail`` are cut to their maximum lengths."""
    message: dict[str, Any] = {
        "schema": SCHEMA_NAMES[MessageKind.ERROR_REPORT],
        "key": _text_out(report.key, "key", MAX_KEY_LENGTH, min_length=1),
        "reason": _reason(report.reason, "reason"),
        "detail": _text_out(report.detail, "detail", MAX_DETAIL_LENGTH),
        "received_at_ns": _int_out(report.received_at_ns, "received_at_ns"),
    }
    if report.vehicle_id is not None:
        message["vehicle_id"] = check_string(report.vehicle_id, "vehicle_id", ID_RE, "an id")
    if report.trip_id is not None:
        message["trip_id"] = check_string(report.trip_id, "trip_id", ID_RE, "an id")
    if report.count != 1:  # absent means one payload, as every report written before the field
        message["count"] = _report_count(report.count)
    return _pack(message)


def encode_ingest_reply(status: IngestStatus | str, reason: Reason | str | None, detail: str) -> bytes:
    """Encode an ingest reply; ``detail`` is cut to its maximum length."""
    try:
        checked = IngestStatus(status)
    except ValueError:
        raise InvalidMessage("status", f"unknown status {status!r:.40}") from None
    if reason is None and checked is IngestStatus.REJECTED:
        raise InvalidMessage("reason", "a rejected reply needs a reason code")
    return _pack({
        "schema": SCHEMA_NAMES[MessageKind.INGEST_REPLY],
        "status": checked.value,
        "reason": None if reason is None else _reason(reason, "reason"),
        "detail": _text_out(detail, "detail", MAX_DETAIL_LENGTH),
    })


# ---------------------------------------------------------------------------- other


def peek_identity(payload: bytes) -> tuple[str | None, str | None]:
    """Best-effort ``(vehicle_id, trip_id)`` of a possibly bad payload; never raises.

    Reads the top-level map key by key (so a truncated or partly invalid payload still
    yields the fields before the damage); returns only values that are valid ids.
    """
    found: dict[str, str] = {}
    try:
        unpacker = msgpack.Unpacker(max_buffer_size=MAX_PAYLOAD_BYTES, **_UNPACK_OPTIONS)
        unpacker.feed(bytes(memoryview(payload).cast("B")[:MAX_PAYLOAD_BYTES]))
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            value = unpacker.unpack()
            if key in ("vehicle_id", "trip_id") and type(value) is str and ID_RE.fullmatch(value):
                found[key] = value
                if len(found) == 2:
                    break
    except (ValueError, TypeError, BufferError, msgpack.UnpackException):
        pass
    return found.get("vehicle_id"), found.get("trip_id")


def peek_tile(payload: bytes) -> str | None:
    """The ``tile`` field of a message, read without decoding the rest; None if absent or bad."""
    try:
        unpacker = msgpack.Unpacker(max_buffer_size=MAX_PAYLOAD_BYTES, **_UNPACK_OPTIONS)
        unpacker.feed(payload)
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            value = unpacker.unpack()
            if key == "tile":
                return value if type(value) is str else None
    except (ValueError, TypeError, BufferError, msgpack.UnpackException):
        pass
    return None


@functools.cache
def schema_document(kind: MessageKind) -> bytes:
    """The JSON Schema file of message ``kind`` (a key of ``SCHEMA_NAMES``), as bytes."""
    if kind not in SCHEMA_NAMES:
        names = sorted(k.value for k in SCHEMA_NAMES)
        raise ValueError(f"unknown message kind {kind!r}, expected one of {names}")
    return (SCHEMA_DIR / f"{kind}.schema.json").read_bytes()
