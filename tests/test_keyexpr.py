"""Key expression builders and parsers."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from egcvmap_stream import keyexpr as kx
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import KeyKind

TILE = "1202102332221212121"
REGION = "120210233222"


def test_builders_produce_the_documented_layout() -> None:
    assert kx.trips_key(TILE) == f"egcvmap/v1/trips/{REGION}/{TILE}"
    assert kx.update_key(TILE) == f"egcvmap/v1/tiles/{REGION}/{TILE}/update"
    assert kx.diff_key(TILE) == f"egcvmap/v1/tiles/{REGION}/{TILE}/diff"
    assert kx.state_key(TILE) == f"egcvmap/v1/tiles/{REGION}/{TILE}/state"
    assert kx.ingest_key(TILE) == f"egcvmap/v1/ingest/{REGION}/{TILE}"
    assert kx.errors_key(TILE) == f"egcvmap/v1/errors/{REGION}/{TILE}"
    assert kx.worker_key("w-1.a_b") == "egcvmap/v1/workers/w-1.a_b"
    assert kx.metrics_key("w1") == "egcvmap/v1/workers/w1/metrics"


def test_region_builders() -> None:
    assert kx.trips_region_key(REGION) == f"egcvmap/v1/trips/{REGION}/*"
    assert kx.updates_region_key(REGION) == f"egcvmap/v1/tiles/{REGION}/*/update"
    assert kx.diffs_region_key(REGION) == f"egcvmap/v1/tiles/{REGION}/*/diff"
    assert kx.state_region_key(REGION) == f"egcvmap/v1/tiles/{REGION}/*/state"
    assert kx.ingest_region_key(REGION) == f"egcvmap/v1/ingest/{REGION}/*"
    assert kx.errors_region_key(REGION) == f"egcvmap/v1/errors/{REGION}/*"
    assert kx.trips_region_key(kx.REGION_ALL) == "egcvmap/v1/trips/*/*"
    assert kx.updates_region_key(kx.REGION_ALL) == "egcvmap/v1/tiles/*/*/update"


def test_shard_builders_match_exactly_the_tiles_inside() -> None:
    shard = TILE[:13]
    assert kx.trips_region_key(shard) == f"egcvmap/v1/trips/{REGION}/{shard}$*"
    assert kx.state_region_key(shard) == f"egcvmap/v1/tiles/{REGION}/{shard}$*/state"
    assert kx.ingest_region_key(TILE) == kx.ingest_key(TILE)  # a 19-digit shard is one tile
    inside, outside = TILE, TILE[:12] + ("1" if TILE[12] != "1" else "2") + TILE[13:]
    for kind in (KeyKind.TRIPS, KeyKind.STATE, KeyKind.INGEST, KeyKind.DIFF):
        key = zenoh.KeyExpr(kx.region_key(shard, kind))
        assert key.intersects(zenoh.KeyExpr(kx.tile_key(inside, kind)))
        assert not key.intersects(zenoh.KeyExpr(kx.tile_key(outside, kind)))
        assert zenoh.KeyExpr(kx.region_key(REGION, kind)).includes(key)


@pytest.mark.parametrize("bad", ["", "123", TILE + "0", "120210233224", "**", "1202/0233222", None])
def test_builders_refuse_bad_regions(bad: object) -> None:
    with pytest.raises(InvalidMessage):
        kx.trips_region_key(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", REGION, TILE[:-1] + "4", TILE + "/x", "*", None, 12])
def test_builders_refuse_bad_tiles(bad: object) -> None:
    for build in (kx.trips_key, kx.update_key, kx.diff_key, kx.state_key, kx.ingest_key, kx.errors_key):
        with pytest.raises(InvalidMessage):
            build(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x" * 65, "w 1", "w\n", "é", None])
def test_builders_refuse_bad_worker_ids(bad: object) -> None:
    with pytest.raises(InvalidMessage):
        kx.worker_key(bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidMessage):
        kx.metrics_key(bad)  # type: ignore[arg-type]


tiles = st.text(alphabet="0123", min_size=19, max_size=19)


@given(tiles, st.sampled_from(list(KeyKind)))
def test_parse_inverts_build(tile: str, kind: KeyKind) -> None:
    assert kx.parse_tile_from_key(kx.tile_key(tile, kind), kind) == tile


@pytest.mark.parametrize(
    ("key", "kind"),
    [
        (f"egcvmap/v1/trips/{REGION}/{TILE}/update", KeyKind.TRIPS),
        (f"egcvmap/v1/trips/{REGION}/*", KeyKind.TRIPS),
        (f"egcvmap/v1/trips/000000000000/{TILE}", KeyKind.TRIPS),  # region not the prefix
        (f"egcvmap/v1/trips/{REGION}/{TILE[:-1]}4", KeyKind.TRIPS),
        (f"egcvmap/v1/trips/{REGION}0/{TILE}", KeyKind.TRIPS),
        (f"egcvmap/v2/trips/{REGION}/{TILE}", KeyKind.TRIPS),
        (f"egcvmap/v1/tiles/{REGION}/{TILE}/update", KeyKind.DIFF),
        (f"egcvmap/v1/tiles/{REGION}/{TILE}", KeyKind.UPDATE),
        (f"/egcvmap/v1/errors/{REGION}/{TILE}", KeyKind.ERRORS),
        ("", KeyKind.INGEST),
    ],
)
def test_parse_rejects(key: str, kind: KeyKind) -> None:
    with pytest.raises(InvalidMessage) as info:
        kx.parse_tile_from_key(key, kind)
    assert info.value.field == "key"


@given(st.text(max_size=80), st.sampled_from(list(KeyKind)))
def test_parse_only_raises_invalid_message(key: str, kind: KeyKind) -> None:
    try:
        tile = kx.parse_tile_from_key(key, kind)
    except InvalidMessage:
        return
    assert key == kx.tile_key(tile, kind)


def test_worker_keys_parse() -> None:
    assert kx.parse_worker_from_key(kx.worker_key("w7")) == "w7"
    assert kx.parse_worker_from_key(kx.metrics_key("w7"), metrics=True) == "w7"
    for bad in ("egcvmap/v1/workers/w7/metrics", "egcvmap/v1/workers/", "egcvmap/v1/workers/a/b"):
        with pytest.raises(InvalidMessage):
            kx.parse_worker_from_key(bad)
    assert kx.WORKERS_ALL_KEY == "egcvmap/v1/workers/*"
    assert kx.METRICS_ALL_KEY == "egcvmap/v1/workers/*/metrics"
