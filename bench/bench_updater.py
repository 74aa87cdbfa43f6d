"""Tile updater core: its own cost per trip and per fusion, steady-state churn, map-change delay.

Simulated single-tile scenes (no map change) are streamed trip by trip through one
``TileUpdater`` (default configuration: 10-trip window) and fused with the classical fuser
(``--fuser learned``: the shipped Trip-Aware Transformer) at every trigger. Prints, over
all scenes, the share of published elements touched per version once the window is full
(steady state), and the median/p99 wall time of ``on_batch`` and of ``on_fused`` (the
updater's work after the fuser: ids, hysteresis, quantisation, hash, diff), next to the
fuser's own time.

Map change: for each change kind (a divider shifted 1.2 m, a crosswalk removed, a
crosswalk added) and each seed, a scene whose map changes at trip ``--change-at`` (the
window full and settled) is streamed the same way; prints after how many new trips the
published map shows the new truth for good (``bench_map_change.matched_share``: every
added element 80 % matched within 0.5 m, every removed one at most 20 %), mean and max,
and the same for the fuser's own output (the fused map handed to ``on_fused``), so the
updater's own lag (published minus fused) shows, and the published delay counted in
trips whose coverage holds the changed elements (``covering``: a trip that did not drive
past the change cannot show it, whatever the updater does). A scene whose layout allows no change
of that kind (no crosswalk to remove, no room for one) is counted apart (``n/a``), not as
never shown. Seeds from 1,000,000 are held out (the updater's defaults were chosen on
900,000+).

``--compare``: each scene is also streamed, before the timed run, through the plain
element-by-trip evidence rule (``tests/evidence_reference.py``, what the updater ran
before it was vectorised, and the shift rule measuring every piece of a trip); prints its
``on_fused`` figures too and checks that both publish exactly the same versions (content
hashes and diffs).

    .venv/bin/python bench/bench_updater.py [--scenes 8] [--trips 40] [--seed 1000000]
        [--change-at 25] [--set tolerance.tolerance_cap_m=1.0 ...] [--compare] [--fuser classical|learned]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from bench_map_change import GONE, SHOWN, matched_share, observes
from numpy.typing import NDArray
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import LocalTrip, MapElement, TripBatch
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.sim import ChangeConfig, SimConfig, SimScene, simulate_scene
from egcvmap_stream.tiles import TileFrame, tile_of
from egcvmap_stream.updater import Publication, UpdaterConfig, hysteresis
from egcvmap_stream.updater.evidence import EvidenceConfig, TripEvidence, pass_weights
from egcvmap_stream.updater.identity import ResampleCache
from egcvmap_stream.updater.publication import PublicationConfig

#: A tile whose side is close to the simulator's 60 m extent.
TILE = tile_of(-122.42, 37.77)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--trips", type=int, default=40)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--change-at", type=int, default=25, help="trip index of the map change")
    parser.add_argument("--set", action="append", default=[], metavar="PART.FIELD=VALUE",
                        help="override an updater setting, e.g. tolerance.tolerance_cap_m=1.0")
    parser.add_argument("--fuser", choices=("classical", "learned"), default="classical",
                        help="the fuser feeding the updater (learned: the shipped checkpoint)")
    parser.add_argument("--compare", action="store_true",
                        help="also time the plain element-by-trip evidence rule, and check equality")
    add_smoke_flag(parser, scenes=1, trips=12, change_at=6, compare=True)
    args = parse_args(parser)
    frame = TileFrame(TILE)
    fuser = make_fuser(args.fuser)
    settings = UpdaterConfig().to_dict()
    for item in args.set:
        key, _, value = item.partition("=")
        part, _, name = key.partition(".")
        settings.setdefault(part, {})[name] = json.loads(value)
    config = UpdaterConfig.from_dict(settings)
    warm = 2 * config.window.max_trips
    touched = held = versions = added = removed = modified = 0
    batch_ms: list[float] = []
    update_ms: list[float] = []
    fuse_ms: list[float] = []
    reference_ms: list[float | None] = []
    mismatches = 0
    for seed in range(args.seed, args.seed + args.scenes):
        scene = simulate_scene(seed, SimConfig(n_trips=args.trips))
        if args.compare:
            with plain_evidence():
                expected = [(p, ms) for p, ms, _ in stream(config, scene, frame, fuser)]
            reference_ms.extend(ms for _, ms in expected)
        published = []
        for i, (pub, ms, batch_times) in enumerate(stream(config, scene, frame, fuser, fuse_ms)):
            batch_ms.extend(batch_times)
            if ms is None:
                continue
            update_ms.append(ms)
            published.append(pub)
            if pub is not None and i >= warm:
                versions += 1
                added += len(pub.diff.added)
                removed += len(pub.diff.removed)
                modified += len(pub.diff.modified)
                touched += len(pub.diff.added) + len(pub.diff.removed) + len(pub.diff.modified)
                held += len(pub.update.elements)
        if args.compare:
            fused_expected = [p for p, ms in expected if ms is not None]
            mismatches += sum(publication_key(a) != publication_key(b)
                              for a, b in zip(fused_expected, published, strict=True))
    last = args.seed + args.scenes - 1
    print(f"settings: {' '.join(args.set) or 'defaults'}")
    print(f"scenes {args.scenes} (seeds {args.seed}..{last}), {args.trips} trips each, "
          f"tile {TILE} ({frame.extent().size_m:.1f} m)")
    print(f"steady state (after {warm} trips): {versions} versions, {touched} element changes over {held} "
          f"element-versions = {100 * touched / max(held, 1):.2f} % per version "
          f"(added {added}, removed {removed}, modified {modified})")
    timings = [("on_batch", batch_ms), ("on_fused", update_ms), (f"{fuser.name} fuse", fuse_ms)]
    if args.compare:
        timings.insert(1, ("on_fused, plain", [ms for ms in reference_ms if ms is not None]))
    for name, values in timings:
        a = np.array(values)
        print(f"{name:>15}: median {np.median(a):7.2f} ms  p99 {np.percentile(a, 99):7.2f} ms  (n={len(a)})")
    if args.compare:
        print(f"plain vs vectorised evidence: {mismatches} of {len(update_ms)} fusions published differently")
    for kind in KINDS:
        runs = [map_change_delay(config, kind, seed, args.trips, args.change_at, fuser)
                for seed in range(args.seed, args.seed + args.scenes)]
        for side, name in ((0, "published"), (1, "fused"), (2, "covering")):
            delays = [r[side] for r in runs if r is not None]
            shown = [d for d in delays if d is not None]
            summary = f"mean {np.mean(shown):.2f}, max {max(shown)}" if shown else "-"
            within = sum(1 for d in shown if d <= 5)
            unit = "trips covering the change" if side == 2 else "new trips"
            each = ["n/a" if r is None else "never" if r[side] is None else r[side] for r in runs]
            print(f"{kind} {name:>9}: shown in {len(shown)}/{len(delays)} scenes with the change "
                  f"({within} within 5) after {summary} {unit} (each: {each})")


KINDS = ("divider_shifted", "crosswalk_removed", "crosswalk_added")


Streamed = tuple[Publication | None, float | None, list[float]]


def stream(config: UpdaterConfig, scene: SimScene, frame: TileFrame, fuser: Fuser,
           fuse_ms: list[float] | None = None) -> Iterator[Streamed]:
    """Per trip: the publication (if fused), ``on_fused`` ms (None: no fusion), ``on_batch`` ms."""
    updater = config.build(TILE)
    for trip in scene.trips:
        batch = to_batch(trip, frame)
        now = trip.captured_at_ns
        t0 = time.perf_counter()
        updater.on_batch(batch, now)
        batch_ms = [(time.perf_counter() - t0) * 1e3]
        deadline = updater.next_deadline_ns() or now
        request = updater.poll(deadline)
        if request is None:
            yield None, None, batch_ms
            continue
        t1 = time.perf_counter()
        fused = fuser.fuse(request.trips, request.extent)
        t2 = time.perf_counter()
        pub = updater.on_fused(request, fused, deadline, fuser.name, fuser.model_id)
        t3 = time.perf_counter()
        if fuse_ms is not None:
            fuse_ms.append((t2 - t1) * 1e3)
        yield pub, (t3 - t2) * 1e3, batch_ms


@contextlib.contextmanager
def plain_evidence() -> Iterator[None]:
    """The updater with the plain element-by-trip evidence rule of ``tests/evidence_reference.py``."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import evidence_reference

    def recent_shifts(elements: Sequence[MapElement], rows: NDArray[np.int8], trips: Sequence[TripEvidence],
                      offsets: Sequence[NDArray[np.float64]], config: PublicationConfig, n: int,
                      cache: ResampleCache | None = None) -> list[NDArray[np.float64] | None]:
        return [evidence_reference.recent_shift(e, row, trips, offsets, config, n)
                for e, row in zip(elements, rows, strict=True)]

    def remembered_trip_offsets(trips: Sequence[TripEvidence], reference: Sequence[MapElement],
                                config: EvidenceConfig, n: int,
                                cache: ResampleCache | None = None) -> list[NDArray[np.float64]]:
        # every trip measured again, one after another: no memo of the offsets
        if not reference:
            return list(np.zeros((len(trips), 2)))
        return evidence_reference.trip_offsets([t.observations for t in trips], reference, config, n)

    def evidence_and_weights(elements: Sequence[MapElement], trips: Sequence[TripEvidence],
                             offsets: Sequence[NDArray[np.float64]], config: EvidenceConfig, n: int,
                             radii: Sequence[float], cache: ResampleCache | None = None,
                             ) -> tuple[list[NDArray[np.int8]], NDArray[np.float64]]:
        return (evidence_reference.evidence_matrices(elements, trips, offsets, config, n, radii),
                pass_weights(elements, trips, offsets, config, n))

    names = ("remembered_trip_offsets", "evidence_and_weights", "recent_shifts")
    saved = [getattr(hysteresis, name) for name in names]
    plain = (remembered_trip_offsets, evidence_and_weights, recent_shifts)
    for name, rule in zip(names, plain, strict=True):
        setattr(hysteresis, name, rule)
    try:
        yield
    finally:
        for name, original in zip(names, saved, strict=True):
            setattr(hysteresis, name, original)


def publication_key(pub: Publication | None) -> object:
    if pub is None:
        return None
    diff = pub.diff
    return (pub.update.version, pub.update.content_hash, pub.update.trip_ids,
            len(diff.added), len(diff.removed), len(diff.modified))


def to_batch(trip: LocalTrip, frame: TileFrame) -> TripBatch:
    coverage = None if trip.coverage_m is None else frame.to_lonlat(trip.coverage_m)
    return TripBatch(trip.vehicle_id, trip.trip_id, TILE, trip.captured_at_ns, tuple(
        MapElement(e.cls, frame.to_lonlat(e.points), e.score) for e in trip.elements),
        condition=trip.condition, coverage=coverage)


def map_change_delay(
    config: UpdaterConfig, kind: str, seed: int, trips: int, at: int, fuser: Fuser
) -> tuple[int | None, int | None, int | None] | None:
    """New trips from the change until the published map, and the fused map, show it for good.

    Third: the published delay counted in trips covering the changed elements only. None:
    the scene has no change of that kind; a delay None: not shown for good in the run.
    """
    scene = simulate_scene(seed, SimConfig(n_trips=trips, change=ChangeConfig(at_trip=at, kinds=(kind,))))
    change = scene.change
    if change is None:
        return None
    frame = TileFrame(TILE)
    updater = config.build(TILE)

    def reflects(elements: list[MapElement]) -> bool:
        return all(matched_share(elements, e) >= SHOWN for e in change.added) and all(
            matched_share(elements, e) <= GONE for e in change.removed)

    published_at: int | None = None
    covering_at: int | None = None
    fused_at: int | None = None
    covering = 0
    fused: list[MapElement] = []
    for i, trip in enumerate(scene.trips):
        now = trip.captured_at_ns
        updater.on_batch(to_batch(trip, frame), now)
        deadline = updater.next_deadline_ns() or now
        request = updater.poll(deadline)
        if request is not None:
            fused = list(fuser.fuse(request.trips, request.extent))  # tile-local, as on_fused reads it
            updater.on_fused(request, fused, deadline, fuser.name, fuser.model_id)
        if i < at:
            continue
        covering += observes(trip.coverage_m, [*change.added, *change.removed])
        latest = updater.latest_update()
        shown = [e.with_points(frame.to_local(e.points)) for e in (latest.elements if latest else ())]
        if not reflects(shown):
            published_at = covering_at = None
        elif published_at is None:
            published_at, covering_at = i - at + 1, covering
        if not reflects(fused):
            fused_at = None
        elif fused_at is None:
            fused_at = i - at + 1
    return published_at, fused_at, covering_at


if __name__ == "__main__":
    main()
