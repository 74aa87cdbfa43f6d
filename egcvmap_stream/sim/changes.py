"""Map changes: a repainted world that trips see from some point on.

A change is drawn among the configured kinds that the layout allows inside a focus area
(the tile of a scene, or one tile of a district), so it is always visible there:
a lane divider shifted sideways or removed, a crosswalk added (at a free stretch of road)
or removed, a stop line moved back from its junction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import ElementClass, FloatArray, MapElement
from egcvmap_stream.geometry import Box
from egcvmap_stream.sim.config import ChangeConfig
from egcvmap_stream.sim.markings import Marking, ground_truth, offset_polyline

#: A divider takes part in a change only with at least this much of it inside the focus, metres.
MIN_INSIDE_M = 10.0


@dataclass(frozen=True, slots=True, eq=False)
class MapChange:
    """What changed. ``removed``/``added`` are the affected elements clipped to the focus area,
    in the frame of the container (tile metres for scenes, district metres for districts)."""

    kind: str
    description: str
    removed: tuple[MapElement, ...]
    added: tuple[MapElement, ...]
    at_trip: int | None = None  # scenes: first trip index that sees the change
    at_ns: int | None = None  # districts: time from which trips see it
    tiles: tuple[str, ...] = ()  # districts: tiles whose ground truth changed


@dataclass(frozen=True, slots=True, eq=False)
class AppliedChange:
    """The changed world and what changed in it (``at_*`` fields are filled by the caller)."""

    markings: tuple[Marking, ...]
    change: MapChange


def _inside(points: FloatArray, focus: Box) -> np.ndarray:
    return (
        (points[:, 0] >= focus[0])
        & (points[:, 0] <= focus[2])
        & (points[:, 1] >= focus[1])
        & (points[:, 1] <= focus[3])
    )


def apply_change(
    markings: Sequence[Marking],
    candidates: Sequence[Marking],
    rng: np.random.Generator,
    cfg: ChangeConfig,
    focus: Box,
) -> AppliedChange | None:
    """Draw one change visible in ``focus``; ``None`` if the layout allows none of ``cfg.kinds``."""
    dividers = [
        i
        for i, m in enumerate(markings)
        if m.role in ("lane", "centre") and _inside(m.points, focus).sum() >= MIN_INSIDE_M
    ]
    crosswalks = [
        i
        for i, m in enumerate(markings)
        if m.cls is ElementClass.CROSSWALK and _inside(m.points, focus).all()
    ]
    stops = [i for i, m in enumerate(markings) if m.role == "stop" and _inside(m.points, focus).all()]
    fresh = [c for c in candidates if _inside(c.points, focus).all()]
    options = {
        "divider_shifted": dividers,
        "divider_removed": [i for i in dividers if markings[i].role == "lane"],
        "crosswalk_added": list(range(len(fresh))),
        "crosswalk_removed": crosswalks,
        "stop_line_moved": stops,
    }
    kinds = [k for k in cfg.kinds if options[k]]
    if not kinds:
        return None
    kind = kinds[int(rng.integers(len(kinds)))]
    pick = options[kind][int(rng.integers(len(options[kind])))]
    world = list(markings)
    old: list[Marking] = []
    new: list[Marking] = []
    if kind == "crosswalk_added":
        new.append(fresh[pick])
        world.append(fresh[pick])
        text = "crosswalk added"
    else:
        m = world[pick]
        old.append(m)
        if kind == "divider_shifted":
            d = float(rng.choice([-1.0, 1.0])) * cfg.shift_m
            moved = Marking(m.cls, m.role, offset_polyline(m.points, d), m.away)
            text = f"{m.role} divider shifted {abs(d):.2f} m to the {'left' if d > 0 else 'right'}"
        elif kind == "stop_line_moved":
            dist = float(rng.uniform(*cfg.stop_line_move_m))
            away = np.asarray(m.away if m.away is not None else (0.0, 0.0))
            moved = Marking(m.cls, m.role, m.points + away * dist, m.away)
            text = f"stop line moved {dist:.2f} m back from the junction"
        else:
            moved = None
            text = "lane divider removed" if kind == "divider_removed" else "crosswalk removed"
        if moved is None:
            del world[pick]
        else:
            world[pick] = moved
            new.append(moved)
        if cfg.remnant_visibility > 0:  # the old paint is ground off, not gone
            world.append(Marking(m.cls, "clutter", m.points, None, 1.0 - cfg.remnant_visibility))
    change = MapChange(kind, text, ground_truth(old, focus), ground_truth(new, focus))
    return AppliedChange(tuple(world), change)
