"""What the steady-state changes of the tile updater are: real elements flickering, spurious
ones, extents and moves.

Streams the same single-tile scenes as ``bench_updater.py`` (no map change, every trip fused
at once, 10-trip window) and sorts every change a version's diff makes once the window is
full and renewed (the churn ``bench_updater.py`` reports) by what it is, against the
simulator's ground truth:

* **added / removed, real or spurious**: the element lies along a same-class truth element
  (``REAL_SHARE`` of its points within ``REAL_M``) or not;
* **re-added**: an addition lying along an element removed earlier in the run (the same
  marking back under a new id), so a removal and its re-addition count as one flicker;
* **removed, window record**: how the removed element's covering window trips saw it
  (observed / covering, the most recent covering trips last), from the updater's own
  evidence rule (``updater.evidence``), so a worn marking that most trips see but four in
  a row missed shows as such;
* **modified**: the extent grew or shrank by ``extent_tolerance_m`` or more (a ring:
  ``ring_extent_tolerance_m``)
  (``tolerance.displacement``), the published geometry was translated as a whole (the
  shift rule: the recent trips see it displaced alike), or it moved to the fused geometry
  (the tolerance or refinement rule); for the moves, whether they brought the element
  closer to the truth (its lateral offset from the nearest truth element of its class,
  before and after).

Defaults run the updater's validation seeds (900,000+), where its rules were chosen:

    .venv/bin/python experiments/churn_breakdown.py [--scenes 8] [--trips 40] [--seed 900000]
        [--fuser classical|learned] [--verbose]
"""

from __future__ import annotations

import argparse
import collections
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_map_change import matched_share
from bench_updater import TILE, to_batch
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import UpdaterConfig
from egcvmap_stream.updater.evidence import MISSED, OBSERVED, TripEvidence, evidence_matrices, trip_offsets
from egcvmap_stream.updater.identity import ResampleCache
from egcvmap_stream.updater.inputs import trip_observations
from egcvmap_stream.updater.tolerance import displacement

REAL_M = 1.0  # a point of an element lies along a truth element within this
REAL_SHARE = 0.8  # an element is real when this share of its points lies along truth
REPEAT_SHARE = 0.5  # an addition is a re-addition when this share lies along a removed element


GROUPS = ("real marking removed", "removed marking re-added", "real marking added",
          "spurious element added or removed", "moved to the fused line", "shifted with the trips",
          "extent grew or shrank")


def group_of(kind: str, what: str) -> str:
    if kind == "re-added":
        return GROUPS[1]
    if kind in ("added", "removed"):
        return GROUPS[3] if what == "spurious" else GROUPS[0] if kind == "removed" else GROUPS[2]
    return {"moved": GROUPS[4], "shifted": GROUPS[5]}.get(what, GROUPS[6])


def shifted(old: MapElement, new: MapElement) -> bool:
    """Whether ``new`` is ``old`` translated (the updater's shift rule keeps the shape)."""
    if old.points.shape != new.points.shape:
        return False
    delta = new.points - old.points
    return bool(np.abs(delta - delta.mean(axis=0)).max() < 0.005)


def along_share(element: MapElement, others: Sequence[MapElement], radius: float = REAL_M) -> float:
    """Share of ``element``'s points (every 0.5 m) within ``radius`` of a same-class one of ``others``."""
    return matched_share(others, element, radius)


def truth_offset(element: MapElement, truth: Sequence[MapElement], config: UpdaterConfig) -> float:
    """The lateral offset of ``element`` from the nearest same-class truth element (metres)."""
    same = [t for t in truth if t.cls is element.cls]
    n = config.identity.resample_points
    return min((displacement(t, element, n)[0] for t in same), default=float("nan"))


def window_record(element: MapElement, trips: Sequence[LocalTrip], previous: Sequence[MapElement],
                  extent: TileExtent, config: UpdaterConfig) -> str:
    """How the window's trips saw ``element``, oldest first: ``o`` observed, ``x`` missed,
    ``.`` not covering (the updater's evidence rule, trips laid onto ``previous`` first)."""
    cache = ResampleCache()
    evidence = [TripEvidence.of(trip_observations(t, extent, config.identity.resample_points), t.coverage_m)
                for t in trips]
    n = config.identity.resample_points
    offsets = trip_offsets([e.observations for e in evidence], previous, config.evidence, n, cache)
    radii = (config.evidence.observe_distance_m,)
    row = evidence_matrices([element], evidence, offsets, config.evidence, n, radii, cache)[0][0]
    return "".join("o" if v == OBSERVED else "x" if v == MISSED else "." for v in row)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--trips", type=int, default=40)
    parser.add_argument("--seed", type=int, default=900_000)
    parser.add_argument("--fuser", choices=("classical", "learned"), default="classical")
    parser.add_argument("--verbose", action="store_true", help="print every change")
    add_smoke_flag(parser, scenes=1, trips=6)
    args = parse_args(parser)
    frame = TileFrame(TILE)
    fuser = make_fuser(args.fuser)
    config = UpdaterConfig()
    warm = 2 * config.window.max_trips
    counts: collections.Counter[tuple[str, str, str]] = collections.Counter()
    records: list[str] = []
    moves: list[tuple[float, float]] = []  # offset from the nearest truth element before and after
    held = versions = 0
    for seed in range(args.seed, args.seed + args.scenes):
        scene = simulate_scene(seed, SimConfig(n_trips=args.trips))
        truth = scene.ground_truth
        updater = config.build(TILE)
        removed_before: list[MapElement] = []
        previous: dict[str, MapElement] = {}
        for i, trip in enumerate(scene.trips):
            now = trip.captured_at_ns
            updater.on_batch(to_batch(trip, frame), now)
            deadline = updater.next_deadline_ns() or now
            request = updater.poll(deadline)
            if request is None:
                continue
            pub = updater.on_fused(request, fuser.fuse(request.trips, request.extent), deadline,
                                   fuser.name, fuser.model_id)
            if pub is None:
                continue
            local = {e.element_id or "": e.with_points(frame.to_local(e.points)) for e in pub.update.elements}
            steady = i >= warm
            if steady:
                versions += 1
                held += len(local)
            for e in pub.diff.added:
                el = local[e.element_id or ""]
                again = along_share(el, removed_before) >= REPEAT_SHARE
                kind = "re-added" if again else "added"
                real = "real" if along_share(el, truth) >= REAL_SHARE else "spurious"
                if steady:
                    counts[(kind, el.cls.value, real)] += 1
                    if args.verbose:
                        print(f"{seed} trip {i}: {kind} {real} {el.cls.value} {e.element_id}")
            for element_id in pub.diff.removed:
                el = previous[element_id]
                removed_before.append(el)
                if steady:
                    real = "real" if along_share(el, truth) >= REAL_SHARE else "spurious"
                    counts[("removed", el.cls.value, real)] += 1
                    record = window_record(el, request.trips, list(previous.values()), request.extent,
                                           config)
                    if real == "real":
                        records.append(record)
                    if args.verbose:
                        print(f"{seed} trip {i}: removed {real} {el.cls.value} {element_id} window {record}")
            for e in pub.diff.modified:
                el, old = local[e.element_id or ""], previous[e.element_id or ""]
                offset, grown, shrunk = displacement(old, el, config.identity.resample_points)
                limit = config.tolerance.extent_tolerance_of(el.cls)
                why = ("extent grew" if grown >= limit else "extent shrank" if shrunk >= limit
                       else "shifted" if shifted(old, el) else "moved")
                if steady:
                    counts[("modified", el.cls.value, why)] += 1
                    if why == "moved" or args.verbose:
                        before = truth_offset(old, truth, config)
                        after = truth_offset(el, truth, config)
                    if why == "moved":
                        moves.append((before, after))
                    if args.verbose:
                        print(f"{seed} trip {i}: modified {why} {el.cls.value} {e.element_id} "
                              f"offset {offset:.2f} m, grown {grown:.2f} m, shrunk {shrunk:.2f} m; "
                              f"from the nearest truth {before:.2f} m -> {after:.2f} m")
            previous = local
    touched = sum(counts.values())
    print(f"fuser {args.fuser}; scenes {args.scenes} (seeds {args.seed}..{args.seed + args.scenes - 1}), "
          f"{args.trips} trips each; steady state after {warm} trips")
    print(f"{versions} versions, {touched} element changes over {held} element-versions "
          f"= {100 * touched / max(held, 1):.2f} % per version\n")
    print("| change | class | what | count | share of changes |")
    print("|---|---|---|---|---|")
    for (kind, cls, what), n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        print(f"| {kind} | {cls} | {what} | {n} | {100 * n / max(touched, 1):.0f} % |")
    groups: collections.Counter[str] = collections.Counter()
    for (kind, _, what), n in counts.items():
        groups[group_of(kind, what)] += n
    print("\n| kind of change | changes | per element-version |")
    print("|---|---|---|")
    for name in GROUPS:
        print(f"| {name} | {groups[name]} | {100 * groups[name] / max(held, 1):.2f} % |")
    flicker = sum(n for (kind, _, what), n in counts.items()
                  if (kind == "re-added") or (kind == "removed" and what == "real"))
    print(f"\nreal elements removed, and elements re-added: {flicker} of {touched} changes "
          f"({100 * flicker / max(touched, 1):.0f} %)")
    if records:
        seen = [r.count("o") / max(r.count("o") + r.count("x"), 1) for r in records]
        tail = sum(r.replace(".", "").endswith("x" * config.publication.evidence_trips) for r in records)
        print(f"real elements removed: their window trips observed them in {100 * np.mean(seen):.0f} % of "
              f"covering passes (median {100 * np.median(seen):.0f} %); {tail} of {len(records)} after "
              f"{config.publication.evidence_trips} covering misses in a row")
    if moves:
        before, after = np.array(moves).T
        print(f"moves to the fused line: {int((after < before).sum())} of {len(moves)} brought the element "
              f"closer to the truth (offset from the nearest truth element: mean {before.mean():.2f} m "
              f"before, {after.mean():.2f} m after; {int((after > before + 0.1).sum())} moved away by "
              f"more than 0.1 m)")


if __name__ == "__main__":
    main()
