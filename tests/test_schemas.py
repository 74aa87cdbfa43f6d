"""The JSON Schema files state the same limits, formats and codes as the codec enforces."""

from __future__ import annotations

import json
from typing import Any

import msgpack
import pytest
from jsonschema import Draft202012Validator

from egcvmap_stream import codec, limits
from egcvmap_stream.domain import Condition, ElementClass
from egcvmap_stream.protocol import IngestStatus, MessageKind, Reason
from egcvmap_stream.updater.hashing import content_hash_of_update


def schema(kind: str) -> dict[str, Any]:
    document: dict[str, Any] = json.loads(codec.schema_document(kind))
    return document


def resolve(document: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        ref = node["$ref"]
        assert ref.startswith("#/$defs/"), ref
        node = {
            **document["$defs"][ref.removeprefix("#/$defs/")],
            **{k: v for k, v in node.items() if k != "$ref"},
        }
    return node


def prop(document: dict[str, Any], *path: str) -> dict[str, Any]:
    """Follow ``properties``/``items``/``anyOf`` (first non-null branch) down ``path``."""
    node = resolve(document, document)
    for name in path:
        if "anyOf" in node:
            node = resolve(document, next(b for b in node["anyOf"] if b.get("type") != "null"))
        node = resolve(document, node["items"] if name == "[]" else node["properties"][name])
    if "anyOf" in node:
        node = resolve(document, next(b for b in node["anyOf"] if b.get("type") != "null"))
    return node


@pytest.mark.parametrize("kind", list(codec.SCHEMA_NAMES))
def test_documents_are_valid_2020_12_with_a_schema_constant(kind: str) -> None:
    document = schema(kind)
    Draft202012Validator.check_schema(document)
    assert document["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert document["title"] == codec.SCHEMA_NAMES[kind]
    assert prop(document, "schema") == {"const": codec.SCHEMA_NAMES[kind]}
    assert "schema" in document["required"]
    assert document.get("additionalProperties", True) is True  # unknown fields are allowed


def test_ids_tiles_and_times_match_the_codec() -> None:
    batch = schema(MessageKind.TRIP_BATCH)
    for name in ("vehicle_id", "trip_id"):
        assert prop(batch, name)["pattern"] == limits.ID_PATTERN
    assert prop(batch, "tile")["pattern"] == "^[0-3]{19}$"
    for kind, fields in {
        MessageKind.TRIP_BATCH: ["captured_at_ns", "sent_at_ns"],
        MessageKind.TILE_UPDATE: ["version", "parent_version", "created_at_ns"],
        MessageKind.TILE_DIFF: ["from_version", "to_version", "created_at_ns"],
        MessageKind.ERROR_REPORT: ["received_at_ns"],
    }.items():
        for name in fields:
            node = prop(schema(kind), name)
            assert node["type"] == "integer" and node["minimum"] == 0 and node["maximum"] == limits.MAX_INT64
    for kind in (MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF):
        document = schema(kind)
        assert prop(document, "content_hash")["pattern"] == limits.CONTENT_HASH_PATTERN
        assert prop(document, "trip_ids")["maxItems"] == limits.MAX_TRIP_IDS
        assert prop(document, "trip_ids", "[]")["pattern"] == limits.ID_PATTERN
        assert prop(document, "tile")["pattern"] == "^[0-3]{19}$"
    update = schema(MessageKind.TILE_UPDATE)
    assert prop(update, "fuser")["pattern"] == limits.FUSER_PATTERN
    assert prop(update, "fuser")["maxLength"] == limits.MAX_FUSER_LENGTH
    assert prop(update, "model_id")["pattern"] == limits.MODEL_ID_PATTERN
    assert prop(update, "model_id")["maxLength"] == limits.MAX_MODEL_ID_LENGTH


@pytest.mark.parametrize(
    ("kind", "path"),
    [
        (MessageKind.TRIP_BATCH, ("elements",)),
        (MessageKind.TILE_UPDATE, ("elements",)),
        (MessageKind.TILE_DIFF, ("added",)),
        (MessageKind.TILE_DIFF, ("modified",)),
    ],
)
def test_element_limits_match_the_codec(kind: str, path: tuple[str, ...]) -> None:
    document = schema(kind)
    assert prop(document, *path)["maxItems"] == limits.MAX_ELEMENTS
    element = prop(document, *path, "[]")
    assert prop(document, *path, "[]", "cls")["enum"] == [c.value for c in ElementClass]
    points = prop(document, *path, "[]", "points")
    assert points["maxItems"] == limits.MAX_POINTS and points["minItems"] == min(
        c.min_points for c in ElementClass
    )
    assert element["then"]["properties"]["points"]["minItems"] == ElementClass.CROSSWALK.min_points
    lon, lat = (
        resolve(document, item) for item in prop(document, *path, "[]", "points", "[]")["prefixItems"]
    )
    assert (lon["minimum"], lon["maximum"]) == (-limits.MAX_ABS_LON, limits.MAX_ABS_LON)
    assert (lat["minimum"], lat["maximum"]) == (-limits.MAX_ABS_LAT, limits.MAX_ABS_LAT)
    score = prop(document, *path, "[]", "score")
    assert (score["minimum"], score["maximum"]) == (limits.MIN_SCORE, limits.MAX_SCORE)
    if kind != MessageKind.TRIP_BATCH:
        assert prop(document, *path, "[]", "id")["pattern"] == limits.ELEMENT_ID_PATTERN
        assert set(element["required"]) == {"id", "cls", "points", "score", "support"}


def test_trip_batch_extras_match_the_codec() -> None:
    batch = schema(MessageKind.TRIP_BATCH)
    assert prop(batch, "coverage")["maxItems"] == limits.MAX_COVERAGE_POINTS
    assert prop(batch, "coverage")["minItems"] == 3
    assert prop(batch, "condition")["enum"] == [*(c.value for c in Condition), None]
    diff = schema(MessageKind.TILE_DIFF)
    assert prop(diff, "removed")["maxItems"] == limits.MAX_ELEMENTS
    assert prop(diff, "removed", "[]")["pattern"] == limits.ELEMENT_ID_PATTERN


def test_error_codes_and_text_limits_match_the_codec() -> None:
    report = schema(MessageKind.ERROR_REPORT)
    assert prop(report, "reason")["enum"] == list(list(Reason))
    assert prop(report, "key")["maxLength"] == limits.MAX_KEY_LENGTH
    assert prop(report, "detail")["maxLength"] == limits.MAX_DETAIL_LENGTH
    assert prop(report, "vehicle_id")["pattern"] == limits.ID_PATTERN
    reply = schema(MessageKind.INGEST_REPLY)
    assert prop(reply, "reason")["enum"] == list(list(Reason))
    assert prop(reply, "status")["enum"] == [s.value for s in IngestStatus]
    assert prop(reply, "detail")["maxLength"] == limits.MAX_DETAIL_LENGTH


def test_the_unpacker_limits_admit_every_legal_list() -> None:
    assert max(
        limits.MAX_ELEMENTS, limits.MAX_POINTS, limits.MAX_COVERAGE_POINTS, limits.MAX_TRIP_IDS
    ) <= limits.UNPACK_MAX_ARRAY_LEN
    assert limits.UNPACK_MAX_STR_LEN >= 4 * limits.MAX_DETAIL_LENGTH  # UTF-8: up to 4 bytes a character


def test_the_documented_examples_validate_and_decode() -> None:
    text = (codec.SCHEMA_DIR / "README.md").read_text(encoding="utf-8")
    blocks = [b.split("```", 1)[0] for b in text.split("```json\n")[1:]]
    kinds = {name: kind for kind, name in codec.SCHEMA_NAMES.items()}
    seen = set()
    for block in blocks:
        message = json.loads(block)
        kind = kinds[message["schema"]]
        Draft202012Validator(schema(kind)).validate(message)
        decoded = getattr(codec, f"decode_{kind}")(msgpack.packb(message))
        if kind == MessageKind.TILE_UPDATE:
            assert content_hash_of_update(decoded) == message["content_hash"]
        seen.add(kind)
    assert seen == set(codec.SCHEMA_NAMES)
