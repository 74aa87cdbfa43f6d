"""What the demo measures, computed from what it saw: no I/O, no clocks.

The demo's orchestrator logs every trip it sent (with the wall time it sent it) and every
change the planner applied (with the wall time it arrived); this module turns that log and
the simulated district's ground truth into the summary: accuracy over time for the running
fuser and for a single vehicle, how many trips the map took to reflect the real change,
trip-to-planner latency, and diff churn.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from egcvmap_stream.domain import MapElement, TileUpdate, TripBatch
from egcvmap_stream.evaluation import EvalConfig, EvalResult, evaluate
from egcvmap_stream.geometry import chamfer_distance, resample
from egcvmap_stream.sim.district import District
from egcvmap_stream.tiles import TileFrame

#: A replica element within this Chamfer distance of a changed ground-truth element
#: counts as showing it (half the smallest simulated shift, 1.2 m).
REFLECT_TOLERANCE_M = 0.6
_REFLECT_POINTS = 20


@dataclass(frozen=True, slots=True)
class SentBatch:
    """One tile batch the fleet put on the wire."""

    trip_index: int
    sim_time_ns: int  # the simulated capture time: which ground truth it saw
    sent_wall_ns: int
    batch: TripBatch


@dataclass(frozen=True, slots=True)
class PlannerEvent:
    """One change the planner applied to its replica of a tile."""

    received_wall_ns: int
    tile: str
    version: int
    added: int
    removed: int
    modified: int
    resynced: bool
    update: TileUpdate


@dataclass(slots=True)
class DemoLog:
    sent: list[SentBatch] = field(default_factory=list)
    planner: list[PlannerEvent] = field(default_factory=list)
    # (trips sent, sim time, area mAP of the planner's replicas, area mAP of single trips)
    progress: list[tuple[int, int, float, float]] = field(default_factory=list)


def to_local(tile: str, elements: Sequence[MapElement]) -> list[MapElement]:
    frame = TileFrame(tile)
    return [e.with_points(frame.to_local(e.points)) for e in elements]


def present_classes_map(result: EvalResult) -> float:
    """mAP over the classes the ground truth has (a tile without stop lines is not 0 for them)."""
    present = [ap for cls, ap in result.ap.items() if result.num_gt.get(cls, 0) > 0]
    return float(np.mean(present)) if present else float("nan")


def tiles_eval_config(tiles: Sequence[str]) -> EvalConfig:
    """The evaluation of these tiles' maps, each in its own frame: ground truth clipped to each
    tile's own bounds (a z19 tile is not the simulator's 60 m scene), predictions as given."""
    return EvalConfig.for_tiles([TileFrame(t).bounds_m for t in tiles])


def area_map(district: District, at_ns: int | None, maps_local: dict[str, list[MapElement]]) -> float:
    """Dataset-level mAP over every tile of the district (tiles without a map count as empty)."""
    gts = [list(district.ground_truth_tile(t, at_ns)) for t in district.tiles]
    preds = [maps_local.get(t, []) for t in district.tiles]
    return evaluate(gts, preds, tiles_eval_config(district.tiles)).mean_ap


def _shows(replica: Sequence[MapElement], element: MapElement) -> bool:
    ref = resample(element.points, _REFLECT_POINTS, element.cls.is_closed)
    for candidate in replica:
        if candidate.cls is not element.cls:
            continue
        pts = resample(candidate.points, _REFLECT_POINTS, candidate.cls.is_closed)
        if chamfer_distance(pts, ref) <= REFLECT_TOLERANCE_M:
            return True
    return False


def reflects_change(district: District, tile: str, replica_local: Sequence[MapElement]) -> bool:
    """True when the replica shows every added element and none of the removed ones."""
    change = district.change
    assert change is not None
    frame = TileFrame(tile)
    bounds = frame.bounds_m

    def in_tile(e: MapElement) -> MapElement | None:
        pts = frame.to_local(district.frame.to_lonlat(e.points))
        inside = (pts[:, 0] >= bounds[0]) & (pts[:, 0] <= bounds[2]) & (pts[:, 1] >= bounds[1]) & (
            pts[:, 1] <= bounds[3])
        return e.with_points(pts) if inside.mean() >= 0.5 else None

    added = [x for x in (in_tile(e) for e in change.added) if x is not None]
    removed = [x for x in (in_tile(e) for e in change.removed) if x is not None]
    if not added and not removed:
        return True
    return all(_shows(replica_local, e) for e in added) and not any(_shows(replica_local, e) for e in removed)


def trips_to_reflect(district: District, log: DemoLog) -> dict[str, int | None]:
    """Per changed tile: post-change trips in the window of the first version that shows the change.

    ``None`` when no version showed it by the end of the run.
    """
    change = district.change
    if change is None or change.at_ns is None:
        return {}
    post_change = {
        s.batch.trip_id for s in log.sent if s.sim_time_ns >= change.at_ns
    }
    out: dict[str, int | None] = {}
    for tile in change.tiles:
        out[tile] = None
        for event in log.planner:
            if event.tile != tile:
                continue
            n_new = sum(1 for t in event.update.trip_ids if t in post_change)
            if n_new and reflects_change(district, tile, to_local(tile, event.update.elements)):
                out[tile] = n_new
                break
    return out


def latencies_ms(log: DemoLog) -> list[float]:
    """Trip-to-planner latency: a batch put on the wire until the planner holds a version with it."""
    sent_at = {(s.batch.tile, s.batch.trip_id): s.sent_wall_ns for s in log.sent}
    seen: set[tuple[str, str]] = set()
    out: list[float] = []
    for event in log.planner:
        for trip_id in event.update.trip_ids:
            key = (event.tile, trip_id)
            if key in seen or key not in sent_at:
                continue
            seen.add(key)
            out.append((event.received_wall_ns - sent_at[key]) / 1e6)
    return out


def churn(log: DemoLog, window_trips: int, exclude_tiles: Sequence[str] = ()) -> tuple[float, int]:
    """Mean share of elements a steady-state diff touches, and how many versions it averages.

    Steady state: the window is full and the tile is not one the map change touched.
    """
    fractions = [
        (e.added + e.removed + e.modified) / max(1, len(e.update.elements))
        for e in log.planner
        if len(e.update.trip_ids) >= window_trips and e.tile not in exclude_tiles and not e.resynced
    ]
    return (float(np.mean(fractions)) if fractions else float("nan")), len(fractions)


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def tile_timelines(district: District, log: DemoLog,
                   on_tile: Callable[[int, int], None] = lambda done, total: None
                   ) -> dict[str, dict[str, object]]:
    """Per tile: versions, and mAP over time for the fused replica and for single trips.

    ``on_tile(done, total)`` is called after each tile (the slow part of the summary)."""
    out: dict[str, dict[str, object]] = {}
    sim_time_of = {s.batch.trip_id: s.sim_time_ns for s in log.sent}
    for index, tile in enumerate(district.tiles):
        if index:
            on_tile(index, len(district.tiles))
        config = tiles_eval_config([tile])
        fused: list[dict[str, object]] = []
        for event in (e for e in log.planner if e.tile == tile):
            newest = max((sim_time_of.get(t, 0) for t in event.update.trip_ids), default=0)
            gt = district.ground_truth_tile(tile, newest)
            value = present_classes_map(evaluate([list(gt)], [to_local(tile, event.update.elements)], config))
            fused.append({"version": event.version, "trips": len(event.update.trip_ids),
                          "elements": len(event.update.elements), "mAP": _round(value)})
        single: list[dict[str, object]] = []
        for sent in (s for s in log.sent if s.batch.tile == tile):
            gt = district.ground_truth_tile(tile, sent.sim_time_ns)
            value = present_classes_map(evaluate([list(gt)], [to_local(tile, sent.batch.elements)], config))
            single.append({"trip_index": sent.trip_index, "mAP": _round(value)})
        out[tile] = {
            "versions": len(fused),
            "final_version": fused[-1]["version"] if fused else None,
            "fused_mAP_over_versions": fused,
            "single_trip_mAP_over_trips": single,
        }
    return out


def _round(value: float) -> float | None:
    return None if not np.isfinite(value) else round(float(value), 2)
