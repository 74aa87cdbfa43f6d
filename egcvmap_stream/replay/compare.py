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
    """Ids only in one of the two, and for common ids what changed (class, points in metres, score)."""
    frame = TileFrame(tile)
    rec = {e.element_id: e for e in recorded}
    rep = {e.element_id: e for e in replayed}
    lines: list[str] = []
    only_replayed = sorted(str(k) for k in rep.keys() - rec.keys())
    only_recorded = sorted(str(k) for k in rec.keys() - rep.keys())
    if only_replayed:
        lines.append(f"elements only in the replay (added): {', '.join(only_replayed)}")
    if only_recorded:
        lines.append(f"elements only in the recording (removed): {', '.join(only_recorded)}")
    moved: list[tuple[float, str]] = []
    for key in sorted(rec.keys() & rep.keys(), key=str):
        a, b = rec[key], rep[key]
        if a.cls is not b.cls:
            lines.append(f"element {key}: class {a.cls.value} recorded, {b.cls.value} replayed")
            continue
        shift = _displacement_m(frame.to_local(a.points), frame.to_local(b.points))
        score_change = abs((a.score or 0.0) - (b.score or 0.0))
        if shift > 0 or score_change > 0 or a.support != b.support:
            moved.append((shift, f"{key} ({a.cls.value}): {shift:.3f} m, score {a.score} -> {b.score}, "
                                 f"support {a.support} -> {b.support}"))
    if moved:
        moved.sort(key=lambda m: -m[0])
        lines.append(f"{len(moved)} common elements differ; max point displacement {moved[0][0]:.3f} m")
        lines.extend(f"  {text}" for _, text in moved[:5])
    return lines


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
