"""Where a demo's published map differs from the offline fusion of each tile's final window, and why.

Takes a demo's output directory (``egcvmap demo --out DIR``) and replays its recording
(``DIR/demo.mcap``) through the workers' updater core exactly as ``egcvmap replay --check``
does, stopping with the divergence if it is not identical. The fuser's output behind each
tile's last version is the offline fusion of that tile's final window (the figure
``summary.json`` reports under ``offline_fusion_of_final_windows``); the replayed updater
holds that version's elements, its held elements and every existence test. Each tile's
final published map is compared with its offline fusion and each difference attributed to
the publication rule that caused it by ``publication_gap.attribute`` (read its module
docstring for the causes), under the recorded updater configuration. The truth is the
district the demo simulated, made again from the summary's configuration, at its last trip;
per tile, mAP is the summary's (over the classes the tile's truth holds).

For each tile it prints the published and offline mAP (the summary's figures beside them)
and the table of causes with the mAP each costs. ``--verbose`` adds every difference with
the existence test behind it (llr, weighted passes seen of covering, the detection rate
``p1`` it credits now and its class prior), each element's Chamfer distance to the nearest
truth, the evaluation thresholds at which it alone scores as a true positive, its score,
how the final window's trips see it (``recent_sight``: what the existence test and the
geometric hysteresis read), and where it lay in every version (``history``: published,
held, its test's decisions). ``--elements`` lists every
published, offline and held element so.

    .venv/bin/python experiments/demo_gap.py DEMO_OUT [--tiles TILE ...] [--verbose] [--elements]

``--smoke`` first runs a small classical demo into a scratch directory.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from publication_gap import KEPT, Final, Gap, attribute, describe, report
from smoke import SCRATCH, add_smoke_flag, parse_args

from egcvmap_stream.decision_records import FUSION_KIND, CompletionEvent, decode_event
from egcvmap_stream.demo.analysis import present_classes_map, tiles_eval_config
from egcvmap_stream.demo.run import region_corner_centre
from egcvmap_stream.domain import FloatArray, LocalTrip, MapElement, TileExtent
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.evaluation import EVAL_POINTS, EvalConfig, evaluate
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.geometry import resample
from egcvmap_stream.geometry.chamfer import chamfer_distance
from egcvmap_stream.recording import RecordingError, read_messages, read_metadata
from egcvmap_stream.replay.check import Replayer
from egcvmap_stream.replay.recorder import RecordedRun
from egcvmap_stream.replay.runner import build_fuser
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.sim.district import District
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import UpdaterConfig
from egcvmap_stream.updater.evidence import (
    OBSERVED,
    UNCOVERED,
    TripEvidence,
    evidence_and_weights,
    trip_offsets,
)
from egcvmap_stream.updater.existence import Existence, detection_rate, prior_detection_rate
from egcvmap_stream.updater.identity import match_one_to_one
from egcvmap_stream.updater.inputs import trip_observations
from egcvmap_stream.updater.publication import recent_verdicts
from egcvmap_stream.updater.state import PublishedState, UpdaterState
from egcvmap_stream.updater.window import local_trips


class RememberingFuser:
    """A fuser that keeps its last output (the replay fuses one request at a time)."""

    def __init__(self, fuser: Fuser) -> None:
        self._fuser = fuser
        self.last: list[MapElement] = []

    @property
    def name(self) -> str:
        return self._fuser.name

    @property
    def model_id(self) -> str:
        return self._fuser.model_id

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        self.last = list(self._fuser.fuse(trips, extent))
        return self.last


@dataclass(frozen=True, slots=True)
class Replayed:
    """Each replayed tile's final updater state and the fuser's output behind its last version."""

    run: RecordedRun
    states: dict[str, UpdaterState]
    fused: dict[str, list[MapElement]]
    versions: dict[str, list[PublishedState]]  # every version of each tile, oldest first


def replay(recording: Path, tiles: Sequence[str]) -> Replayed:
    """``tiles`` of ``recording`` replayed as ``egcvmap replay --check`` replays them; exits
    with the divergence when the replay is not identical."""
    run = RecordedRun.from_metadata(read_metadata([recording]))
    fuser = RememberingFuser(build_fuser(run))
    replayer = Replayer(run, fuser)
    topics = [t for tile in tiles for t in (f"**/{tile}", f"**/{tile}/*")]
    fused: dict[str, list[MapElement]] = {}
    versions: dict[str, list[PublishedState]] = {t: [] for t in tiles}
    for message in read_messages([recording], topics=topics):
        if not replayer.feed(message):
            break
        if message.kind == FUSION_KIND:
            event = decode_event(message.payload)
            if isinstance(event, CompletionEvent) and event.version is not None:
                fused[event.tile] = fuser.last  # a later unchanged fusion had the same window
                state = replayer.updater_state(event.tile)
                if state is not None and state.latest is not None:
                    versions[event.tile].append(state.latest)
    result = replayer.finish()
    if result.divergence is not None:
        d = result.divergence
        sys.exit(f"demo_gap: {recording}: the replay diverges at tile {d.tile} version {d.version}: {d.what}")
    states = {t: s for t in tiles if (s := replayer.updater_state(t)) is not None and s.latest is not None}
    return Replayed(run, states, fused, versions)


def history(element: MapElement, versions: Sequence[PublishedState], config: UpdaterConfig) -> str:
    """Where ``element`` lay in each version: published (``P``), held under test (``H``) or
    neither (``-``), by the updater's identity matching, with its test's decision whenever
    that status or decision changed (``v12 P+1 llr +3.89``: version 12, published, accepted),
    and ``~`` where the published geometry changed (``v30 P+1~``)."""
    n, match_m = config.identity.resample_points, config.identity.match_distance_m
    steps: list[str] = []
    last: tuple[str, int] | None = None
    shape: MapElement | None = None
    for version in versions:
        tests: Sequence[Existence | None] = version.existence or [None] * len(version.elements_m)
        rows = [("P", e, x) for e, x in zip(version.elements_m, tests, strict=True)]
        rows += [("H", e, x) for e, x in zip(version.held_m, version.held_existence, strict=True)]
        pairs = match_one_to_one([element], [e for _, e, _ in rows], match_m, n)
        status, found, test = ("-", None, None) if not pairs else rows[pairs[0][1]]
        now = (status, 0 if test is None else test.decision)
        moved = status == "P" and shape is not None and found is not None and not (
            found.points.shape == shape.points.shape and bool(np.array_equal(found.points, shape.points)))
        if now != last or moved:
            steps.append(f"v{version.version} {status}" + ("" if test is None else f"{test.decision:+d}")
                         + ("~" if moved else "") + ("" if test is None else f" llr {test.llr:+.2f}"))
            last = now
        shape = found if status == "P" else shape
    return ", ".join(steps)


def district_of(summary: dict) -> District:
    """The district the demo simulated, from its summary's configuration."""
    config = summary["config"]
    lon, lat = region_corner_centre(config["centre_lon"], config["centre_lat"])
    return simulate_district(config["seed"], DistrictConfig(
        centre_lon=lon, centre_lat=lat, tiles_x=config["tiles"][0], tiles_y=config["tiles"][1],
        n_trips=config["trips"], n_vehicles=config["vehicles"]))


def tile_score(truths: list[list[MapElement]], maps: list[list[MapElement]], scoring: EvalConfig) -> float:
    """The summary's per-tile mAP (over the classes the truth holds), averaged over the tiles."""
    values = [present_classes_map(evaluate([truth], [m], scoring))
              for truth, m in zip(truths, maps, strict=True)]
    values = [v for v in values if v == v]
    return sum(values) / len(values) if values else float("nan")


def area_score(truths: list[list[MapElement]], maps: list[list[MapElement]], scoring: EvalConfig) -> float:
    """The summary's area mAP: every tile's elements scored together (``analysis.area_map``)."""
    return evaluate(truths, maps, scoring).mean_ap


def explain(gap: Gap, truth: Sequence[MapElement], config: UpdaterConfig, scoring: EvalConfig) -> str:
    """``describe`` with the detection rate the element's test credits and its class prior, and
    the distance to the truth and score of the element and of its published counterpart."""
    line = describe(gap, config)
    if gap.test is not None:
        p1 = detection_rate(gap.test, gap.element.cls, config.existence)
        line += f" p1 {p1:.2f}, prior {prior_detection_rate(gap.element.cls, config.existence):.2f}"
    line += f"; {'fused' if gap.lost else 'published'} {_versus_truth(gap.element, truth, scoring)}"
    if gap.lost and gap.counterpart is not None:
        line += f", published {_versus_truth(gap.counterpart, truth, scoring)}"
    return line


def _versus_truth(element: MapElement, truth: Sequence[MapElement], scoring: EvalConfig) -> str:
    score = "-" if element.score is None else f"{element.score:.3f}"
    return f"{truth_distance(element, truth):.2f} m from the truth ({true_at(element, truth, scoring)}), " \
        f"score {score}"


def window_evidence(state: UpdaterState, config: UpdaterConfig) -> list[TripEvidence]:
    """The final version's window trips as the updater reads them (oldest first)."""
    assert state.latest is not None
    frame = TileFrame(state.tile)
    extent = frame.extent(config.window.margin_m)
    by_id = {b.trip_id: b for b in state.window}
    trips = local_trips([by_id[t] for t in state.latest.trip_ids if t in by_id], frame.frame)
    n = config.identity.resample_points
    return [TripEvidence.of_trip(trip_observations(t, extent, n), t.coverage_m, extent, config.evidence)
            for t in trips]


def recent_sight(elements: Sequence[MapElement], state: UpdaterState, trips: Sequence[TripEvidence],
                 config: UpdaterConfig) -> str:
    """How the window's trips see each of ``elements``, oldest first (``o`` observed, ``.``
    missed, ``-`` not covered): within ``evidence.observe_distance_m`` (what the existence
    test reads, with the pass weights ``w``: the covered share) and within
    ``publication.move_distance_m``, with how many of the most recent
    ``publication.evidence_trips`` covering trips observed it there: the count the geometric
    hysteresis compares (a fused geometry replaces the published one only when more of them
    observe it, or it grows beyond it). Each trip is laid onto the final published map as
    the updater lays it onto the previous one (``trip_offsets``)."""
    assert state.latest is not None
    n = config.identity.resample_points
    offsets = trip_offsets([t.observations for t in trips], state.latest.elements_m, config.evidence, n)
    radii = (config.evidence.observe_distance_m, config.publication.move_distance_m)
    (far, close), weights = evidence_and_weights(list(elements), trips, offsets, config.evidence, n, radii)
    _, seen = recent_verdicts(close, config.publication)

    def flags(row: NDArray[np.int8]) -> str:
        return "".join("-" if f == UNCOVERED else "o" if f == OBSERVED else "." for f in row.tolist())

    return ", ".join(f"{flags(a)} (w {' '.join(f'{x:.1f}' for x in w.tolist())}) / {flags(b)} ({k} recent)"
                     for a, w, b, k in zip(far, weights, close, seen, strict=True))


def truth_distance(element: MapElement, truth: Sequence[MapElement]) -> float:
    """The Chamfer distance (the evaluation's, unclipped) to the nearest same-class truth element."""

    def outline(e: MapElement) -> FloatArray:
        closed = e.cls.is_closed
        return resample(np.vstack([e.points, e.points[:1]]) if closed else e.points, EVAL_POINTS)

    mine = outline(element)
    return min((chamfer_distance(mine, outline(t)) for t in truth if t.cls is element.cls), default=math.inf)


def true_at(element: MapElement, truth: Sequence[MapElement], scoring: EvalConfig) -> str:
    """The evaluation thresholds at which ``element`` alone is a true positive (clipped and
    matched as ``evaluate`` does), e.g. ``TP@1.0,1.5``; ``FP`` at none."""
    ap_at = evaluate([list(truth)], [[element]], scoring).ap_at.get(element.cls.value, {})
    hits = [f"{t:.1f}" for t, ap in sorted(ap_at.items()) if ap > 0]
    return f"TP@{','.join(hits)}" if hits else "FP"


def existence_text(test: Existence, element: MapElement, config: UpdaterConfig) -> str:
    p1 = detection_rate(test, element.cls, config.existence)
    return f"llr {test.llr:+.2f} seen {test.seen:.1f}/{test.passes:.1f} p1 {p1:.2f} " \
        f"decision {test.decision:+d}"


def list_elements(final: Final, held: Sequence[tuple[MapElement, Existence]], config: UpdaterConfig,
                  scoring: EvalConfig) -> None:
    """Every published, offline and held element: class, score, support, distance to the truth,
    its test, and the published element the updater's identity matching pairs it with."""
    n, match_m = config.identity.resample_points, config.identity.match_distance_m
    pairs = {j: i for i, j, _ in match_one_to_one(final.published, final.offline, match_m, n)}
    rows: list[tuple[str, MapElement, Existence | None, str]] = [
        ("published", p, final.existence[i], f"p{i}") for i, p in enumerate(final.published)]
    rows += [("offline", o, None, f"pairs p{pairs[j]}" if j in pairs else "unpaired")
             for j, o in enumerate(final.offline)]
    rows += [("held", e, x, "") for e, x in held]
    for what, e, test, note in rows:
        score = "-" if e.score is None else f"{e.score:.3f}"
        line = f"    {what:9s} {e.cls.value:12s} score {score} support {e.support} " \
            f"to truth {truth_distance(e, final.truth):5.2f} m {true_at(e, final.truth, scoring):14s} {note}"
        print(line + ("" if test is None else f" ({existence_text(test, e, config)})"))


def make_small_demo(out: Path) -> None:
    """A seconds-long classical demo into ``out`` (the smoke run's input)."""
    from egcvmap_stream.cli import main as cli

    code = cli(["demo", "--out", str(out), "--tiles", "2", "--trips", "8", "--vehicles", "4", "--rate", "8",
                "--fuser", "classical"])
    if code != 0:
        sys.exit(f"demo_gap: --smoke: the demo exited {code}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demo_out", type=Path, nargs="?", help="a demo's output directory (--out)")
    parser.add_argument("--tiles", nargs="+", default=None, metavar="TILE",
                        help="tiles to replay and compare (default: every tile of the district)")
    parser.add_argument("--verbose", action="store_true", help="print every difference")
    parser.add_argument("--elements", action="store_true",
                        help="list every published, offline and held element of each tile")
    add_smoke_flag(parser, demo_out=SCRATCH, verbose=True, elements=True)
    args = parse_args(parser)
    if args.demo_out is None:
        parser.error("DEMO_OUT: a demo's output directory is required")
    if args.smoke:
        make_small_demo(args.demo_out)
    summary_path, recording = args.demo_out / "summary.json", args.demo_out / "demo.mcap"
    for path in (summary_path, recording):
        if not path.is_file():
            parser.error(f"DEMO_OUT: {path} is missing (not a demo's output directory?)")
    try:
        summary = json.loads(summary_path.read_text())
        district = district_of(summary)
    except (ValueError, KeyError, TypeError) as exc:
        parser.error(f"DEMO_OUT: {summary_path} is no demo summary ({type(exc).__name__}: {exc})")
    tiles = list(district.tiles) if args.tiles is None else args.tiles
    unknown = [t for t in tiles if t not in district.tiles]
    if unknown:
        parser.error(f"--tiles: not tiles of the demo's district: {', '.join(unknown)}")
    try:
        replayed = replay(recording, tiles)
    except (InvalidMessage, RecordingError) as exc:  # not replayable here: say why, in one line
        sys.exit(f"demo_gap: {recording}: {exc}")
    config = replayed.run.updater
    scoring = tiles_eval_config(district.tiles)  # each tile's truth is cut to that tile
    final_ns = district.trips[-1].captured_at_ns
    reported = summary.get("offline_fusion_of_final_windows", {}).get("tiles", {})
    print(f"{recording}: {len(replayed.states)} tiles replayed identically, fuser {replayed.run.fuser_name}")
    finals: list[Final] = []
    for tile in tiles:
        state = replayed.states.get(tile)
        if state is None or state.latest is None or tile not in replayed.fused:
            print(f"tile {tile}: never published")
            continue
        latest = state.latest
        final = Final(list(district.ground_truth_tile(tile, final_ns)), list(latest.elements_m),
                      replayed.fused[tile], list(latest.existence))
        held = list(zip(latest.held_m, latest.held_existence, strict=True))
        final.gaps = attribute(final, held, config)
        finals.append(final)
        row = reported.get(tile, {})
        print(f"tile {tile} v{latest.version} ({len(latest.trip_ids)} trips in its window): "
              f"{len(final.published)} published, {len(final.offline)} offline, {len(final.truth)} true, "
              f"{len(held)} held; summary: published {row.get('published_mAP')} mAP, offline "
              f"{row.get('offline_mAP')}")
        if args.verbose:
            trips = window_evidence(state, config)
            for gap in final.gaps:
                print(f"  {explain(gap, final.truth, config, scoring)}")
                if gap.cause == KEPT[1]:  # its fused geometry is the published one
                    continue
                pair = gap.lost and gap.counterpart is not None
                shown = [gap.counterpart, gap.element] if pair and gap.counterpart else [gap.element]
                what = "published, fused" if pair else "fused" if gap.lost else "published"
                print(f"    {what}: {recent_sight(shown, state, trips, config)}")
                print(f"    history: {history(gap.element, replayed.versions[tile], config)}")
        if args.elements:
            list_elements(final, held, config, scoring)
        report(f"tile {tile}", [final], functools.partial(tile_score, scoring=scoring))
    if len(finals) > 1:
        report("the tiles together (area mAP, the summary's overall scoring)", finals,
               functools.partial(area_score, scoring=scoring))


if __name__ == "__main__":
    main()
