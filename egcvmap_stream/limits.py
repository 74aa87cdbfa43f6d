"""The wire messages' documented maxima and formats, and the checks that enforce them.

Every number here also appears in the JSON Schema files under ``schemas/`` (``maxItems``,
``maxLength``, ``pattern``, ``minimum``/``maximum``); a test keeps the two in agreement.
The checks work on values as the codec's msgpack unpacker returns them (arrays as
tuples) and raise ``InvalidMessage`` naming the field path; element lists come out as
domain ``MapElement`` values. Edge module, used by ``egcvmap_stream.codec``.

Element lists are checked twice over when needed: ``elements_fast`` takes all elements
of a message in a few C-level passes and one numpy pass over every coordinate, and
gives up (None) at anything unusual; ``element_slow`` then walks each element and
produces the exact error, or accepts what the fast pass could not (integer
coordinates, say). The slow path is the reference; tests check the two agree. This is
the general decoder of every message, trip batches included (what ``trip_scan`` does
not take from the bytes).
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
import struct
from collections.abc import Sequence
from itertools import accumulate, chain, compress, count, repeat
from operator import is_
from typing import Any

import numpy as np

from egcvmap_stream.domain import Condition, ElementClass, FloatArray, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.tiles import MAX_MERCATOR_LAT

#: Largest accepted payload of any message, bytes (checked before decoding).
MAX_PAYLOAD_BYTES = 1 << 20
#: Elements per trip batch, per tile update, and per ``added``/``modified``/``removed`` of a diff.
MAX_ELEMENTS = 500
#: Points per element.
MAX_POINTS = 1000
#: Points of a trip batch's coverage ring.
MAX_COVERAGE_POINTS = 1000
#: Entries of ``trip_ids`` (the trips behind a tile version).
MAX_TRIP_IDS = 1000
#: ``vehicle_id``, ``trip_id`` and each ``trip_ids`` entry; safe as zenoh key chunks.
ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
#: Element ids in tile updates and diffs.
ELEMENT_ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
#: SHA-256, lowercase hex.
CONTENT_HASH_PATTERN = r"^[0-9a-f]{64}$"
#: ``fuser`` names and ``model_id`` values: printable ASCII.
MAX_FUSER_LENGTH = 64
FUSER_PATTERN = rf"^[ -~]{{1,{MAX_FUSER_LENGTH}}}$"
MAX_MODEL_ID_LENGTH = 128
MODEL_ID_PATTERN = rf"^[ -~]{{0,{MAX_MODEL_ID_LENGTH}}}$"
#: The key expression an error report is about (characters).
MAX_KEY_LENGTH = 256
#: Human-readable ``detail`` of error reports and ingest replies (characters).
MAX_DETAIL_LENGTH = 4096
#: Longitude and latitude ranges, degrees (latitude: the Web-Mercator limit).
MAX_ABS_LON = 180.0
MAX_ABS_LAT = MAX_MERCATOR_LAT
#: Times (ns since the Unix epoch), versions and supports are non-negative int64.
MAX_INT64 = (1 << 63) - 1
#: Scores are confidences in [0, 1].
MIN_SCORE = 0.0
MAX_SCORE = 1.0

#: Structural limits handed to the msgpack unpacker, so that a hostile payload cannot
#: make it allocate large structures: no array longer than the longest legal list, no
#: map with more keys than a message could plausibly carry (unknown keys included),
#: no string or binary over 64 KiB, no extension type payloads.
UNPACK_MAX_ARRAY_LEN = max(MAX_ELEMENTS, MAX_POINTS, MAX_COVERAGE_POINTS, MAX_TRIP_IDS)
UNPACK_MAX_MAP_LEN = 256
UNPACK_MAX_STR_LEN = 1 << 16
UNPACK_MAX_BIN_LEN = 1 << 16
UNPACK_MAX_EXT_LEN = 0

ID_RE = re.compile(ID_PATTERN)
ELEMENT_ID_RE = re.compile(ELEMENT_ID_PATTERN)
CONTENT_HASH_RE = re.compile(CONTENT_HASH_PATTERN)
FUSER_RE = re.compile(FUSER_PATTERN)
MODEL_ID_RE = re.compile(MODEL_ID_PATTERN)
CLASS_BY_NAME = {c.value: c for c in ElementClass}
_COORD_LIMITS = np.array([MAX_ABS_LON, MAX_ABS_LAT])
_COORD_LIMITS_COLUMN = _COORD_LIMITS[:, None].copy()
#: Sentinel for a missing map key.
MISSING: Any = object()


# ---------------------------------------------------------------------------- scalars


def kind_name(value: object) -> str:
    """The JSON Schema type name of a decoded value, for error messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (tuple, list)):
        return "array"
    if isinstance(value, dict):
        return "map"
    if isinstance(value, (bytes, bytearray)):
        return "binary"
    return type(value).__name__


def is_number(value: object) -> bool:
    t = type(value)
    return t is float or t is int


def require(message: dict[str, Any], key: str, prefix: str = "") -> Any:
    value = message.get(key, MISSING)
    if value is MISSING:
        raise InvalidMessage(prefix + key, "missing")
    return value


def check_string(value: object, path: str, pattern: re.Pattern[str], what: str) -> str:
    if type(value) is not str:
        raise InvalidMessage(path, f"expected a string ({what}), got {kind_name(value)}")
    if pattern.fullmatch(value) is None:
        raise InvalidMessage(path, f"{value!r:.80} is not {what} ({pattern.pattern})")
    return value


def check_text(value: object, path: str, max_length: int, min_length: int = 0) -> str:
    if type(value) is not str:
        raise InvalidMessage(path, f"expected a string, got {kind_name(value)}")
    if not min_length <= len(value) <= max_length:
        raise InvalidMessage(path, f"length {len(value)} outside [{min_length}, {max_length}]")
    return value


#: A version number in a selector parameter (``state?since=``): ASCII digits of an int64.
_VERSION_TEXT_RE = re.compile(r"[0-9]{1,19}")


def parse_version_text(text: str, path: str) -> int:
    """A selector's version number: ASCII digits only (``str.isdigit`` also takes '²' and '٣'),
    at most 19 of them, within int64."""
    if _VERSION_TEXT_RE.fullmatch(text) is None or int(text) > MAX_INT64:
        raise InvalidMessage(path, f"{printable(text, 40)} is not a version number (1-19 ASCII digits)")
    return int(text)


def printable(value: object, max_length: int = 300) -> str:
    """``value`` as text fit for one log line: what came off the wire, control characters
    (newlines, ANSI escapes) escaped, cut to ``max_length`` characters."""
    text = value if type(value) is str else repr(value)
    if text.isprintable() and len(text) <= max_length:
        return text
    escaped = text[:max_length].encode("unicode_escape").decode("ascii")
    return escaped[:max_length] + ("..." if len(text) > max_length or len(escaped) > max_length else "")


def wire_model_id(model_id: str) -> str:
    """``model_id`` if it fits the wire's limit (printable ASCII, at most 128 characters), else
    its name part and a SHA-256 digest of the whole (stable, so replay can still compare)."""
    if len(model_id) <= MAX_MODEL_ID_LENGTH and model_id.isascii() and model_id.isprintable():
        return model_id
    digest = hashlib.sha256(model_id.encode("utf-8")).hexdigest()[:32]
    head = "".join(c for c in model_id.split("(", 1)[0] if c.isascii() and c.isprintable())[:64]
    return f"{head}#sha256:{digest}"


def check_counter(value: object, path: str) -> int:
    """Times (ns), versions and supports: non-negative int64, never a float or boolean."""
    if type(value) is not int:
        raise InvalidMessage(path, f"expected an integer, got {kind_name(value)}")
    if not 0 <= value <= MAX_INT64:
        raise InvalidMessage(path, f"{value} outside [0, 2**63 - 1]")
    return value


def check_score(value: object, path: str) -> float:
    if not is_number(value):
        raise InvalidMessage(path, f"expected a number, got {kind_name(value)}")
    score = float(value)  # type: ignore[arg-type]
    if not MIN_SCORE <= score <= MAX_SCORE:
        raise InvalidMessage(path, f"score {value!r} outside [0, 1]")
    return score


def check_array(value: object, path: str, max_items: int) -> tuple[Any, ...]:
    if type(value) is not tuple:
        raise InvalidMessage(path, f"expected an array, got {kind_name(value)}")
    if len(value) > max_items:
        raise InvalidMessage(path, f"{len(value)} items, at most {max_items}")
    return value


def check_class(value: object, path: str) -> ElementClass:
    cls = CLASS_BY_NAME.get(value) if type(value) is str else None
    if cls is None:
        raise InvalidMessage(path, f"unknown element class {value!r:.40}, expected one of "
                             f"{sorted(CLASS_BY_NAME)}")
    return cls


def check_id_list(
    value: object, path: str, pattern: re.Pattern[str], max_items: int, what: str
) -> tuple[str, ...]:
    items = check_array(value, path, max_items)
    try:
        if None not in list(map(pattern.fullmatch, items)):
            return items
    except TypeError:  # an item that is not a string
        pass
    for i, item in enumerate(items):
        check_string(item, f"{path}[{i}]", pattern, what)
    return items


# ---------------------------------------------------------------------------- points


def first_bad_coordinate(arr: FloatArray, path: str) -> InvalidMessage | None:
    ok = np.abs(arr) <= _COORD_LIMITS
    if bool(ok.all()):
        return None
    j = int(np.argmin(ok.all(axis=1)))
    lon, lat = float(arr[j, 0]), float(arr[j, 1])
    if not math.isfinite(lon):
        detail = f"longitude {lon!r} is not finite"
    elif abs(lon) > MAX_ABS_LON:
        detail = f"longitude {lon!r} out of range [-180, 180]"
    elif not math.isfinite(lat):
        detail = f"latitude {lat!r} is not finite"
    else:
        detail = f"latitude {lat!r} out of range [-{MAX_ABS_LAT}, {MAX_ABS_LAT}]"
    return InvalidMessage(f"{path}[{j}]", detail)


def has_three_distinct(points: Sequence[Sequence[float]], n: int) -> bool:
    """Whether the first ``n`` points hold at least three distinct ones."""
    if n >= 3 and points[0] != points[1] and points[2] != points[0] and points[2] != points[1]:
        return True
    first = points[0]
    second = None
    for p in points[:n]:
        if p != first:
            if second is None:
                second = p
            elif p != second:
                return True
    return False


def point_count(points: Sequence[Sequence[float]], path: str, closed: bool) -> int:
    """Point count after dropping a ring's repeated closing point; raises if too few."""
    n = len(points)
    if closed:
        if n > 1 and points[-1] == points[0]:
            n -= 1
        if n < 3 or not has_three_distinct(points, n):
            raise InvalidMessage(path, "a ring needs at least 3 distinct points")
    elif n < 2:
        raise InvalidMessage(path, f"{n} point(s), a polyline needs at least 2")
    return n


@functools.lru_cache(maxsize=64)
def _doubles(n: int) -> struct.Struct:
    return struct.Struct(f"={n}d")


def coords_fast(point_lists: Sequence[Sequence[Any]]) -> FloatArray | None:
    """All points of ``point_lists`` as one read-only ``(P, 2)`` array, if plainly valid.

    None when anything is off (shape, type, range, or an integral coordinate, which
    could be an integer or a boolean on the wire): the caller then walks the points.
    Packing as C doubles rejects strings and None; booleans and integers pass it but
    are integral, so the last test catches them.
    """
    try:
        xs, ys = zip(*chain.from_iterable(point_lists), strict=True)
        rows = np.frombuffer(_doubles(2 * len(xs)).pack(*xs, *ys)).reshape(2, -1)
    except (ValueError, TypeError, OverflowError, struct.error):
        return None
    if not (np.abs(rows) <= _COORD_LIMITS_COLUMN).all() or (np.trunc(rows) == rows).any():
        return None
    coords = rows.T.copy()
    coords.flags.writeable = False
    return coords


def points_slow(value: object, path: str, closed: bool, max_points: int) -> FloatArray:
    """Validate one point list walking it point by point; the reference for ``coords_fast``."""
    points = check_array(value, path, max_points)
    for j, p in enumerate(points):
        if type(p) is not tuple or len(p) != 2:
            raise InvalidMessage(f"{path}[{j}]", f"expected a [lon, lat] pair, got {kind_name(p)}"
                                 + (f" of {len(p)}" if type(p) is tuple else ""))
        if not is_number(p[0]):
            raise InvalidMessage(f"{path}[{j}]", f"longitude must be a number, got {kind_name(p[0])}")
        if not is_number(p[1]):
            raise InvalidMessage(f"{path}[{j}]", f"latitude must be a number, got {kind_name(p[1])}")
    arr = np.array(points, dtype=np.float64).reshape(-1, 2)
    bad = first_bad_coordinate(arr, path)
    if bad is not None:
        raise bad
    n = point_count(points, path, closed)
    out = arr[:n]
    out.flags.writeable = False
    return out


def check_points(value: object, path: str, closed: bool, max_points: int) -> FloatArray:
    """One point list (a coverage ring): the fast path, else the exact walk."""
    if type(value) is tuple and 2 <= len(value) <= max_points:
        coords = coords_fast((value,))
        if coords is not None:
            return coords[: point_count(value, path, closed)]
    return points_slow(value, path, closed, max_points)


# ---------------------------------------------------------------------------- elements

#: ``dict.get`` unbound: mapping it over decoded items raises TypeError on a non-map.
_dict_get: Any = dict.get
#: Class by wire name; raises KeyError (unknown) or TypeError (unhashable).
_class_of: Any = CLASS_BY_NAME.__getitem__

# Decoded elements skip MapElement.__post_init__'s copy (a third of the decode time):
# their points are read-only (N, 2) float64 views made here. The slot descriptors set
# the fields; a test checks that these are all of MapElement's fields.
ELEMENT_FIELDS = ("cls", "points", "score", "element_id", "support")
_new_object = object.__new__
_set_cls, _set_points, _set_score, _set_id, _set_support = (
    getattr(MapElement, name).__set__ for name in ELEMENT_FIELDS
)


def new_element(
    cls: ElementClass, points: FloatArray, score: float | None, element_id: str | None, support: int | None
) -> MapElement:
    e = _new_object(MapElement)
    _set_cls(e, cls)
    _set_points(e, points)
    _set_score(e, score)
    _set_id(e, element_id)
    _set_support(e, support)
    return e


def new_elements(
    classes: list[ElementClass], points: list[FloatArray], scores: list[float | None],
    ids: Any, supports: Any,
) -> list[MapElement]:
    """Many elements at once: ``_element`` field by field, each a loop in C."""
    out = list(map(_new_object, repeat(MapElement, len(classes))))
    any(map(_set_cls, out, classes))  # the setters return None: any() runs them all
    any(map(_set_points, out, points))
    any(map(_set_score, out, scores))
    any(map(_set_id, out, ids))
    any(map(_set_support, out, supports))
    return out


#: ``TripBatch``'s fields, set by their slot descriptors (a test checks these are all of them).
TRIP_BATCH_FIELDS = ("vehicle_id", "trip_id", "tile", "captured_at_ns", "elements", "condition", "coverage",
                     "sent_at_ns")
_TRIP_BATCH_SETTERS = tuple(getattr(TripBatch, name).__set__ for name in TRIP_BATCH_FIELDS)


def new_trip_batch(
    vehicle_id: str, trip_id: str, tile: str, captured_at_ns: int, elements: tuple[MapElement, ...],
    condition: Condition, coverage: FloatArray | None, sent_at_ns: int | None,
) -> TripBatch:
    """A decoded batch without ``TripBatch.__post_init__``'s copy: ``coverage`` is already a
    read-only ``(N, 2)`` float64 array made by the decoder."""
    batch = _new_object(TripBatch)
    values = (vehicle_id, trip_id, tile, captured_at_ns, elements, condition, coverage, sent_at_ns)
    for setter, value in zip(_TRIP_BATCH_SETTERS, values, strict=True):
        setter(batch, value)
    return batch




def element_slow(item: object, path: str, map_element: bool) -> MapElement:
    if type(item) is not dict:
        raise InvalidMessage(path, f"expected a map, got {kind_name(item)}")
    element_id = check_string(require(item, "id", path + "."), f"{path}.id", ELEMENT_ID_RE, "an element id") \
        if map_element else None
    cls = check_class(require(item, "cls", path + "."), f"{path}.cls")
    points = points_slow(require(item, "points", path + "."), f"{path}.points", cls.is_closed, MAX_POINTS)
    raw_score = require(item, "score", path + ".") if map_element else item.get("score")
    score = None if raw_score is None and not map_element else check_score(raw_score, f"{path}.score")
    support = check_counter(require(item, "support", path + "."), f"{path}.support") if map_element else None
    return new_element(cls, points, score, element_id, support)


def elements_fast(items: tuple[Any, ...], map_element: bool) -> list[MapElement] | None:
    """All elements in one vectorised pass, or None when anything needs a closer look."""
    try:
        classes: list[Any] = list(map(_class_of, map(_dict_get, items, repeat("cls"))))
        point_lists = list(map(_dict_get, items, repeat("points")))
        scores = list(map(_dict_get, items, repeat("score")))
        if map_element:
            ids: Any = list(map(_dict_get, items, repeat("id")))
            supports: Any = list(map(_dict_get, items, repeat("support")))
            if None in list(map(ELEMENT_ID_RE.fullmatch, ids)):
                return None
        else:
            ids = supports = repeat(None)
    except (TypeError, KeyError):  # an item not a map, an unknown class, an id not a string
        return None
    if set(map(type, point_lists)) != {tuple}:
        return None
    counts = list(map(len, point_lists))
    if min(counts) < 2 or max(counts) > MAX_POINTS:
        return None
    score_types = set(map(type, scores))
    if map_element:
        if not score_types <= {float, int} or set(map(type, supports)) != {int}:
            return None
        if min(supports) < 0 or max(supports) > MAX_INT64:
            return None
    elif not score_types <= {float, int, type(None)}:
        return None
    if not all(0.0 <= s <= 1.0 for s in scores if s is not None):
        return None
    coords = coords_fast(point_lists)
    if coords is None:
        return None
    ends = list(accumulate(counts))
    starts = [0, *ends[:-1]]
    for i in compress(count(), map(is_, classes, repeat(ElementClass.CROSSWALK))):
        pts = point_lists[i]
        if pts[-1] == pts[0]:
            ends[i] -= 1
        n = ends[i] - starts[i]
        if n < 3:
            return None
        p0, p1, p2 = pts[0], pts[1], pts[2]
        if (p0 == p1 or p2 in (p0, p1)) and not has_three_distinct(pts, n):
            return None
    views = list(map(coords.__getitem__, map(slice, starts, ends)))
    if type(None) in score_types:
        floats: list[float | None] = [None if s is None else float(s) for s in scores]
    else:
        floats = list(map(float, scores))
    return new_elements(classes, views, floats, ids, supports)


def check_elements(message: dict[str, Any], key: str, map_element: bool) -> tuple[MapElement, ...]:
    """The element list under ``key`` of any message: the vectorised pass, else the walk."""
    items = check_array(require(message, key), key, MAX_ELEMENTS)
    if not items:
        return ()
    fast = elements_fast(items, map_element)
    if fast is not None:
        return tuple(fast)
    return tuple(element_slow(item, f"{key}[{i}]", map_element) for i, item in enumerate(items))


def check_trip_elements(message: dict[str, Any]) -> tuple[tuple[MapElement, ...], FloatArray | None]:
    """A trip batch's elements and coverage (None when absent), as every message's elements."""
    elements = check_elements(message, "elements", map_element=False)
    raw_coverage = message.get("coverage")
    coverage = None if raw_coverage is None else check_points(
        raw_coverage, "coverage", closed=True, max_points=MAX_COVERAGE_POINTS)
    return elements, coverage


def ids_of(elements: Sequence[MapElement]) -> list[str]:
    return [e.element_id for e in elements if e.element_id is not None]


def check_unique_ids(groups: Sequence[tuple[str, Sequence[str]]]) -> None:
    seen: set[str] = set()
    for key, ids in groups:
        for i, element_id in enumerate(ids):
            if element_id in seen:
                raise InvalidMessage(f"{key}[{i}].id" if key != "removed" else f"{key}[{i}]",
                                     f"element id {element_id!r} appears more than once")
            seen.add(element_id)
