"""Compiled fast path for decoding trip batches, the hottest message of the ingest path.

Edge module, used by ``egcvmap_stream.codec.decode_trip_batch``. One numba-compiled pass
reads a trip batch's msgpack bytes as any conforming encoder may write them: keys in any
order, short or long map/array/string headers, coordinates and scores as float64,
float32 or integers, optional fields absent or nil. It checks every rule of the contract
on the way (required fields, each key once, element and point counts, coordinate and
score ranges, a crosswalk ring's closing point and its three distinct points), writes all
points into one array, and leaves the string fields to Python (their patterns).

At anything it does not take (an unknown field, a value of the wrong type or out of
range, an extension, truncated or trailing bytes) it steps aside (None) and the codec
decodes the payload the general way, which accepts what is valid and names the exact
error otherwise. So it never accepts what the general path rejects, and what it accepts
equals the general path's result, bit for bit; the tests check both on fuzzed payloads
and on other encoders' layouts. :func:`warm_up` compiles it (or loads it from the cache).
"""

from __future__ import annotations

import re
from itertools import repeat
from typing import Any

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic
from numpy.typing import NDArray

from egcvmap_stream.domain import Condition, ElementClass, TripBatch
from egcvmap_stream.limits import (
    ID_PATTERN,
    MAX_ABS_LAT,
    MAX_ABS_LON,
    MAX_COVERAGE_POINTS,
    MAX_ELEMENTS,
    MAX_PAYLOAD_BYTES,
    MAX_POINTS,
    new_elements,
    new_trip_batch,
)

_SCHEMA = b"egcvmap.trip_batch/1"
_ID_RE = re.compile(ID_PATTERN.encode("ascii"))
_TILE_RE = re.compile(rb"[0-3]{19}")
#: Element classes in the order of their codes in the compiled pass.
_CLASSES = tuple(ElementClass)
_CONDITION_BY_BYTES = {c.value.encode(): c for c in Condition}
U8 = NDArray[np.uint8]

# Top-level keys, in the order of their bits in the compiled pass's ``seen`` mask.
_KEYS = (b"schema", b"vehicle_id", b"trip_id", b"tile", b"captured_at_ns", b"elements", b"condition",
         b"coverage", b"sent_at_ns")
_REQUIRED = 0b111111  # schema .. elements
_KEY_BYTES = np.frombuffer(b"".join(_KEYS), np.uint8)
_KEY_STARTS = np.array([0, *np.cumsum([len(k) for k in _KEYS])], dtype=np.int64)
_ELEMENT_KEYS = (b"cls", b"points", b"score")
_ELEMENT_KEY_BYTES = np.frombuffer(b"".join(_ELEMENT_KEYS), np.uint8)
_ELEMENT_KEY_STARTS = np.array([0, *np.cumsum([len(k) for k in _ELEMENT_KEYS])], dtype=np.int64)
_CLASS_BYTES = np.frombuffer(b"".join(c.value.encode() for c in _CLASSES), np.uint8)
_CLASS_STARTS = np.array([0, *np.cumsum([len(c.value.encode()) for c in _CLASSES])], dtype=np.int64)
_CROSSWALK_CODE = _CLASSES.index(ElementClass.CROSSWALK)

#: ``fields`` slots of the compiled pass: string spans (start, length; -1: absent or nil),
#: integers (-1: absent or nil), the coverage run and the counts.
(_SCHEMA_AT, _SCHEMA_LEN, _VEHICLE_AT, _VEHICLE_LEN, _TRIP_AT, _TRIP_LEN, _TILE_AT, _TILE_LEN,
 _CONDITION_AT, _CONDITION_LEN, _CAPTURED, _SENT, _COVERAGE_AT, _COVERAGE_LEN, _N_ELEMENTS,
 _N_POINTS) = range(16)
_N_FIELDS = 16
#: ``elements`` columns: class code, first point row, point count (a ring without its
#: repeated closing point), whether a score was given.
_E_CLASS, _E_START, _E_COUNT, _E_SCORED = range(4)

_UNUSUAL = -1  # a position: the pass steps aside
#: Bytes widen to int64 (not to uint64, which mixed with int64 would make floats); typed
#: ``Any`` for the type checker, which does not see numba's integer types.
_int64: Any = np.int64


# Big-endian reads written out, no loops: LLVM inlines and folds them (a loop over a
# variable size is an out-of-line call in the hot path).
@numba.njit(cache=True, nogil=True)
def _u16(data: U8, pos: int) -> int:
    return (_int64(data[pos]) << 8) | _int64(data[pos + 1])


@numba.njit(cache=True, nogil=True)
def _u32(data: U8, pos: int) -> int:
    return (_u16(data, pos) << 16) | _u16(data, pos + 2)


@numba.njit(cache=True, nogil=True)
def _u64(data: U8, pos: int) -> int:
    """The 8 bytes as an int64 (two's complement: the top bit set gives a negative)."""
    return (_u32(data, pos) << 32) | _u32(data, pos + 4)


@numba.njit(cache=True, nogil=True)
def _integer(data: U8, pos: int, tag: int) -> tuple[int, int, bool]:
    """``(value, position after, ok)`` of a msgpack integer up to 32 bits wide, or a non-negative
    one of 64 bits; not ok for any other tag or truncated bytes."""
    n = len(data)
    if tag <= 0x7F:
        return tag, pos + 1, True
    if tag >= 0xE0:
        return tag - 0x100, pos + 1, True
    if tag == 0xCC and pos + 2 <= n:
        return _int64(data[pos + 1]), pos + 2, True
    if tag == 0xCD and pos + 3 <= n:
        return _u16(data, pos + 1), pos + 3, True
    if tag == 0xCE and pos + 5 <= n:
        return _u32(data, pos + 1), pos + 5, True
    if tag == 0xD0 and pos + 2 <= n:
        raw = _int64(data[pos + 1])
        return raw - 0x100 if raw >= 0x80 else raw, pos + 2, True
    if tag == 0xD1 and pos + 3 <= n:
        raw = _u16(data, pos + 1)
        return raw - 0x10000 if raw >= 0x8000 else raw, pos + 3, True
    if tag == 0xD2 and pos + 5 <= n:
        raw = _u32(data, pos + 1)
        return raw - 0x100000000 if raw >= 0x80000000 else raw, pos + 5, True
    if (tag == 0xCF or tag == 0xD3) and pos + 9 <= n:
        raw = _u64(data, pos + 1)
        return raw, pos + 9, raw >= 0  # above int64 or negative: not ok
    return 0, pos, False


@numba.njit(cache=True, nogil=True)
def _length(data: U8, pos: int, fix_low: int, fix_high: int, tag16: int, tag32: int) -> tuple[int, int]:
    """``(count, position after the header)`` of a map or array header; position -1 when not one."""
    n = len(data)
    if pos >= n:
        return 0, _UNUSUAL
    b = _int64(data[pos])
    if fix_low <= b <= fix_high:
        return b - fix_low, pos + 1
    if b == tag16 and pos + 3 <= n:
        return _u16(data, pos + 1), pos + 3
    if b == tag32 and pos + 5 <= n:
        return _u32(data, pos + 1), pos + 5
    return 0, _UNUSUAL


@numba.njit(cache=True, nogil=True)
def _string(data: U8, pos: int) -> tuple[int, int, int]:
    """``(start, length, position after)`` of a string; position -1 when not a string."""
    n = len(data)
    if pos >= n:
        return 0, 0, _UNUSUAL
    b = _int64(data[pos])
    if 0xA0 <= b <= 0xBF:
        start, size = pos + 1, b - 0xA0
    elif b == 0xD9 and pos + 2 <= n:
        start, size = pos + 2, _int64(data[pos + 1])
    elif b == 0xDA and pos + 3 <= n:
        start, size = pos + 3, _u16(data, pos + 1)
    elif b == 0xDB and pos + 5 <= n:
        start, size = pos + 5, _u32(data, pos + 1)
    else:
        return 0, 0, _UNUSUAL
    if start + size > n:
        return 0, 0, _UNUSUAL
    return start, size, start + size


@numba.njit(cache=True, nogil=True)
def _which(data: U8, start: int, size: int, names: U8, starts: NDArray[np.int64]) -> int:
    """Index of the name ``data[start:start + size]`` among ``names``; -1 when none."""
    for k in range(len(starts) - 1):
        if starts[k + 1] - starts[k] != size:
            continue
        same = True
        for j in range(size):
            if data[start + j] != names[starts[k] + j]:
                same = False
                break
        if same:
            return k
    return -1


@numba.njit(cache=True, nogil=True)
def _counter(data: U8, pos: int) -> tuple[int, int]:
    """``(value, position after)`` of a non-negative int64; position -1 otherwise."""
    if pos >= len(data):
        return 0, _UNUSUAL
    value, after, ok = _integer(data, pos, _int64(data[pos]))
    return (value, after) if ok and value >= 0 else (0, _UNUSUAL)


def _bitcast(source: Any, target: Any) -> Any:
    """A compiled function giving the ``target`` float whose IEEE 754 bits are the ``source`` integer."""

    def typer(typingctx: Any, bits: Any) -> Any:
        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.bitcast(args[0], context.get_value_type(target))

        return target(source), codegen

    return intrinsic(typer)


_float64_of_bits: Any = _bitcast(types.int64, types.float64)
_float32_of_bits: Any = _bitcast(types.int32, types.float32)


@numba.njit(cache=True, nogil=True)
def _number(data: U8, pos: int) -> tuple[float, int]:
    """``(value, position after)`` of a float or an integer; position -1 otherwise (nil,
    booleans, anything else)."""
    n = len(data)
    if pos >= n:
        return 0.0, _UNUSUAL
    tag = _int64(data[pos])
    if tag == 0xCB and pos + 9 <= n:
        return _float64_of_bits(_u64(data, pos + 1)), pos + 9
    if tag == 0xCA and pos + 5 <= n:
        return np.float64(_float32_of_bits(np.int32(np.uint32(_u32(data, pos + 1))))), pos + 5
    value, after, ok = _integer(data, pos, tag)
    return (np.float64(value), after) if ok else (0.0, _UNUSUAL)


@numba.njit(cache=True, nogil=True)
def _points(data: U8, pos: int, coords: NDArray[np.float64], row: int, max_points: int, lon_limit: float,
            lat_limit: float) -> tuple[int, int]:
    """Read a point array into ``coords[row:]``: ``(points read, position after)``."""
    count, pos = _length(data, pos, 0x90, 0x9F, 0xDC, 0xDD)
    if pos < 0 or count < 2 or count > max_points or row + count > len(coords):
        return 0, _UNUSUAL
    n = len(data)
    for k in range(count):
        # The codec's layout, [float64, float64], read here without calls (a call per number
        # costs more than reading it); any other encoding goes through the general readers.
        if pos + 19 <= n and data[pos] == 0x92 and data[pos + 1] == 0xCB and data[pos + 10] == 0xCB:
            lon = _float64_of_bits(
                (_int64(data[pos + 2]) << 56) | (_int64(data[pos + 3]) << 48)
                | (_int64(data[pos + 4]) << 40) | (_int64(data[pos + 5]) << 32)
                | (_int64(data[pos + 6]) << 24) | (_int64(data[pos + 7]) << 16)
                | (_int64(data[pos + 8]) << 8) | _int64(data[pos + 9]))
            lat = _float64_of_bits(
                (_int64(data[pos + 11]) << 56) | (_int64(data[pos + 12]) << 48)
                | (_int64(data[pos + 13]) << 40) | (_int64(data[pos + 14]) << 32)
                | (_int64(data[pos + 15]) << 24) | (_int64(data[pos + 16]) << 16)
                | (_int64(data[pos + 17]) << 8) | _int64(data[pos + 18]))
            pos += 19
        else:
            size, pos = _length(data, pos, 0x90, 0x9F, 0xDC, 0xDD)
            if pos < 0 or size != 2:
                return 0, _UNUSUAL
            lon, pos = _number(data, pos)
            if pos < 0:
                return 0, _UNUSUAL
            lat, pos = _number(data, pos)
            if pos < 0:
                return 0, _UNUSUAL
        if not (abs(lon) <= lon_limit and abs(lat) <= lat_limit):
            return 0, _UNUSUAL
        coords[row + k, 0] = lon
        coords[row + k, 1] = lat
    return count, pos


@numba.njit(cache=True, nogil=True)
def _ring(coords: NDArray[np.float64], row: int, count: int) -> int:
    """Points a ring keeps (without a repeated closing one); -1 without three distinct ones."""
    kept = count
    if coords[row + count - 1, 0] == coords[row, 0] and coords[row + count - 1, 1] == coords[row, 1]:
        kept -= 1
    x0, y0 = coords[row, 0], coords[row, 1]
    second = -1
    for k in range(1, kept):
        x, y = coords[row + k, 0], coords[row + k, 1]
        if x == x0 and y == y0:
            continue
        if second < 0:
            second = k
        elif not (x == coords[row + second, 0] and y == coords[row + second, 1]):
            return kept if kept >= 3 else -1
    return -1


@numba.njit(cache=True, nogil=True)
def _element(data: U8, pos: int, coords: NDArray[np.float64], row: int, out: NDArray[np.int64],
             scores: NDArray[np.float64], e: int, element_keys: U8, element_key_starts: NDArray[np.int64],
             class_names: U8, class_starts: NDArray[np.int64], crosswalk: int, lon_limit: float,
             lat_limit: float, max_points: int) -> tuple[int, int]:
    """Element ``e``, a map of ``cls``, ``points`` and an optional ``score`` in any order:
    ``(points read, position after)``."""
    n_keys, pos = _length(data, pos, 0x80, 0x8F, 0xDE, 0xDF)
    if pos < 0:
        return 0, _UNUSUAL
    cls, seen, read = -1, 0, 0
    out[e, _E_SCORED] = 0
    for _ in range(n_keys):
        start, size, pos = _string(data, pos)
        if pos < 0:
            return 0, _UNUSUAL
        key = _which(data, start, size, element_keys, element_key_starts)
        if key < 0 or seen & (1 << key):
            return 0, _UNUSUAL
        seen |= 1 << key
        if key == 0:  # cls
            start, size, pos = _string(data, pos)
            if pos < 0:
                return 0, _UNUSUAL
            cls = _which(data, start, size, class_names, class_starts)
            if cls < 0:
                return 0, _UNUSUAL
        elif key == 1:  # points
            read, pos = _points(data, pos, coords, row, max_points, lon_limit, lat_limit)
            if pos < 0:
                return 0, _UNUSUAL
        elif pos < len(data) and data[pos] == 0xC0:  # score: nil
            pos += 1
        else:  # score
            score, pos = _number(data, pos)
            if pos < 0 or not 0.0 <= score <= 1.0:
                return 0, _UNUSUAL
            scores[e] = score
            out[e, _E_SCORED] = 1
    if cls < 0 or read == 0:
        return 0, _UNUSUAL
    kept = _ring(coords, row, read) if cls == crosswalk else read
    if kept < 0:
        return 0, _UNUSUAL
    out[e, _E_CLASS] = cls
    out[e, _E_START] = row
    out[e, _E_COUNT] = kept
    return read, pos


@numba.njit(cache=True, nogil=True)
def _scan(data: U8, keys: U8, key_starts: NDArray[np.int64], element_keys: U8,
          element_key_starts: NDArray[np.int64], class_names: U8, class_starts: NDArray[np.int64],
          crosswalk: int, lon_limit: float, lat_limit: float, max_elements: int, max_points: int,
          max_coverage_points: int
          ) -> tuple[bool, NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """``(taken, fields, elements, scores, coords)`` of a trip batch's bytes (see the slots above)."""
    fields = np.full(_N_FIELDS, -1, dtype=np.int64)
    coords = np.empty((len(data) // 3 + 1, 2))  # a point takes at least 3 bytes
    elements = np.zeros((0, 4), dtype=np.int64)
    scores = np.zeros(0)
    nothing = (False, fields, elements, scores, coords)
    n = len(data)
    n_fields, pos = _length(data, 0, 0x80, 0x8F, 0xDE, 0xDF)
    if pos < 0:
        return nothing
    seen, row = 0, 0
    for _ in range(n_fields):
        start, size, pos = _string(data, pos)
        if pos < 0:
            return nothing
        key = _which(data, start, size, keys, key_starts)
        if key < 0 or seen & (1 << key) or pos >= n:
            return nothing
        seen |= 1 << key
        nil = data[pos] == 0xC0
        if key <= 3:  # schema, vehicle_id, trip_id, tile
            start, size, pos = _string(data, pos)
            if pos < 0:
                return nothing
            fields[2 * key], fields[2 * key + 1] = start, size
        elif key == 4 or key == 8:  # captured_at_ns, sent_at_ns
            if key == 8 and nil:
                pos += 1
                continue
            value, pos = _counter(data, pos)
            if pos < 0:
                return nothing
            fields[_CAPTURED if key == 4 else _SENT] = value
        elif key == 6:  # condition
            if nil:
                pos += 1
                continue
            start, size, pos = _string(data, pos)
            if pos < 0:
                return nothing
            fields[_CONDITION_AT], fields[_CONDITION_LEN] = start, size
        elif key == 7:  # coverage
            if nil:
                pos += 1
                continue
            read, pos = _points(data, pos, coords, row, max_coverage_points, lon_limit, lat_limit)
            kept = _ring(coords, row, read) if pos >= 0 else -1
            if kept < 0:
                return nothing
            fields[_COVERAGE_AT], fields[_COVERAGE_LEN] = row, kept
            row += read
        else:  # elements
            count, pos = _length(data, pos, 0x90, 0x9F, 0xDC, 0xDD)
            if pos < 0 or count > max_elements:
                return nothing
            elements = np.zeros((count, 4), dtype=np.int64)
            scores = np.zeros(count)
            for e in range(count):
                read, pos = _element(data, pos, coords, row, elements, scores, e, element_keys,
                                     element_key_starts, class_names, class_starts, crosswalk, lon_limit,
                                     lat_limit, max_points)
                if pos < 0:
                    return nothing
                row += read
            fields[_N_ELEMENTS] = count
    if pos != n or seen & _REQUIRED != _REQUIRED:
        return nothing
    fields[_N_POINTS] = row
    return True, fields, elements, scores, coords


@numba.njit(cache=True, nogil=True)
def scan_compiled(data: U8) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """``(ints, floats)``: the fields and then the ``elements`` rows; the scores and then the
    points, exactly as many as read. Both empty when the pass steps aside. (One argument
    and two results to convert at the call: each costs a microsecond or so; the names and
    limits are compiled in as constants.)"""
    taken, fields, elements, scores, coords = _scan(
        data, _KEY_BYTES, _KEY_STARTS, _ELEMENT_KEY_BYTES, _ELEMENT_KEY_STARTS, _CLASS_BYTES, _CLASS_STARTS,
        _CROSSWALK_CODE, MAX_ABS_LON, MAX_ABS_LAT, MAX_ELEMENTS, MAX_POINTS, MAX_COVERAGE_POINTS)
    if not taken:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    n_elements, n_points = len(scores), fields[_N_POINTS]
    ints = np.empty(_N_FIELDS + 4 * n_elements, dtype=np.int64)
    ints[:_N_FIELDS] = fields
    ints[_N_FIELDS:] = elements.ravel()
    floats = np.empty(n_elements + 2 * n_points)
    floats[:n_elements] = scores
    floats[n_elements:] = coords[:n_points].ravel()
    return ints, floats


def scan_trip_batch(data: object) -> TripBatch | None:
    """The trip batch in ``data`` if the compiled pass takes it; None to use the general decoder."""
    if type(data) is not bytes or len(data) > MAX_PAYLOAD_BYTES:
        return None
    ints, floats = scan_compiled(np.frombuffer(data, np.uint8))
    if not len(ints):
        return None
    (schema_at, schema_len, vehicle_at, vehicle_len, trip_at, trip_len, tile_at, tile_len, condition_at,
     condition_len, captured_at_ns, sent_at_ns, coverage_at, coverage_len, n_elements, _
     ) = ints[:_N_FIELDS].tolist()
    vehicle_id = data[vehicle_at : vehicle_at + vehicle_len]
    trip_id = data[trip_at : trip_at + trip_len]
    tile = data[tile_at : tile_at + tile_len]
    if not (data[schema_at : schema_at + schema_len] == _SCHEMA and _ID_RE.fullmatch(vehicle_id)
            and _ID_RE.fullmatch(trip_id) and _TILE_RE.fullmatch(tile)):
        return None
    condition = Condition.UNKNOWN
    if condition_at >= 0:
        found_condition = _CONDITION_BY_BYTES.get(data[condition_at : condition_at + condition_len])
        if found_condition is None:
            return None
        condition = found_condition
    # One array holds every point of the batch; elements and coverage are views of it.
    points = floats[n_elements:].reshape(-1, 2)
    points.flags.writeable = False
    ring = None if coverage_at < 0 else points[coverage_at : coverage_at + coverage_len]
    elements: list[Any] = []
    if n_elements:
        classes, starts, counts, scored = ints[_N_FIELDS:].reshape(-1, 4).T.tolist()
        ends = list(map(int.__add__, starts, counts))
        views = list(map(points.__getitem__, map(slice, starts, ends)))
        score_list: list[float | None] = floats[:n_elements].tolist()
        if 0 in scored:
            score_list = [s if k else None for s, k in zip(score_list, scored, strict=True)]
        nones = list(repeat(None, n_elements))
        elements = new_elements(list(map(_CLASSES.__getitem__, classes)), views, score_list, nones, nones)
    return new_trip_batch(vehicle_id.decode(), trip_id.decode(), tile.decode(), captured_at_ns,
                          tuple(elements), condition, ring, None if sent_at_ns < 0 else sent_at_ns)


def warm_up() -> None:
    """Compile the pass (or load it from the cache), so the first trip batch pays nothing."""
    scan_trip_batch(b"\x80")
