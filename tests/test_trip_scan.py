"""The byte-level trip batch reader agrees with the general decoder, or steps aside."""

from __future__ import annotations

import msgpack
import numpy as np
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
