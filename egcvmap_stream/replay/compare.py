"""How a replayed output differs from the recorded one, in words a reader can act on."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.distance import cdist

from egcvmap_stream.domain import MapElement, TileDiff, TileUpdate
from egcvmap_stream.tiles import TileFrame


@dataclass(frozen=True, slots=True)
class Divergence:
    """The first place a replay differs from its recording.

    ``what``: a one-line summary; ``details``: one line per differing aspect.
    """

    log_time_ns: int
    tile: str | None
    version: int | None
    what: str
    details: tuple[str, ...] = field(default_factory=tuple)

    def describe(self, start_ns: int | None = None) -> str:
        at = f"t={self.log_time_ns}"
        if start_ns is not None:
            at += f" (+{(self.log_time_ns - start_ns) / 1e9:.3f} s)"
        where = " ".join(p for p in (f"tile {self.tile}" if self.tile else "",
                                     f"version {self.version}" if self.version is not None else "") if p)
        lines = [f"first divergence at {at}{': ' + where if where else ''}: {self.what}"]
        lines.extend(f"  {line}" for line in self.details)
        return "\n".join(lines)


def _displacement_m(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between two polylines' points: pointwise when shapes match, else Hausdorff."""
    if a.shape == b.shape:
        return float(np.max(np.linalg.norm(a - b, axis=1))) if len(a) else 0.0
    d = cdist(a, b)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def element_differences(tile: str, recorded: Sequence[MapElement],
                        replayed: Sequence[MapElement]) -> list[str]:
    """What differs between two element sets, by id and by geometry.

    By id: ids only on one side; for common ids the class, the largest point displacement
    (metres, tile frame), score and support. An id whose elements lie more than
    ``SAME_ELEMENT_M`` apart names two different elements (new ids are handed out in
    order), so these are listed apart. By geometry: how many elements of each side have no
    element of the same class on the other within ``SAME_ELEMENT_M``, and the farthest.
    """
    frame = TileFrame(tile)
    rec = {e.element_id: e for e in recorded}
    rep = {e.element_id: e for e in replayed}
    lines: list[str] = []
    only_replayed = sorted(str(k) for k in rep.keys() - rec.keys())
    only_recorded = sorted(str(k) for k in rec.keys() - rep.keys())
    if only_replayed:
        lines.append(f"ids only in the replay (added): {', '.join(only_replayed)}")
    if only_recorded:
        lines.append(f"ids only in the recording (removed): {', '.join(only_recorded)}")
    moved: list[tuple[float, str]] = []
    renamed: list[str] = []
    for key in sorted(rec.keys() & rep.keys(), key=str):
        a, b = rec[key], rep[key]
        if a.cls is not b.cls:
            renamed.append(f"{key} ({a.cls.value} recorded, {b.cls.value} replayed)")
            continue
        shift = _displacement_m(frame.to_local(a.points), frame.to_local(b.points))
        if shift > SAME_ELEMENT_M:
            renamed.append(f"{key} ({shift:.1f} m apart)")
            continue
        score_change = abs((a.score or 0.0) - (b.score or 0.0))
        if shift > 0 or score_change > 0 or a.support != b.support:
            moved.append((shift, f"{key} ({a.cls.value}): {shift:.3f} m, score {a.score} -> {b.score}, "
                                 f"support {a.support} -> {b.support}"))
    if moved:
        moved.sort(key=lambda m: -m[0])
        lines.append(f"{len(moved)} elements with the same id differ; max point displacement "
                     f"{moved[0][0]:.3f} m")
        lines.extend(f"  {text}" for _, text in moved[:5])
    if renamed:
        lines.append(f"{len(renamed)} ids name different elements: {', '.join(renamed[:8])}"
                     + (" ..." if len(renamed) > 8 else ""))
    extra = _unmatched(frame, replayed, recorded)
    missing = _unmatched(frame, recorded, replayed)
    if extra or missing:
        lines.append(f"by geometry: {len(extra)} replayed elements have no recorded one within "
                     f"{SAME_ELEMENT_M:g} m{_farthest(extra)}, {len(missing)} recorded elements no replayed "
                     f"one{_farthest(missing)}")
    return lines


#: Elements of one class farther apart than this are different elements, not a moved one.
SAME_ELEMENT_M = 5.0


def _unmatched(frame: TileFrame, elements: Sequence[MapElement],
               others: Sequence[MapElement]) -> list[tuple[float, str]]:
    """``(distance to the nearest same-class element of others, description)`` beyond ``SAME_ELEMENT_M``."""
    out = []
    for e in elements:
        points = frame.to_local(e.points)
        candidates = [_displacement_m(points, frame.to_local(o.points)) for o in others if o.cls is e.cls]
        nearest = min(candidates, default=float("inf"))
        if nearest > SAME_ELEMENT_M:
            out.append((nearest, f"{e.element_id} ({e.cls.value})"))
    return out


def _farthest(unmatched: list[tuple[float, str]]) -> str:
    if not unmatched:
        return ""
    distance, what = max(unmatched)
    return f" (farthest {what}: {'none of its class' if distance == float('inf') else f'{distance:.1f} m'})"


def update_differences(recorded: TileUpdate, replayed: TileUpdate) -> list[str]:
    lines: list[str] = []
    for name in ("version", "parent_version", "created_at_ns", "fuser", "model_id", "content_hash"):
        a, b = getattr(recorded, name), getattr(replayed, name)
        if a != b:
            lines.append(f"{name}: recorded {a!r}, replayed {b!r}")
    if recorded.trip_ids != replayed.trip_ids:
        lines.extend(_trip_lines(recorded.trip_ids, replayed.trip_ids))
    lines.extend(element_differences(recorded.tile, recorded.elements, replayed.elements))
    return lines


def diff_differences(recorded: TileDiff, replayed: TileDiff) -> list[str]:
    lines: list[str] = []
    for name in ("from_version", "to_version", "created_at_ns", "content_hash"):
        a, b = getattr(recorded, name), getattr(replayed, name)
        if a != b:
            lines.append(f"{name}: recorded {a!r}, replayed {b!r}")
    for name in ("added", "modified"):
        a_ids = [e.element_id for e in getattr(recorded, name)]
        b_ids = [e.element_id for e in getattr(replayed, name)]
        if a_ids != b_ids:
            lines.append(f"{name} ids: recorded {a_ids}, replayed {b_ids}")
    if recorded.removed != replayed.removed:
        lines.append(f"removed ids: recorded {list(recorded.removed)}, replayed {list(replayed.removed)}")
    if recorded.trip_ids != replayed.trip_ids:
        lines.extend(_trip_lines(recorded.trip_ids, replayed.trip_ids))
    lines.extend(element_differences(recorded.tile, [*recorded.added, *recorded.modified],
                                     [*replayed.added, *replayed.modified]))
    return lines


def _trip_lines(recorded: Sequence[str], replayed: Sequence[str]) -> list[str]:
    extra = [t for t in replayed if t not in recorded]
    missing = [t for t in recorded if t not in replayed]
    if not extra and not missing:
        return ["trip_ids: same trips in another order"]
    return [f"trip_ids: replay adds {extra or 'none'}, lacks {missing or 'none'}"]
