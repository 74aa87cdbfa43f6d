"""Quantisation and content hashes: the worker's hash equals the one a planner recomputes."""

from __future__ import annotations

import hashlib
import struct
from dataclasses import replace

import numpy as np
import pytest
from updater_scenes import drive_once, random_trip_batch

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.tiles import TileFrame, tile_of
from egcvmap_stream.updater import UpdaterConfig, content_hash_local, content_hash_of_update
from egcvmap_stream.updater.hashing import points_mm, quantise_points_m, quantise_score


def _spec_hash(entries: list[tuple[str, str, list[tuple[int, int]], int, int]]) -> str:
    """The encoding as the schema documentation words it, written out independently."""
    h = hashlib.sha256(b"egcvmap-tile-content-v1\n" + struct.pack(">I", len(entries)))
    for element_id, cls, pts, score, support in sorted(entries):
        for text in (element_id, cls):
            raw = text.encode()
            h.update(struct.pack(">I", len(raw)) + raw)
        h.update(struct.pack(">I", len(pts)))
        for x, y in pts:
            h.update(struct.pack(">qq", x, y))
        h.update(struct.pack(">qq", score, support))
    return h.hexdigest()


def test_hash_follows_the_documented_encoding() -> None:
    elements = [
        MapElement(ElementClass.STOP_LINE, [[1.0, -2.5], [1.0, 3.25]], 0.87654, "b", 4),
        MapElement(ElementClass.CROSSWALK, [[0.0, 0.0], [2.0, 0.0], [2.0, -1.001]], None, "a", None),
    ]
    expected = _spec_hash([
        ("b", "stop_line", [(1000, -2500), (1000, 3250)], 8765, 4),
        ("a", "crosswalk", [(0, 0), (2000, 0), (2000, -1001)], -1, -1),
    ])
    assert content_hash_local(elements) == expected
    assert content_hash_local(list(reversed(elements))) == expected  # order-free


def test_hash_of_many_elements_follows_the_documented_encoding() -> None:
    rng = np.random.default_rng(7)
    classes = list(ElementClass)
    names = ["b", "a", "ä-1", "\u6771-2", "a-10", "a-9", ""]
    elements, entries = [], []
    for k, name in enumerate(names):
        mm = rng.integers(-90_000, 90_000, size=(int(rng.integers(2, 7)), 2))
        score = None if k % 3 == 0 else float(rng.integers(0, 10_001)) / 10_000
        support = None if k % 4 == 1 else int(rng.integers(0, 50))
        elements.append(MapElement(classes[k % 3], mm / 1000.0, score, name, support))
        entries.append((name, classes[k % 3].value, [tuple(p) for p in mm.tolist()],
                        -1 if score is None else round(score * 10_000), -1 if support is None else support))
    assert content_hash_local(elements) == _spec_hash(entries)
    with pytest.raises(ValueError, match="element_id"):
        content_hash_local([*elements, MapElement(ElementClass.STOP_LINE, [[0.0, 0.0], [1.0, 0.0]])])


def test_hash_changes_with_every_field() -> None:
    base = MapElement(ElementClass.STOP_LINE, [[1.0, 2.0], [3.0, 4.0]], 0.5, "x", 3)
    variants = [
        MapElement(ElementClass.LANE_DIVIDER, base.points, 0.5, "x", 3),
        MapElement(base.cls, [[1.0, 2.0], [3.0, 4.001]], 0.5, "x", 3),
        MapElement(base.cls, base.points, 0.5001, "x", 3),
        MapElement(base.cls, base.points, 0.5, "y", 3),
        MapElement(base.cls, base.points, 0.5, "x", 4),
    ]
    hashes = {content_hash_local([base])} | {content_hash_local([v]) for v in variants}
    assert len(hashes) == 6


def test_quantisation_is_to_the_millimetre_and_idempotent() -> None:
    pts = np.array([[0.0004999, -0.0005001], [12.3456, -7.0015]])
    q = quantise_points_m(pts)
    assert points_mm(q).tolist() == [[0, -1], [12346, -7002]]
    assert np.array_equal(quantise_points_m(q), q)
    assert quantise_score(0.123456) == 0.1235
    assert quantise_score(None) is None


@pytest.mark.parametrize("seed", range(4))
def test_planner_recomputes_the_workers_hash_on_random_tiles(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(25):
        lat = float(rng.uniform(-85.0, 85.0))
        lon = float(rng.uniform(-180.0, 180.0))
        tile = tile_of(lon, lat)
        updater = UpdaterConfig().build(tile)
        batch = random_trip_batch(tile, rng, "v", f"t{seed}", 1_000)
        extent = TileFrame(tile).extent(5.0)
        h = extent.size_m / 2
        fused = [
            MapElement(ElementClass.LANE_DIVIDER, rng.uniform(-h, h, (int(rng.integers(2, 30)), 2)),
                       float(rng.uniform(0.5, 1.0)), None, int(rng.integers(1, 10)))
            for _ in range(int(rng.integers(1, 8)))
        ]
        publication = drive_once(updater, batch, fused, 1_000)
        assert publication is not None
        update = publication.update
        assert content_hash_of_update(update) == update.content_hash
        # Survives a re-encoding of the numbers, as through the wire codec.
        rebuilt = replace(update, elements=tuple(
            MapElement(e.cls, np.array(e.points.tolist()), e.score, e.element_id, e.support)
            for e in update.elements
        ))
        assert content_hash_of_update(rebuilt) == update.content_hash
