"""The wire codec against its JSON Schemas: round trips, rejections, hostile bytes."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

from egcvmap_stream import codec, limits
from egcvmap_stream.domain import (
    Condition,
    ElementClass,
    ErrorReport,
    MapElement,
    TileDiff,
    TileUpdate,
    TripBatch,
)
from egcvmap_stream.errors import InvalidMessage, InvalidTile
from egcvmap_stream.protocol import IngestStatus, MessageKind, Reason
from egcvmap_stream.tiles import tile_bounds_lonlat

KINDS = tuple(codec.SCHEMA_NAMES)
VALIDATORS = {kind: Draft202012Validator(json.loads(codec.schema_document(kind))) for kind in KINDS}
DECODERS = {
    MessageKind.TRIP_BATCH: codec.decode_trip_batch,
    MessageKind.TILE_UPDATE: codec.decode_tile_update,
    MessageKind.TILE_DIFF: codec.decode_tile_diff,
    MessageKind.ERROR_REPORT: codec.decode_error_report,
    MessageKind.INGEST_REPLY: codec.decode_ingest_reply,
}
TILE = "1202021302031123012"
HASH = "ab" * 32

# ---------------------------------------------------------------------------- strategies

lons = st.floats(-limits.MAX_ABS_LON, limits.MAX_ABS_LON, allow_nan=False)
lats = st.floats(-limits.MAX_ABS_LAT, limits.MAX_ABS_LAT, allow_nan=False)
points = st.tuples(lons, lats)
ids = st.from_regex(limits.ID_PATTERN, fullmatch=True)
element_ids = st.from_regex(limits.ELEMENT_ID_PATTERN, fullmatch=True)
tiles = st.text("0123", min_size=19, max_size=19)
times = st.integers(0, limits.MAX_INT64)
scores = st.floats(0.0, 1.0)
hashes = st.from_regex(limits.CONTENT_HASH_PATTERN, fullmatch=True)


def point_lists(cls: ElementClass, max_size: int = 25) -> st.SearchStrategy[list[tuple[float, float]]]:
    if cls.is_closed:  # distinct points: at least 3 distinct, last differs from first
        return st.lists(points, min_size=3, max_size=max_size, unique=True)
    return st.lists(points, min_size=2, max_size=max_size)


@st.composite
def elements(draw: st.DrawFn, map_element: bool) -> MapElement:
    cls = draw(st.sampled_from(list(ElementClass)))
    pts = np.array(draw(point_lists(cls)), dtype=np.float64)
    if map_element:
        return MapElement(cls, pts, draw(scores), draw(element_ids), draw(st.integers(0, limits.MAX_INT64)))
    return MapElement(cls, pts, draw(st.none() | scores))


@st.composite
def trip_batches(draw: st.DrawFn) -> TripBatch:
    coverage = draw(st.none() | point_lists(ElementClass.CROSSWALK))
    return TripBatch(
        vehicle_id=draw(ids),
        trip_id=draw(ids),
        tile=draw(tiles),
        captured_at_ns=draw(times),
        elements=tuple(draw(st.lists(elements(False), max_size=6))),
        condition=draw(st.sampled_from(list(Condition))),
        coverage=None if coverage is None else np.array(coverage, dtype=np.float64),
        sent_at_ns=draw(st.none() | times),
    )


def _with_ids(elements_: list[MapElement], unique_ids: list[str]) -> tuple[MapElement, ...]:
    return tuple(dataclasses.replace(e, element_id=i) for e, i in zip(elements_, unique_ids, strict=False))


@st.composite
def tile_updates(draw: st.DrawFn) -> TileUpdate:
    version = draw(st.integers(0, limits.MAX_INT64))
    parent = draw(st.none() | st.integers(0, version - 1)) if version > 0 else None
    els = draw(st.lists(elements(True), max_size=6))
    unique = draw(st.lists(element_ids, min_size=len(els), max_size=len(els), unique=True))
    return TileUpdate(
        tile=draw(tiles),
        version=version,
        parent_version=parent,
        created_at_ns=draw(times),
        trip_ids=tuple(draw(st.lists(ids, max_size=5))),
        fuser=draw(st.from_regex(limits.FUSER_PATTERN, fullmatch=True)),
        model_id=draw(st.from_regex(limits.MODEL_ID_PATTERN, fullmatch=True)),
        content_hash=draw(hashes),
        elements=_with_ids(els, unique),
        lease_epoch=draw(st.none() | st.integers(1, limits.MAX_INT64)),
    )


@st.composite
def tile_diffs(draw: st.DrawFn) -> TileDiff:
    from_version = draw(st.integers(0, limits.MAX_INT64 - 1))
    added = draw(st.lists(elements(True), max_size=4))
    modified = draw(st.lists(elements(True), max_size=4))
    n_removed = draw(st.integers(0, 4))
    unique = draw(
        st.lists(
            element_ids,
            min_size=len(added) + len(modified) + n_removed,
            max_size=len(added) + len(modified) + n_removed,
            unique=True,
        )
    )
    return TileDiff(
        tile=draw(tiles),
        from_version=from_version,
        to_version=draw(st.integers(from_version + 1, limits.MAX_INT64)),
        created_at_ns=draw(times),
        added=_with_ids(added, unique[: len(added)]),
        removed=tuple(unique[len(added) + len(modified) :]),
        modified=_with_ids(modified, unique[len(added) : len(added) + len(modified)]),
        content_hash=draw(hashes),
        trip_ids=tuple(draw(st.lists(ids, max_size=5))),
        lease_epoch=draw(st.none() | st.integers(1, limits.MAX_INT64)),
    )


error_reports = st.builds(
    ErrorReport,
    key=st.text(min_size=1, max_size=limits.MAX_KEY_LENGTH),
    reason=st.sampled_from(list(Reason)),
    detail=st.text(max_size=200),
    received_at_ns=times,
    vehicle_id=st.none() | ids,
    trip_id=st.none() | ids,
    count=st.integers(1, limits.MAX_INT64),
)


@st.composite
def ingest_replies(draw: st.DrawFn) -> codec.IngestReply:
    status = draw(st.sampled_from(list(IngestStatus)))
    reason_choice = st.sampled_from(list(Reason))
    reason = draw(reason_choice if status is IngestStatus.REJECTED else st.none() | reason_choice)
    return codec.IngestReply(status, reason, draw(st.text(max_size=100)))


def encode(kind: str, value: Any) -> bytes:
    if kind == MessageKind.INGEST_REPLY:
        return codec.encode_ingest_reply(value.status, value.reason, value.detail)
    return getattr(codec, f"encode_{kind}")(value)


messages = st.one_of(
    trip_batches().map(lambda v: (MessageKind.TRIP_BATCH, v)),
    tile_updates().map(lambda v: (MessageKind.TILE_UPDATE, v)),
    tile_diffs().map(lambda v: (MessageKind.TILE_DIFF, v)),
    error_reports.map(lambda v: (MessageKind.ERROR_REPORT, v)),
    ingest_replies().map(lambda v: (MessageKind.INGEST_REPLY, v)),
)


def sample_batch(seed: int = 0, n_elements: int = 30, n_points: int = 20) -> TripBatch:
    """Random elements inside ``TILE``, every class, with a coverage ring."""
    rng = np.random.default_rng(seed)
    west, south, east, north = tile_bounds_lonlat(TILE)
    classes = list(ElementClass)

    def inside(n: int) -> np.ndarray:
        return np.column_stack([rng.uniform(west, east, n), rng.uniform(south, north, n)])

    els = tuple(
        MapElement(classes[i % 3], inside(n_points), float(rng.uniform(0.2, 1.0))) for i in range(n_elements)
    )
    return TripBatch("veh-7", "trip-42", TILE, 1_765_522_800_000_000_000, els, Condition.RAIN, inside(12))


# ---------------------------------------------------------------------------- equality


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Field by field; arrays bit-exact (so -0.0 and 0.0 differ); elements by every field."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), path
        assert a.dtype == b.dtype == np.float64 and a.shape == b.shape, path
        assert a.tobytes() == b.tobytes(), path
    elif dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert type(a) is type(b) and a == b, f"{path}: {a!r} != {b!r}"


# ---------------------------------------------------------------------------- round trips


@given(messages)
def test_encoded_messages_validate_against_their_schema_and_round_trip(message: tuple[str, Any]) -> None:
    kind, value = message
    payload = encode(kind, value)
    VALIDATORS[kind].validate(msgpack.unpackb(payload))
    decoded = DECODERS[kind](payload)
    assert_same(decoded, value)
    assert encode(kind, decoded) == payload


@given(trip_batches())
def test_decoded_points_are_read_only_float64_pairs(batch: TripBatch) -> None:
    decoded = codec.decode_trip_batch(codec.encode_trip_batch(batch))
    for e in decoded.elements:
        assert e.points.dtype == np.float64 and e.points.ndim == 2 and e.points.shape[1] == 2
        assert not e.points.flags.writeable
        with pytest.raises(dataclasses.FrozenInstanceError):
            e.score = 0.5  # type: ignore[misc]


def test_element_construction_sets_every_field() -> None:
    assert tuple(f.name for f in dataclasses.fields(MapElement)) == limits.ELEMENT_FIELDS


def test_integer_coordinates_and_scores_are_numbers() -> None:
    message = {
        "schema": codec.SCHEMA_NAMES[MessageKind.TRIP_BATCH],
        "vehicle_id": "v",
        "trip_id": "t",
        "tile": TILE,
        "captured_at_ns": 5,
        "elements": [{"cls": "stop_line", "points": [[11, 48], [11.5, 48]], "score": 1}],
    }
    VALIDATORS[MessageKind.TRIP_BATCH].validate(message)
    batch = codec.decode_trip_batch(msgpack.packb(message))
    assert batch.elements[0].points.tolist() == [[11.0, 48.0], [11.5, 48.0]]
    assert batch.elements[0].score == 1.0 and type(batch.elements[0].score) is float
    assert batch.condition is Condition.UNKNOWN and batch.coverage is None and batch.sent_at_ns is None


def test_a_repeated_closing_point_of_a_ring_is_dropped() -> None:
    ring = [[11.0001, 48.0001], [11.0002, 48.0001], [11.0002, 48.0002]]
    message = {
        "schema": codec.SCHEMA_NAMES[MessageKind.TRIP_BATCH],
        "vehicle_id": "v",
        "trip_id": "t",
        "tile": TILE,
        "captured_at_ns": 5,
        "elements": [{"cls": "crosswalk", "points": [*ring, ring[0]]}],
        "coverage": [*ring, ring[0]],
    }
    batch = codec.decode_trip_batch(msgpack.packb(message))
    assert batch.elements[0].points.tolist() == ring
    assert batch.coverage is not None and batch.coverage.tolist() == ring


# ---------------------------------------------------------------------------- rejections

JSON_LEAVES = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | st.binary(max_size=4)
)
json_values = st.recursive(
    JSON_LEAVES,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)


EDGE_VALUES = [
    85.05112879,
    -85.0511288,
    89.9,
    180.0000001,
    -181,
    1.0000001,
    -1e-300,
    -1,
    2**63,
    2**63 - 1,
    0.5,
]


def _places(node: Any, depth: int = 0) -> list[tuple[Any, Any, int]]:
    """Every ``(container, key, depth)`` in a decoded message."""
    keys = list(node) if isinstance(node, dict) else range(len(node)) if isinstance(node, list) else []
    out = []
    for key in keys:
        out.append((node, key, depth))
        out.extend(_places(node[key], depth + 1))
    return out


@st.composite
def mutated(draw: st.DrawFn) -> tuple[str, Any]:
    """A valid message in the dict domain, then one mutation at a random place in it.

    The place is drawn among all places, among top-level and element-level fields only,
    or among coordinates only.
    """
    kind, value = draw(messages)
    doc = msgpack.unpackb(encode(kind, value))
    places = _places(doc)
    focus = draw(st.sampled_from(["all", "fields", "coordinates"]))
    if focus == "fields":
        places = [p for p in places if p[2] <= 2]
    elif focus == "coordinates":
        places = [
            p for p in places if isinstance(p[0], list) and len(p[0]) == 2 and isinstance(p[0][0], float)
        ] or places
    parent, key = (
        (None, None) if not places or draw(st.integers(0, 20)) == 0 else draw(st.sampled_from(places))[:2]
    )
    node = doc if parent is None else parent[key]
    op = draw(
        st.sampled_from(
            ["drop", "replace", "nest", "huge", "nan", "bool", "extra", "dup", "string"] + ["edge"] * 4
        )
    )
    if parent is None or op == "extra":
        target = node if isinstance(node, dict) else doc
        target[draw(st.text(max_size=6))] = draw(json_values)
    elif op == "drop":
        del parent[key]
    elif op == "replace":
        parent[key] = draw(json_values)
    elif op == "nest":
        parent[key] = [node]
    elif op == "huge":
        parent[key] = [node] * 1001 if not isinstance(node, list) else (node * 1001)[:1001] or [0] * 1001
    elif op == "nan":
        parent[key] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif op == "bool":
        parent[key] = draw(st.booleans())
    elif op == "edge":  # just past (or on) a limit: coordinates, scores, int64 times
        parent[key] = draw(st.sampled_from(EDGE_VALUES))
    elif op == "dup" and isinstance(parent, list):
        parent.append(node)
    else:
        parent[key] = str(node)[:40]
    return kind, doc


@settings(max_examples=300)
@given(mutated())
def test_whatever_the_schema_rejects_the_codec_rejects(case: tuple[str, Any]) -> None:
    kind, doc = case
    schema_ok = VALIDATORS[kind].is_valid(doc)
    payload = msgpack.packb(doc, use_bin_type=True)
    try:
        DECODERS[kind](payload)
    except InvalidMessage:
        return
    assert schema_ok, f"the codec accepted a message its schema rejects: {doc!r:.300}"


@settings(max_examples=200)
@given(st.lists(elements(False), min_size=1, max_size=5), st.data())
def test_fast_and_exact_element_paths_agree(els: list[MapElement], data: st.DataObject) -> None:
    doc = msgpack.unpackb(codec.encode_trip_batch(TripBatch("v", "t", TILE, 0, tuple(els))))["elements"]
    i = data.draw(st.integers(0, len(doc) - 1))
    j = data.draw(st.integers(0, len(doc[i]["points"]) - 1))
    doc[i]["points"][j] = data.draw(
        st.sampled_from(
            [
                [1, 2],
                [True, 2.5],
                [2.5, False],
                ["1.5", 2.5],
                [1.5],
                [1.5, 2.5, 3.5],
                [None, 1.5],
                b"\x01\x02",
                [math.nan, 1.5],
                [1.5, 99.0],
                [-0.0, 0.5],
                [0.25, 0.5],
            ]
        )
    )
    items = msgpack.unpackb(msgpack.packb(doc), use_list=False)
    fast = limits.elements_fast(items, False)
    try:
        exact = [limits.element_slow(item, f"elements[{k}]", False) for k, item in enumerate(items)]
    except InvalidMessage:
        assert fast is None
        return
    if fast is not None:
        assert_same(tuple(fast), tuple(exact))


@pytest.mark.parametrize("integral", [False, True])
@pytest.mark.parametrize(
    ("axis", "value"),
    [
        (0, 180.0000001),
        (0, -180.5),
        (1, 85.0511288),
        (1, -89.0),
        (0, math.nan),
        (1, math.inf),
        (0, 181),
        (1, -86),
    ],
)
def test_coordinates_past_the_limits_are_rejected(axis: int, value: float, integral: bool) -> None:
    """On the vectorised path and (with an integral coordinate elsewhere) on the exact one."""
    doc = msgpack.unpackb(codec.encode_trip_batch(sample_batch(n_elements=4, n_points=5)))
    doc["elements"][2]["points"][3][axis] = value
    if integral:
        doc["elements"][0]["points"][0][0] = 11
    with pytest.raises(InvalidMessage) as info:
        codec.decode_trip_batch(msgpack.packb(doc))
    assert info.value.field == "elements[2].points[3]"
    assert ("longitude", "latitude")[axis] in str(info.value)
    doc["elements"][2]["points"][3][axis] = math.copysign(limits.MAX_ABS_LAT, value) if axis else -180.0
    codec.decode_trip_batch(msgpack.packb(doc))


@pytest.mark.parametrize(
    ("mutate", "field", "words"),
    [
        (
            lambda m: m["elements"][3]["points"].__setitem__(7, [11.57, 91.2]),
            "elements[3].points[7]",
            "latitude 91.2 out of range",
        ),
        (
            lambda m: m["elements"][1]["points"].__setitem__(0, [math.inf, 48.0]),
            "elements[1].points[0]",
            "not finite",
        ),
        (
            lambda m: m["elements"][2]["points"].__setitem__(4, [True, 48.0]),
            "elements[2].points[4]",
            "boolean",
        ),
        (lambda m: m["elements"][0].pop("cls"), "elements[0].cls", "missing"),
        (lambda m: m["elements"][0].__setitem__("cls", "tree"), "elements[0].cls", "unknown element class"),
        (lambda m: m["elements"][5].__setitem__("score", 1.5), "elements[5].score", "outside [0, 1]"),
        (
            lambda m: m["elements"][0].__setitem__("points", m["elements"][0]["points"][:1]),
            "elements[0].points",
            "at least 2",
        ),
        (
            lambda m: m["elements"][2].__setitem__("points", [[11.5, 48.1]] * 2 + [[11.6, 48.1]]),
            "elements[2].points",
            "3 distinct",
        ),
        (
            lambda m: m["coverage"].__setitem__(2, [181.0, 48.0]),
            "coverage[2]",
            "longitude 181.0 out of range",
        ),
        (lambda m: m.__setitem__("vehicle_id", "fleet/*"), "vehicle_id", "is not an id"),
        (lambda m: m.__setitem__("captured_at_ns", 1.5e18), "captured_at_ns", "expected an integer"),
        (
            lambda m: m.__setitem__("schema", "egcvmap.trip_batch/2"),
            "schema",
            "expected 'egcvmap.trip_batch/1'",
        ),
        (lambda m: m.pop("trip_id"), "trip_id", "missing"),
        (lambda m: m.__setitem__("elements", m["elements"][:1] * 501), "elements", "at most 500"),
        (lambda m: m.__setitem__("condition", "fog"), "condition", "unknown condition"),
    ],
)
def test_error_messages_name_the_field_path(mutate: Any, field: str, words: str) -> None:
    doc = msgpack.unpackb(codec.encode_trip_batch(sample_batch()))
    mutate(doc)
    with pytest.raises(InvalidMessage) as info:
        codec.decode_trip_batch(msgpack.packb(doc))
    assert info.value.field == field and words in str(info.value), str(info.value)
    assert str(info.value).startswith(f"{field}: ")


def test_payload_level_rejections() -> None:
    payload = codec.encode_trip_batch(TripBatch("v", "t", TILE, 0, ()))
    with pytest.raises(InvalidMessage, match="trailing bytes"):
        codec.decode_trip_batch(payload + b"\xc0")
    with pytest.raises(InvalidMessage, match="not a valid msgpack"):
        codec.decode_trip_batch(payload[:-3])
    with pytest.raises(InvalidMessage) as info:
        codec.decode_trip_batch(b"\x91" + b"\xc0" * (limits.MAX_PAYLOAD_BYTES + 1))
    assert info.value.reason == "payload_too_large"
    with pytest.raises(InvalidMessage, match="expected a map"):
        codec.decode_trip_batch(msgpack.packb([1, 2]))
    with pytest.raises(InvalidMessage, match="schema"):
        codec.decode_tile_update(payload)
    with pytest.raises(InvalidMessage, match="max_array_len"):
        codec.decode_trip_batch(msgpack.packb({"schema": "egcvmap.trip_batch/1", "x": [0] * 1001}))
    bad_tile = msgpack.unpackb(payload)
    bad_tile["tile"] = "1202021302031123014"
    with pytest.raises(InvalidTile) as tile_info:
        codec.decode_trip_batch(msgpack.packb(bad_tile))
    assert tile_info.value.reason == "invalid_tile" and tile_info.value.field == "tile"


def test_encoders_refuse_what_decoders_would_reject() -> None:
    pts = np.array([[11.5, 48.1], [11.6, 48.2]])
    with pytest.raises(InvalidMessage, match="vehicle_id"):
        codec.encode_trip_batch(TripBatch("a/b", "t", TILE, 0, ()))
    with pytest.raises(InvalidMessage, match=r"elements\[0\]\.points\[1\]: latitude"):
        codec.encode_trip_batch(
            TripBatch(
                "v", "t", TILE, 0, (MapElement(ElementClass.STOP_LINE, np.array([[0.0, 0.0], [0.0, 89.0]])),)
            )
        )
    with pytest.raises(InvalidMessage, match=r"elements\[0\]\.id"):
        codec.encode_tile_update(
            TileUpdate(
                TILE,
                2,
                1,
                0,
                (),
                "classical",
                "",
                HASH,
                (MapElement(ElementClass.STOP_LINE, pts, 0.5, None, 1),),
            )
        )
    with pytest.raises(InvalidMessage, match="appears more than once"):
        e = MapElement(ElementClass.STOP_LINE, pts, 0.5, "e1", 1)
        codec.encode_tile_diff(TileDiff(TILE, 1, 2, 0, (e,), ("e1",), (), HASH))
    with pytest.raises(InvalidMessage, match="reason"):
        codec.encode_ingest_reply("rejected", None, "")
    report = ErrorReport("k" * 1000, "invalid_message", "d" * 10_000, 5)
    decoded = codec.decode_error_report(codec.encode_error_report(report))
    assert len(decoded.key) == limits.MAX_KEY_LENGTH and len(decoded.detail) == limits.MAX_DETAIL_LENGTH


def test_an_error_report_counts_one_payload_unless_it_says_more() -> None:
    one = ErrorReport("k", "overloaded", "d", 5)
    assert b"count" not in codec.encode_error_report(one)  # as written before the field existed
    assert codec.decode_error_report(codec.encode_error_report(one)).count == 1
    many = codec.encode_error_report(ErrorReport("k", "overloaded", "d", 5, count=7))
    assert codec.decode_error_report(many).count == 7
    for bad in (0, -1, 1.5, True, "3"):
        fields = {**msgpack.unpackb(many), "count": bad}
        with pytest.raises(InvalidMessage, match="count"):
            codec.decode_error_report(msgpack.packb(fields))
    with pytest.raises(InvalidMessage, match="count"):
        codec.encode_error_report(ErrorReport("k", "overloaded", "d", 5, count=0))


# ---------------------------------------------------------------------------- hostile bytes


def _decode_all(payload: bytes) -> None:
    for decoder in DECODERS.values():
        with contextlib.suppress(InvalidMessage):
            decoder(payload)
    vehicle_id, trip_id = codec.peek_identity(payload)
    assert vehicle_id is None or limits.ID_RE.fullmatch(vehicle_id)
    assert trip_id is None or limits.ID_RE.fullmatch(trip_id)


@given(st.binary(max_size=200))
def test_arbitrary_bytes_raise_only_invalid_message(payload: bytes) -> None:
    _decode_all(payload)


@given(messages, st.data())
def test_truncated_and_flipped_payloads_raise_only_invalid_message(
    message: tuple[str, Any], data: st.DataObject
) -> None:
    payload = encode(*message)
    cut = data.draw(st.integers(0, len(payload)))
    _decode_all(payload[:cut])
    flipped = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(flipped) - 1))
        flipped[i] ^= 1 << data.draw(st.integers(0, 7))
    _decode_all(bytes(flipped))


def _random_structure(rng: np.random.Generator, depth: int = 0) -> Any:
    roll = rng.integers(0, 10 if depth < 3 else 6)
    leaves = [
        None,
        True,
        float(rng.normal() * 100),
        int(rng.integers(-(2**40), 2**40)),
        "".join(map(chr, rng.integers(32, 127, rng.integers(0, 8)))),
        bytes(rng.integers(0, 256, 3, np.uint8)),
    ]
    if roll < 6:
        return leaves[roll]
    if roll < 8:
        return [_random_structure(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    keys = ["schema", "vehicle_id", "trip_id", "tile", "elements", "points", "cls", "coverage", "x"]
    return {str(rng.choice(keys)): _random_structure(rng, depth + 1) for _ in range(rng.integers(0, 4))}


def test_seeded_corpus_of_hostile_payloads() -> None:
    rng = np.random.default_rng(20261212)
    valid = codec.encode_trip_batch(sample_batch(seed=1, n_elements=4, n_points=6))
    template = msgpack.unpackb(valid)
    count = 0
    for i in range(10_000):
        kind = i % 4
        if kind == 0:
            payload = rng.bytes(int(rng.integers(0, 48)))
        elif kind == 1:
            payload = valid[: int(rng.integers(0, len(valid)))]
        elif kind == 2:
            flipped = bytearray(valid)
            for j in rng.integers(0, len(valid), int(rng.integers(1, 6))):
                flipped[j] = int(rng.integers(0, 256))
            payload = bytes(flipped)
        else:
            doc = dict(template)
            doc[str(rng.choice([*list(template), "extra"]))] = _random_structure(rng)
            payload = msgpack.packb(doc, use_bin_type=bool(rng.integers(0, 2)))
        try:
            codec.decode_trip_batch(payload)
        except InvalidMessage:
            count += 1
        codec.peek_identity(payload)
    assert count > 5_000


# ---------------------------------------------------------------------------- identity, documents


def test_peek_identity_reads_what_it_can() -> None:
    payload = codec.encode_trip_batch(TripBatch("veh-1", "trip-9", TILE, 0, ()))
    assert codec.peek_identity(payload) == ("veh-1", "trip-9")
    assert codec.peek_identity(payload[:50]) == ("veh-1", None)
    assert codec.peek_identity(msgpack.packb({"vehicle_id": "a/*", "trip_id": 5})) == (None, None)
    assert codec.peek_identity(b"\xff\x00") == (None, None)
    assert codec.peek_identity("not bytes") == (None, None)  # type: ignore[arg-type]


def test_schema_documents() -> None:
    for kind, name in codec.SCHEMA_NAMES.items():
        document = json.loads(codec.schema_document(kind))
        assert document["properties"]["schema"]["const"] == name
        assert "schema" in document["required"]
    with pytest.raises(ValueError, match="unknown message kind"):
        codec.schema_document("tile_state")


@given(tile_updates(), tile_diffs())
@settings(max_examples=30, deadline=None)
def test_a_publication_without_a_lease_epoch_has_no_such_field(update: TileUpdate, diff: TileDiff) -> None:
    """Workers without a lease send exactly the bytes they sent before the field existed."""
    for kind, value in ((MessageKind.TILE_UPDATE, update), (MessageKind.TILE_DIFF, diff)):
        plain = msgpack.unpackb(encode(kind, dataclasses.replace(value, lease_epoch=None)))
        assert "lease_epoch" not in plain
        stamped = msgpack.unpackb(encode(kind, dataclasses.replace(value, lease_epoch=5)))
        assert stamped.pop("lease_epoch") == 5 and stamped == plain
