"""Byte-level fast path for decoding trip batches, the hottest message of the ingest path.

Edge module, used by ``egcvmap_stream.codec.decode_trip_batch``. It reads a trip batch's
msgpack bytes directly instead of building a Python object per coordinate: an element's
points are a run of 19-byte records (``0x92`` fixarray(2), ``0xcb`` + big-endian lon,
``0xcb`` + big-endian lat), so one numpy pass over a structured view of all runs checks
every record's tags, reads the doubles and range-checks them.

It takes the common, fully valid case only: known keys, each once; short headers;
float64 coordinates and scores; no trailing bytes. At anything else (an unknown field,
an integer or integral coordinate, a value out of range or of another type, a long
header) it returns None and the codec decodes the payload the general way, which accepts
what is valid and names the exact error otherwise. So it never accepts what the general
path rejects, and what it accepts equals the general path's result; the tests check both
on fuzzed payloads.
"""

from __future__ import annotations

import re
import struct
from typing import Any

import numpy as np

from egcvmap_stream.domain import Condition, ElementClass, FloatArray, TripBatch
from egcvmap_stream.limits import (
    ID_PATTERN,
    MAX_ABS_LAT,
    MAX_ABS_LON,
    MAX_COVERAGE_POINTS,
    MAX_ELEMENTS,
    MAX_INT64,
    MAX_PAYLOAD_BYTES,
    MAX_POINTS,
    new_elements,
)

_SCHEMA = b"egcvmap.trip_batch/1"
_ID_RE = re.compile(ID_PATTERN.encode("ascii"))
_TILE_RE = re.compile(rb"[0-3]{19}")
_CLASS_BY_BYTES = {c.value.encode(): c for c in ElementClass}
_CONDITION_BY_BYTES = {c.value.encode(): c for c in Condition}
_UINT_SIZES = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}
#: One point on the wire: fixarray(2), float64 tag, lon, float64 tag, lat.
_RECORD = np.dtype([("array", "u1"), ("tag_x", "u1"), ("x", ">f8"), ("tag_y", "u1"), ("y", ">f8")])
_SIZE = _RECORD.itemsize  # 19
_VALUE = _SIZE - 2  # a record's bytes after its two leading tags: lon, tag, lat
_TAG_COLUMNS = np.array([0, 1, 10])
_TAGS = np.array([0x92, 0xCB, 0xCB], dtype=np.uint8)
_COORD_LIMITS = np.array([MAX_ABS_LON, MAX_ABS_LAT])
_double = struct.Struct(">d").unpack_from
_CROSSWALK = ElementClass.CROSSWALK

#: ``(records offset, point count, class, score)`` of one element.
Found = tuple[int, int, ElementClass, float | None]


def _layout(cls: ElementClass) -> bytes:
    name = cls.value.encode()
    return b"\x83\xa3cls" + bytes([0xA0 + len(name)]) + name + b"\xa5score\xcb"


#: An element as the codec writes it starts with one of these, up to its score's bytes;
#: keyed by their first 7 bytes (which tell the classes apart).
_LAYOUTS = {_layout(c)[:7]: (_layout(c), c) for c in ElementClass}
assert len(_LAYOUTS) == len(ElementClass)


class _Unusual(Exception):
    """Something this fast path does not take: the general decoder does."""


def scan_trip_batch(data: object) -> TripBatch | None:
    """The trip batch in ``data`` if it is plainly valid; None to use the general decoder."""
    if type(data) is not bytes or len(data) > MAX_PAYLOAD_BYTES:
        return None
    try:
        return _scan(data)
    except (_Unusual, IndexError, KeyError, ValueError, struct.error):
        return None


def _map_len(data: bytes, pos: int) -> tuple[int, int]:
    b = data[pos]
    if 0x80 <= b <= 0x8F:
        return b - 0x80, pos + 1
    raise _Unusual


def _array_len(data: bytes, pos: int) -> tuple[int, int]:
    b = data[pos]
    if 0x90 <= b <= 0x9F:
        return b - 0x90, pos + 1
    if b == 0xDC and pos + 3 <= len(data):
        return int.from_bytes(data[pos + 1 : pos + 3]), pos + 3
    raise _Unusual


def _str(data: bytes, pos: int) -> tuple[bytes, int]:
    """A short string's raw UTF-8 bytes (fixstr or str8)."""
    b = data[pos]
    if 0xA0 <= b <= 0xBF:
        start, end = pos + 1, pos + 1 + b - 0xA0
    elif b == 0xD9:
        start = pos + 2
        end = start + data[pos + 1]
    else:
        raise _Unusual
    if end > len(data):
        raise _Unusual
    return data[start:end], end


def _uint(data: bytes, pos: int) -> tuple[int, int]:
    b = data[pos]
    if b <= 0x7F:
        return b, pos + 1
    size = _UINT_SIZES.get(b)
    if size is None or pos + 1 + size > len(data):
        raise _Unusual
    return int.from_bytes(data[pos + 1 : pos + 1 + size]), pos + 1 + size


def _points(data: bytes, pos: int, max_points: int) -> tuple[int, int, int]:
    """``(records offset, count, end)`` of a point array, its records checked later."""
    n, start = _array_len(data, pos)
    end = start + _SIZE * n
    if not 2 <= n <= max_points or end > len(data):
        raise _Unusual
    return start, n, end


def _scan(data: bytes) -> TripBatch:
    fields: dict[bytes, Any] = {}
    found: list[Found] = []
    coverage: tuple[int, int] | None = None
    n_fields, pos = _map_len(data, 0)
    for _ in range(n_fields):
        key, pos = _str(data, pos)
        if key in fields:
            raise _Unusual
        fields[key] = None
        if key == b"elements":
            n_elements, pos = _array_len(data, pos)
            if n_elements > MAX_ELEMENTS:
                raise _Unusual
            for _ in range(n_elements):
                pos = _written_element(data, pos, found) or _element(data, pos, found)
        elif key == b"coverage":
            if data[pos] == 0xC0:
                pos += 1
            else:
                start, n, pos = _points(data, pos, MAX_COVERAGE_POINTS)
                coverage = (start, n)
        elif key == b"captured_at_ns" or key == b"sent_at_ns":
            if key == b"sent_at_ns" and data[pos] == 0xC0:
                pos += 1
            else:
                fields[key], pos = _uint(data, pos)
                if fields[key] > MAX_INT64:
                    raise _Unusual
        elif key == b"condition" and data[pos] == 0xC0:
            pos += 1
        elif key in (b"schema", b"vehicle_id", b"trip_id", b"tile", b"condition"):
            fields[key], pos = _str(data, pos)
        else:
            raise _Unusual
    if pos != len(data) or b"elements" not in fields or fields.get(b"schema") != _SCHEMA:
        raise _Unusual
    vehicle_id, trip_id, tile = fields[b"vehicle_id"], fields[b"trip_id"], fields[b"tile"]
    captured_at_ns = fields[b"captured_at_ns"]
    if captured_at_ns is None or not (
        _ID_RE.fullmatch(vehicle_id) and _ID_RE.fullmatch(trip_id) and _TILE_RE.fullmatch(tile)
    ):
        raise _Unusual
    raw_condition = fields.get(b"condition")
    condition = Condition.UNKNOWN if raw_condition is None else _CONDITION_BY_BYTES[raw_condition]
    starts, counts, classes, scores = zip(*found, strict=True) if found else ((), (), (), ())
    runs = list(zip(starts, counts, strict=True))
    coords = _coordinates(data, runs if coverage is None else [*runs, coverage])
    views = []
    offset = 0
    for start, n, cls, _ in found:
        views.append(coords[offset : offset + (_ring_length(data, start, n) if cls is _CROSSWALK else n)])
        offset += n
    ring = None if coverage is None else coords[offset : offset + _ring_length(data, *coverage)]
    nones = [None] * len(found)
    elements = new_elements(list(classes), views, list(scores), nones, nones)
    return TripBatch(vehicle_id.decode(), trip_id.decode(), tile.decode(), captured_at_ns, tuple(elements),
                     condition, ring, fields.get(b"sent_at_ns"))


def _written_element(data: bytes, pos: int, found: list[Found]) -> int:
    """An element laid out as the codec writes it (``cls``, ``score``, ``points``); the
    position after it, or 0 when it is laid out otherwise."""
    layout = _LAYOUTS.get(data[pos : pos + 7])
    if layout is None:
        return 0
    prefix, cls = layout
    at = pos + len(prefix)
    if not data.startswith(prefix, pos) or not data.startswith(b"\xa6points", at + 8):
        return 0
    score = _double(data, at)[0]
    if not 0.0 <= score <= 1.0:
        raise _Unusual
    header = data[at + 15]
    if 0x92 <= header <= 0x9F:  # fixarray
        n, start = header - 0x90, at + 16
    elif header == 0xDC:  # array16
        n, start = int.from_bytes(data[at + 16 : at + 18]), at + 18
    else:
        return 0
    end = start + _SIZE * n
    if not 2 <= n <= MAX_POINTS or end > len(data):
        raise _Unusual
    found.append((start, n, cls, score))
    return end


def _element(data: bytes, pos: int, found: list[Found]) -> int:
    """An element map with its keys in any order (``score`` optional)."""
    n_keys, pos = _map_len(data, pos)
    cls = score = run = None
    seen: set[bytes] = set()
    for _ in range(n_keys):
        name, pos = _str(data, pos)
        if name in seen:
            raise _Unusual
        seen.add(name)
        if name == b"points":
            start, n, pos = _points(data, pos, MAX_POINTS)
            run = (start, n)
        elif name == b"cls":
            raw, pos = _str(data, pos)
            cls = _CLASS_BY_BYTES[raw]
        elif name == b"score" and data[pos] == 0xC0:
            pos += 1
        elif name == b"score" and data[pos] == 0xCB:
            score = _double(data, pos + 1)[0]
            if not 0.0 <= score <= 1.0:
                raise _Unusual
            pos += 9
        else:
            raise _Unusual
    if cls is None or run is None:
        raise _Unusual
    found.append((run[0], run[1], cls, score))
    return pos


def _ring_length(data: bytes, start: int, n: int) -> int:
    """Points of a ring after dropping a repeated closing point; needs 3 distinct ones.

    Compares the records' value bytes, which is exact float equality here: zero, the one
    value with two encodings, is integral and never reaches this path.
    """
    at = start + 2  # record k's value bytes: data[at + 19 k : at + 19 k + 17]
    p0 = data[at : at + _VALUE]
    if data[at + _SIZE * (n - 1) : at + _SIZE * n - 2] == p0:
        n -= 1
    if n < 3:
        raise _Unusual
    p1, p2 = data[at + _SIZE : at + _SIZE + _VALUE], data[at + 2 * _SIZE : at + 2 * _SIZE + _VALUE]
    if (p0 == p1 or p2 in (p0, p1)) and len({data[at + _SIZE * k :][:_VALUE] for k in range(n)}) < 3:
        raise _Unusual
    return n


def _coordinates(data: bytes, runs: list[tuple[int, int]]) -> FloatArray:
    """The points of all ``runs`` as one read-only ``(P, 2)`` float64 array, if every
    record is a float64 pair in range and neither coordinate is integral."""
    buffer = b"".join([data[start : start + _SIZE * n] for start, n in runs])
    raw = np.frombuffer(buffer, np.uint8).reshape(-1, _SIZE)
    if not (raw[:, _TAG_COLUMNS] == _TAGS).all():
        raise _Unusual
    records = np.frombuffer(buffer, _RECORD)
    coords = np.empty((len(records), 2))
    coords[:, 0] = records["x"]
    coords[:, 1] = records["y"]
    if not (np.abs(coords) <= _COORD_LIMITS).all() or (np.trunc(coords) == coords).any():
        raise _Unusual
    coords.flags.writeable = False
    return coords
