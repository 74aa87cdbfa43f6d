"""The byte-level trip batch reader agrees with the general decoder, or steps aside."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_codec import assert_same, mutated, sample_batch, trip_batches

from egcvmap_stream import codec
from egcvmap_stream.domain import Condition, ElementClass, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.trip_scan import scan_trip_batch


def agree(payload: bytes) -> bool:
    """Assert the scan accepts only what the general decoder accepts, with the same result;
    True when the scan took the payload."""
    scanned = scan_trip_batch(payload)
    try:
        general = codec._decode_trip_batch(payload)
    except InvalidMessage:
        assert scanned is None, "the scan accepted a payload the general decoder rejects"
        return False
    if scanned is None:
        return False
    assert_same(scanned, general)
    return True


def test_batches_as_the_codec_writes_them_take_the_scan() -> None:
    batch = sample_batch()
    assert agree(codec.encode_trip_batch(batch))
    unscored = TripBatch(
        "v", "t", batch.tile, 1, tuple(MapElement(e.cls, e.points) for e in batch.elements), Condition.NORMAL
    )
    assert agree(codec.encode_trip_batch(unscored))
    assert agree(codec.encode_trip_batch(TripBatch("v", "t", batch.tile, 1, ())))


def test_other_layouts_and_values_step_aside_or_agree() -> None:
    doc = msgpack.unpackb(codec.encode_trip_batch(sample_batch(n_elements=6, n_points=5)))
    reordered = {k: doc[k] for k in reversed(list(doc))}
    reordered["elements"] = [{k: e[k] for k in reversed(list(e))} for e in doc["elements"]]
    assert agree(msgpack.packb(reordered))
    variants = [
        {**doc, "extra": 1},  # unknown field: general path
        {
            **doc,
            "elements": [{**doc["elements"][0], "points": [[11, 48], *doc["elements"][0]["points"][1:]]}],
        },
        {**doc, "captured_at_ns": -5},
        {**doc, "sent_at_ns": None, "condition": None, "coverage": None},
    ]
    for variant in variants:
        agree(msgpack.packb(variant))
    closed = dict(doc)
    ring = doc["elements"][2]["points"]
    assert doc["elements"][2]["cls"] == ElementClass.CROSSWALK.value
    closed["elements"] = [{**doc["elements"][2], "points": [*ring, ring[0]]}]
    assert agree(msgpack.packb(closed))
    assert scan_trip_batch(msgpack.packb(closed)).elements[0].points.tolist() == ring  # type: ignore[union-attr]
    degenerate = dict(doc)
    degenerate["elements"] = [{**doc["elements"][2], "points": [ring[0], ring[1], ring[0], ring[1]]}]
    assert not agree(msgpack.packb(degenerate))


@settings(max_examples=150)
@given(trip_batches(), st.data())
def test_encoded_truncated_and_flipped_batches(batch: TripBatch, data: st.DataObject) -> None:
    payload = codec.encode_trip_batch(batch)
    agree(payload)
    agree(payload[: data.draw(st.integers(0, len(payload)))])
    flipped = bytearray(payload)
    for _ in range(data.draw(st.integers(1, 3))):
        flipped[data.draw(st.integers(0, len(flipped) - 1))] ^= 1 << data.draw(st.integers(0, 7))
    agree(bytes(flipped))


@settings(max_examples=150)
@given(mutated())
def test_schema_guided_mutations(case: tuple[str, object]) -> None:
    kind, doc = case
    if kind == MessageKind.TRIP_BATCH:
        agree(msgpack.packb(doc, use_bin_type=True))


def test_seeded_byte_replacements() -> None:
    rng = np.random.default_rng(7)
    payload = codec.encode_trip_batch(sample_batch(seed=3, n_elements=8, n_points=6))
    taken = 0
    for _ in range(3000):
        damaged = bytearray(payload)
        for i in rng.integers(0, len(damaged), int(rng.integers(1, 4))):
            damaged[i] = int(rng.integers(0, 256))
        taken += agree(bytes(damaged))
    assert taken > 500  # most replacements land in coordinates and stay valid


def reference_decode(payload: bytes) -> TripBatch:
    """The straightforward decoder: unpack, then every field and every point checked one by one."""
    from egcvmap_stream import limits
    from egcvmap_stream.tiles import validate_tile

    m = codec._unpack(payload, MessageKind.TRIP_BATCH)
    vehicle_id = limits.check_string(limits.require(m, "vehicle_id"), "vehicle_id", limits.ID_RE, "an id")
    trip_id = limits.check_string(limits.require(m, "trip_id"), "trip_id", limits.ID_RE, "an id")
    tile = validate_tile(limits.require(m, "tile"), "tile")
    captured_at_ns = limits.check_counter(limits.require(m, "captured_at_ns"), "captured_at_ns")
    items = limits.check_array(limits.require(m, "elements"), "elements", limits.MAX_ELEMENTS)
    elements = tuple(limits.element_slow(item, f"elements[{i}]", False) for i, item in enumerate(items))
    raw_coverage = m.get("coverage")
    coverage = None if raw_coverage is None else limits.points_slow(
        raw_coverage, "coverage", True, limits.MAX_COVERAGE_POINTS)
    raw_condition = m.get("condition")
    if raw_condition is not None and raw_condition not in [c.value for c in Condition]:
        raise InvalidMessage("condition", f"unknown condition {raw_condition!r:.40}")
    condition = Condition.UNKNOWN if raw_condition is None else Condition(raw_condition)
    raw_sent = m.get("sent_at_ns")
    sent_at_ns = None if raw_sent is None else limits.check_counter(raw_sent, "sent_at_ns")
    return TripBatch(vehicle_id, trip_id, tile, captured_at_ns, elements, condition, coverage, sent_at_ns)


def _as_other_encoder(doc: dict, order: list[int], single_float: bool, integers: bool) -> bytes:
    """``doc`` as another conforming encoder may write it: its keys in another order, floats
    as float32, integral numbers as integers."""
    def number(v: object) -> object:
        return int(v) if integers and isinstance(v, float) and v.is_integer() else v

    def reorder(d: dict) -> dict:
        keys = list(d)
        return {keys[i % len(keys)]: d[keys[i % len(keys)]] for i in _permutation(order, len(keys))}

    elements = [reorder({**e, "points": [[number(x), number(y)] for x, y in e["points"]],
                         **({"score": number(e["score"])} if "score" in e else {})}) for e in doc["elements"]]
    return msgpack.packb(reorder({**doc, "elements": elements}), use_single_float=single_float)


def _permutation(order: list[int], n: int) -> list[int]:
    indices = list(range(n))
    for k, j in enumerate(order[:n]):
        i = k % n
        indices[i], indices[j % n] = indices[j % n], indices[i]
    return indices


@settings(max_examples=150)
@given(trip_batches(), st.lists(st.integers(0, 20), max_size=10), st.booleans(), st.booleans(),
       st.integers(0, 200), st.integers(0, 255))
def test_decoding_agrees_with_the_reference_for_any_encoder(
    batch: TripBatch, order: list[int], single_float: bool, integers: bool, at: int, byte: int
) -> None:
    """Valid in any layout: the same batch as the reference's; one byte replaced: the same
    verdict, and a refusal names the same field."""
    doc = msgpack.unpackb(codec.encode_trip_batch(batch))
    payload = _as_other_encoder(doc, order, single_float, integers)
    damaged = bytearray(payload)
    damaged[at % len(damaged)] = byte
    for case in (payload, bytes(damaged)):
        try:
            expected = reference_decode(case)
        except InvalidMessage as exc:
            with pytest.raises(InvalidMessage) as raised:
                codec.decode_trip_batch(case)
            assert raised.value.field == exc.field
            continue
        assert_same(codec.decode_trip_batch(case), expected)
    if not single_float:
        assert scan_trip_batch(payload) is not None  # every valid layout takes the compiled pass
