"""Diffs: apply(a, diff(a, b)) == b, diff(a, a) is empty, and long chains through on_fused replay exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from updater_scenes import SECOND, tile_at, to_batch

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileUpdate
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import (
    DiffMismatch,
    UpdaterConfig,
    apply_diff,
    content_hash_of_update,
    diff_updates,
    empty_update,
)

TILE = tile_at(52.52, 13.40)

_coord = st.sampled_from([0.0, 1.5, -2.25, 13.40001, 52.52])
_element = st.builds(
    lambda cls, pts, score, support: (cls, pts, score, support),
    st.sampled_from(list(ElementClass)),
    st.lists(st.tuples(_coord, _coord), min_size=3, max_size=5),
    st.sampled_from([None, 0.5, 0.9]),
    st.sampled_from([None, 1, 4]),
)
_elements = st.dictionaries(st.sampled_from([f"e{i}" for i in range(8)]), _element, max_size=8)


def _update(version: int, parent: int | None, elements: dict, at_ns: int = 0) -> TileUpdate:
    built = tuple(MapElement(c, p, s, i, n) for i, (c, p, s, n) in sorted(elements.items()))
    return TileUpdate(TILE, version, parent, at_ns, (f"trip{version}",), "f", "m", f"hash{version}", built)


@given(_elements, _elements, st.integers(1, 50))
def test_applying_the_diff_gives_the_next_version(a_el: dict, b_el: dict, version: int) -> None:
    a = _update(version, version - 1, a_el, 10)
    b = _update(version + 1, version, b_el, 20)
    diff = diff_updates(a, b)
    assert apply_diff(a, diff) == b
    assert (diff.from_version, diff.to_version, diff.content_hash) == (version, version + 1, b.content_hash)
    changed = {e.element_id for e in diff.added} | set(diff.removed) | {e.element_id for e in diff.modified}
    assert changed == {i for i in set(a_el) | set(b_el) if a_el.get(i) != b_el.get(i)}


@given(_elements)
def test_diff_to_itself_is_empty(a_el: dict) -> None:
    a = _update(3, 2, a_el)
    assert diff_updates(a, a).is_empty


def test_diffs_refuse_the_wrong_base() -> None:
    a = _update(1, None, {"e0": (ElementClass.STOP_LINE, [(0.0, 0.0), (1.0, 0.0)], 0.9, 2)})
    b = _update(2, 1, {})
    diff = diff_updates(a, b)
    with pytest.raises(DiffMismatch):
        apply_diff(b, diff)  # wrong version
    with pytest.raises(DiffMismatch):
        apply_diff(empty_update(tile_at(10.0)), diff)  # wrong tile
    with pytest.raises(DiffMismatch):
        apply_diff(_update(1, None, {}), diff)  # removes an element the base lacks


def _random_map(rng: np.random.Generator, half_m: float, n: int) -> list[MapElement]:
    out = []
    for _ in range(n):
        cls = list(ElementClass)[int(rng.integers(3))]
        centre = rng.uniform(-half_m + 5, half_m - 5, 2)
        if cls.is_closed:
            pts = centre + np.array([[-1.5, -3.0], [1.5, -3.0], [1.5, 3.0], [-1.5, 3.0]])
        else:
            pts = centre + np.cumsum(rng.normal(0, 2.0, (int(rng.integers(2, 6)), 2)), axis=0)
        out.append(MapElement(cls, pts, float(rng.uniform(0.3, 1.0)), None, int(rng.integers(1, 10))))
    return out


@pytest.mark.parametrize("seed", [11, 12])
def test_the_diff_chain_reproduces_every_version(seed: int) -> None:
    """200 re-fusions with random small moves, big moves, births, deaths and score drift."""
    rng = np.random.default_rng(seed)
    half = TileFrame(TILE).extent(5.0).size_m / 2
    updater = UpdaterConfig().build(TILE)
    world = _random_map(rng, half, 12)
    replica = empty_update(TILE, "chain", "chain-1")
    versions: list[TileUpdate] = [replica]
    now = 1_800_000_000 * SECOND
    touched = 0
    for step in range(200):
        now += 10 * SECOND
        for k, e in enumerate(world):
            r = rng.random()
            if r < 0.05:
                world[k] = e.with_points(e.points + rng.normal(0, 2.0, 2))  # big move
            elif r < 0.5:
                world[k] = e.with_points(e.points + rng.normal(0, 0.03, e.points.shape))  # jitter
        if rng.random() < 0.2:
            world.pop(int(rng.integers(len(world))))
        if rng.random() < 0.25 or not world:
            world.extend(_random_map(rng, half, 1))
        world = [MapElement(e.cls, e.points, float(np.clip(e.score + rng.normal(0, 0.1), 0, 1)), None,
                            e.support) for e in world]
        trip = LocalTrip("v", f"t{step}", now, tuple(world))  # trips see what the fuser gives
        assert updater.on_batch(to_batch(TILE, trip), now).accepted
        request = updater.poll(updater.next_deadline_ns() or now)
        assert request is not None
        publication = updater.on_fused(request, world, now + SECOND, "chain", "chain-1")
        assert publication is not None  # the window changed every step
        update, diff = publication.update, publication.diff
        assert update.version == step + 1 and update.parent_version == (step or None)
        assert diff.from_version == replica.version
        replica = apply_diff(replica, diff)
        assert replica == update
        assert content_hash_of_update(replica) == update.content_hash
        touched += len(diff.added) + len(diff.removed) + len(diff.modified)
        versions.append(update)
    assert touched > 200  # the sequence did change the map
    # Diffs between any two versions also compose: a -> b directly equals the chain.
    a, b = versions[37], versions[38]
    assert apply_diff(a, diff_updates(a, b)) == b
    ids = [e.element_id for v in versions for e in v.elements]
    assert len(set(ids)) < len(ids)  # ids persist across versions
