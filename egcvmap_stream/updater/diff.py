"""Diffs between tile versions, and applying them (what planners do with a replica).

Elements are identified by ``element_id``; a version's elements are held sorted by id
(the canonical order). ``apply_diff(a, diff_updates(a, b)) == b`` whenever ``b`` is the
version after ``a`` (``b.parent_version == a.version``) with the same fuser and model id:
a ``TileDiff`` does not carry those two, so they are taken over from ``a``.
Version 0 is the empty map a tile has before its first version (``empty_update``); the
first version's diff is from version 0, and its ``parent_version`` is None.
"""

from __future__ import annotations

from egcvmap_stream.domain import MapElement, TileDiff, TileUpdate
from egcvmap_stream.errors import EgcvmapError
from egcvmap_stream.updater.hashing import content_hash_mm


class DiffMismatch(EgcvmapError):
    """A diff that does not apply to the given state (other tile or version, unknown ids)."""


EMPTY_CONTENT_HASH = content_hash_mm([])


def empty_update(tile: str, fuser: str = "", model_id: str = "") -> TileUpdate:
    """Version 0 of ``tile``: no elements, no trips; the base the first diff applies to."""
    return TileUpdate(tile, 0, None, 0, (), fuser, model_id, EMPTY_CONTENT_HASH, ())


def diff_updates(a: TileUpdate, b: TileUpdate) -> TileDiff:
    """The change from ``a`` to ``b`` of the same tile: added, removed ids, modified.

    An element is modified when its id is in both and anything about it differs (class,
    points, score or support, compared exactly). Ids in ``removed`` are sorted.
    """
    if a.tile != b.tile:
        raise DiffMismatch(f"diff between tiles {a.tile} and {b.tile}")
    old = _by_id(a, "a")
    new = _by_id(b, "b")
    added = tuple([e for e in b.elements if e.element_id not in old])
    removed = tuple(sorted([i for i in old if i not in new]))
    # the same object is the same element (its points are finite: equal to themselves)
    modified = tuple([e for e in b.elements if e.element_id in old
                      and old[e.element_id] is not e and not old[e.element_id].same_as(e)])
    return TileDiff(
        tile=b.tile,
        from_version=a.version,
        to_version=b.version,
        created_at_ns=b.created_at_ns,
        added=added,
        removed=removed,
        modified=modified,
        content_hash=b.content_hash,
        trip_ids=b.trip_ids,
    )


def apply_diff(state: TileUpdate, diff: TileDiff) -> TileUpdate:
    """``state`` with ``diff`` applied; pure. Raises ``DiffMismatch`` when it does not apply."""
    if diff.tile != state.tile:
        raise DiffMismatch(f"diff for tile {diff.tile} applied to tile {state.tile}")
    if diff.from_version != state.version:
        raise DiffMismatch(
            f"tile {state.tile}: diff from version {diff.from_version} applied to version {state.version}"
        )
    elements = _by_id(state, "state")
    for element_id in diff.removed:
        if elements.pop(element_id, None) is None:
            raise DiffMismatch(
                f"tile {state.tile}: removed element {element_id} is not in version {state.version}"
            )
    for e in diff.modified:
        if e.element_id not in elements:
            raise DiffMismatch(f"tile {state.tile}: modified element {e.element_id} is not in the state")
        elements[e.element_id] = e
    for e in diff.added:
        if e.element_id is None or e.element_id in elements or e.element_id in diff.removed:
            raise DiffMismatch(f"tile {state.tile}: added element {e.element_id} has no fresh id")
        elements[e.element_id] = e
    return TileUpdate(
        tile=state.tile,
        version=diff.to_version,
        parent_version=diff.from_version or None,  # version 1 has no parent
        created_at_ns=diff.created_at_ns,
        trip_ids=diff.trip_ids,
        fuser=state.fuser,
        model_id=state.model_id,
        content_hash=diff.content_hash,
        elements=tuple(elements[i] for i in sorted(elements)),
    )


def _by_id(update: TileUpdate, name: str) -> dict[str, MapElement]:
    out: dict[str, MapElement] = {}
    for e in update.elements:
        if e.element_id is None or e.element_id in out:
            raise DiffMismatch(f"tile {update.tile}: {name} has a missing or repeated element id")
        out[e.element_id] = e
    return out
