"""Per-tile timeline of a recording: versions, trips, fusion latency, element changes, mAP.

Built from the recorded outputs and decision events alone (no fusion is run). With ground
truth (WGS84 element files), each version is also scored: Chamfer mAP of the version's
elements against the truth in the tile's own frame (``evaluation.evaluate``).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from egcvmap_stream import codec
from egcvmap_stream.decision_records import FUSION_KIND, CompletionEvent, PollEvent, decode_event
from egcvmap_stream.domain import MapElement
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import RecordedMessage
from egcvmap_stream.tiles import TileFrame, is_tile_key


@dataclass(slots=True)
class VersionRow:
    version: int
    created_at_ns: int
    trips: int
    new_trips: int
    elements: int
    added: int = 0
    removed: int = 0
    modified: int = 0
    trigger: str | None = None
    fusion_latency_ms: float | None = None  # request (poll) to result handed back
    fusion_ms: float | None = None  # the fuser's own time
    map_percent: float | None = None  # None: no ground truth given, or none in the tile


@dataclass(slots=True)
class TileTimeline:
    tile: str
    versions: list[VersionRow] = field(default_factory=list)
    inputs: int = 0
    refused: dict[str, int] = field(default_factory=lambda: defaultdict(int))


def build_timelines(messages: Iterable[RecordedMessage],
                    ground_truth_lonlat: Sequence[MapElement] | None = None) -> dict[str, TileTimeline]:
    """Timelines of every tile with recorded inputs or outputs, by tile."""
    timelines: dict[str, TileTimeline] = {}
    polls: dict[tuple[str, int], PollEvent] = {}
    completions: dict[tuple[str, int], tuple[CompletionEvent, PollEvent | None]] = {}
    previous_trips: dict[str, set[str]] = defaultdict(set)

    def timeline(tile: str) -> TileTimeline:
        return timelines.setdefault(tile, TileTimeline(tile))

    for message in messages:
        kind, topic = message.kind, message.topic
        if kind == MessageKind.TRIP_BATCH:
            tile = topic.rsplit("/", 1)[-1]
            if is_tile_key(tile):  # payloads on keys naming no tile show as refused only
                timeline(tile).inputs += 1
        elif kind == FUSION_KIND:
            event = decode_event(message.payload)
            if isinstance(event, PollEvent) and event.request_id is not None:
                polls[(event.tile, event.request_id)] = event
            elif isinstance(event, CompletionEvent) and event.version is not None:
                completions[(event.tile, event.version)] = (event, polls.get((event.tile, event.request_id)))
        elif kind == MessageKind.ERROR_REPORT:
            try:
                report = codec.decode_error_report(message.payload)
            except InvalidMessage:
                continue
            tile = report.key.rsplit("/", 1)[-1]
            timeline(tile if is_tile_key(tile) else "(no tile)").refused[report.reason] += 1
        elif kind == MessageKind.TILE_UPDATE and topic.endswith("/update"):
            update = codec.decode_tile_update(message.payload)
            trips = set(update.trip_ids)
            row = VersionRow(update.version, update.created_at_ns, len(trips),
                             len(trips - previous_trips[update.tile]), len(update.elements))
            previous_trips[update.tile] = trips
            done = completions.get((update.tile, update.version))
            if done is not None:
                event, poll = done
                row.fusion_ms = event.fusion_ms
                if poll is not None:
                    row.trigger = poll.trigger
                    row.fusion_latency_ms = (event.now_ns - poll.now_ns) / 1e6
            if ground_truth_lonlat is not None:
                row.map_percent = version_map_percent(update.tile, update.elements, ground_truth_lonlat)
            timeline(update.tile).versions.append(row)
        elif kind == MessageKind.TILE_DIFF and topic.endswith("/diff"):
            diff = codec.decode_tile_diff(message.payload)
            rows = timeline(diff.tile).versions
            if rows and rows[-1].version == diff.to_version:
                rows[-1].added, rows[-1].removed, rows[-1].modified = (len(diff.added), len(diff.removed),
                                                                       len(diff.modified))
    return dict(sorted(timelines.items()))


def version_map_percent(
    tile: str, elements: Sequence[MapElement], truth_lonlat: Sequence[MapElement]
) -> float | None:
    """Chamfer mAP (percent) in the tile's frame, the truth clipped to the tile; None where the
    tile holds no ground truth."""
    from egcvmap_stream.evaluation import EvalConfig, evaluate

    frame = TileFrame(tile)
    truth = [e.with_points(frame.to_local(e.points)) for e in truth_lonlat]
    predicted = [e.with_points(frame.to_local(e.points)) for e in elements]
    result = evaluate([truth], [predicted], EvalConfig.for_tiles([frame.bounds_m]))
    return result.mean_ap if sum(result.num_gt.values()) else None


def read_ground_truth(path: str | Path) -> list[MapElement]:
    """WGS84 elements of one element file, or of every ``*.tsv`` file under a directory."""
    from egcvmap_stream.datasets import read_element_file

    root = Path(path)
    files = sorted(root.rglob("*.tsv")) if root.is_dir() else [root]
    elements: list[MapElement] = []
    for file in files:
        elements.extend(read_element_file(file))
    return elements


def format_timelines(timelines: dict[str, TileTimeline], start_ns: int | None) -> str:
    lines: list[str] = []
    for timeline in timelines.values():
        refused = ", ".join(f"{k} {v}" for k, v in sorted(timeline.refused.items())) or "none"
        lines.append(f"tile {timeline.tile}: {timeline.inputs} trip payloads, {len(timeline.versions)} "
                     f"versions, refused: {refused}")
        lines.append("  version  t_s       trips  new  elements  +   -   ~   trigger    latency_ms  "
                     "fusion_ms  mAP")
        for row in timeline.versions:
            t = (row.created_at_ns - start_ns) / 1e9 if start_ns is not None else row.created_at_ns / 1e9
            latency = "" if row.fusion_latency_ms is None else f"{row.fusion_latency_ms:.1f}"
            fusion = "" if row.fusion_ms is None else f"{row.fusion_ms:.1f}"
            score = "" if row.map_percent is None else f"{row.map_percent:.1f}"
            lines.append(f"  {row.version:<8} {t:<9.3f} {row.trips:<6} {row.new_trips:<4} {row.elements:<9} "
                         f"{row.added:<3} {row.removed:<3} {row.modified:<3} {row.trigger or '':<10} "
                         f"{latency:<11} {fusion:<10} {score}")
    return "\n".join(lines)
