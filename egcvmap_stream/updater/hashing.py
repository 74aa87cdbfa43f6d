"""Quantisation of published elements and the content hash of a tile version.

Published coordinates are whole millimetres in the tile-local frame and scores whole
multiples of 1e-4, so the content hash is a function of integers only and a receiver can
recompute it from the WGS84 update (``content_hash_of_update``).

Canonical encoding (all integers big-endian), hashed with SHA-256, hex digest:

* the 24 bytes ``b"egcvmap-tile-content-v1\\n"``, then the element count as uint32;
* per element, sorted by ``element_id`` (code point order): the id and the class wire
  name, each as uint32 byte length + UTF-8 bytes; the point count as uint32; each point's
  ``x_mm, y_mm`` as int64 (``rint(1000 * metres)``, ties to even, tile-local frame); the
  score as int64 ``rint(10000 * score)`` (-1 when absent); the support as int64 (-1 when
  absent).
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from typing import cast

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import FloatArray, MapElement, TileUpdate
from egcvmap_stream.tiles import TileFrame

MM_PER_M = 1000
SCORE_SCALE = 10_000
_HEADER = b"egcvmap-tile-content-v1\n"

#: ``(element_id, class wire name, points_mm (N, 2) int64, score, support)``
HashEntry = tuple[str, str, NDArray[np.int64], float | None, int | None]


def points_mm(points_m: NDArray[np.float64]) -> NDArray[np.int64]:
    """Metres -> whole millimetres, ``rint`` (ties to even)."""
    return np.rint(np.asarray(points_m, dtype=np.float64) * MM_PER_M).astype(np.int64)


def quantise_points_m(points_m: NDArray[np.float64]) -> FloatArray:
    """Round metres to the millimetre (the result is ``mm / 1000`` exactly as float64)."""
    return points_mm(points_m).astype(np.float64) / MM_PER_M


def quantise_score(score: float | None) -> float | None:
    return None if score is None else round(score * SCORE_SCALE) / SCORE_SCALE  # round: ties to even, as rint


def _score_int(score: float | None) -> int:
    return -1 if score is None else round(score * SCORE_SCALE)


def _text(value: str) -> bytes:
    raw = value.encode("utf-8")
    return struct.pack(">I", len(raw)) + raw


def content_hash_mm(elements: Sequence[HashEntry]) -> str:
    """Content hash of ``HashEntry`` tuples (the module docstring's encoding)."""
    h = hashlib.sha256()
    h.update(_HEADER)
    h.update(struct.pack(">I", len(elements)))
    for element_id, cls_name, pts_mm, score, support in sorted(elements, key=lambda e: e[0]):
        h.update(_text(element_id))
        h.update(_text(cls_name))
        pts = np.asarray(pts_mm, dtype=np.int64).reshape(-1, 2)
        h.update(struct.pack(">I", len(pts)))
        h.update(pts.astype(">i8").tobytes())
        h.update(struct.pack(">qq", _score_int(score), -1 if support is None else int(support)))
    return h.hexdigest()


def content_hash_local(elements_m: Sequence[MapElement]) -> str:
    """Content hash of elements in tile-local metres (each must carry an ``element_id``)."""
    if not elements_m:
        return content_hash_mm([])
    ids = [e.element_id for e in elements_m]
    if None in ids:
        raise ValueError("content hash needs an element_id on every element")
    # The whole encoding packed at once: the bytes content_hash_mm writes entry by entry, in
    # the same order (by id, equal ids as given).
    order = [k for _, k in sorted(zip(ids, range(len(ids)), strict=True))]
    ordered = [elements_m[k] for k in order]
    names = list(map(str.encode, cast("list[str]", [ids[k] for k in order])))  # none is None
    classes = list(map(str.encode, [e.cls for e in ordered]))  # a str enum encodes its value
    sizes = np.array(list(map(len, [e.points for e in ordered])), dtype=np.int64)
    mm = points_mm(np.concatenate([e.points for e in ordered])).ravel().tolist()  # rounding is point by point
    scores = np.array([np.nan if e.score is None else e.score for e in ordered])
    score_ints = np.where(np.isnan(scores), -1, np.rint(scores * SCORE_SCALE)).astype(np.int64).tolist()
    supports = [-1 if e.support is None else e.support for e in ordered]
    ends = (2 * np.cumsum(sizes)).tolist()
    starts = [0, *ends[:-1]]
    name_lens, cls_lens, counts = list(map(len, names)), list(map(len, classes)), sizes.tolist()
    fmt = [">I", *[f"I{a}sI{b}sI{2 * c}qqq" for a, b, c in zip(name_lens, cls_lens, counts, strict=True)]]
    values: list[object] = [len(ordered)]
    for name, cls, name_len, cls_len, count, a, b, score, support in zip(
            names, classes, name_lens, cls_lens, counts, starts, ends, score_ints, supports, strict=True):
        values += (name_len, name, cls_len, cls, count)
        values += mm[a:b]
        values += (score, support)
    return hashlib.sha256(_HEADER + struct.pack("".join(fmt), *values)).hexdigest()


def content_hash_of_update(update: TileUpdate) -> str:
    """Recompute a received update's content hash from its WGS84 elements.

    Converts lon/lat back to the tile's local metres (``TileFrame(update.tile).to_local``)
    and rounds to the millimetre: exact, because the published values were whole
    millimetres before conversion and the round trip errs by nanometres.
    """
    frame = TileFrame(update.tile)
    return content_hash_mm([_entry(e, frame.to_local(e.points)) for e in update.elements])


def _entry(element: MapElement, points_m: FloatArray) -> HashEntry:
    return _entry_mm(element, points_mm(points_m))


def _entry_mm(element: MapElement, pts_mm: NDArray[np.int64]) -> HashEntry:
    if element.element_id is None:
        raise ValueError("content hash needs an element_id on every element")
    return element.element_id, element.cls.value, pts_mm, element.score, element.support
