"""How many new trips until a simulated map change shows in the published map, and steady churn.

For each change kind (a divider shifted about 1.2 m, a crosswalk removed, a crosswalk
added) and each seed, simulates a 3x3-tile district whose map changes half way through
its timeline, and feeds the changed tile's batches, in capture order, through the tile
updater with the classical fuser (10-trip window, each trip fused at once, as a worker
with debounce 0). Prints after how many trips of that tile, counted from the change, the
published map shows the new truth for good (``never`` within the run), also counting only
the trips whose coverage holds the changed elements, and the share of
elements a version's diff touches before the change once the window is full, with what
those changes are (added, removed, modified; how many of the added and removed elements
are real markings).

Run: ``.venv/bin/python bench/bench_map_change.py [--seeds 0-5]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections import Counter
from collections.abc import Sequence

import numpy as np
import shapely
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import MapElement
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import TileFrame, split_trip
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import UpdaterConfig

KINDS = ("divider_shifted", "crosswalk_removed", "crosswalk_added")
NEAR_M = 0.5  # a point of a truth element is matched by a same-class element this close
SHOWN = 0.8  # an element of the new truth is shown: this share of its points matched
GONE = 0.2  # an element of the old truth is gone: at most this share of its points matched


def matched_share(elements: Sequence[MapElement], target: MapElement, near_m: float = NEAR_M) -> float:
    """Share of ``target``'s points (resampled every 0.5 m) within ``near_m`` of a same-class element."""
    ring = np.vstack([target.points, target.points[:1]]) if target.cls.is_closed else target.points
    line = shapely.linestrings(ring)
    probes = shapely.line_interpolate_point(line, np.arange(0.0, shapely.length(line) + 1e-9, 0.5))
    near = np.zeros(len(probes), dtype=bool)
    for e in elements:
        if e.cls is target.cls:
            outline = np.vstack([e.points, e.points[:1]]) if e.cls.is_closed else e.points
            near |= shapely.distance(probes, shapely.linestrings(outline)) < near_m
    return float(near.mean()) if len(near) else 0.0


def observes(batch_coverage_m: np.ndarray | None, targets: list[MapElement]) -> bool:
    """The batch's coverage ring holds most of every changed element (None: unknown, counts)."""
    if batch_coverage_m is None:
        return True
    area = shapely.polygons(np.vstack([batch_coverage_m, batch_coverage_m[:1]]))
    return all(shapely.contains_xy(area, t.points[:, 0], t.points[:, 1]).mean() >= 0.8 for t in targets)


def run(kind: str, seed: int, trips: int,
        breakdown: Counter[str] | None = None) -> tuple[int | None, int | None, int, float]:
    """``breakdown``: counts, before the change, of the steady-state changes by kind (``added``,
    ``removed``, ``modified``) and of the added and removed elements that are real markings
    (``..._real``: 80 % of the element within 1 m of a same-class truth element)."""
    district = simulate_district(seed, DistrictConfig(n_trips=trips, change_kinds=(kind,)))
    change = district.change
    if change is None or change.at_ns is None or not change.tiles:
        return None, None, 0, float("nan")
    tile = change.tiles[0]
    frame = TileFrame(tile)
    truth = district.ground_truth_tile(tile, change.at_ns - 1)

    def local(elements: tuple[MapElement, ...]) -> list[MapElement]:
        return [e.with_points(frame.to_local(district.frame.to_lonlat(e.points))) for e in elements]

    added, removed = local(change.added), local(change.removed)
    config = UpdaterConfig(window=WindowConfig(max_trips=10, max_age_ns=10**18, max_future_skew_ns=10**18),
                           triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))
    updater, fuser = config.build(tile), make_fuser("classical")
    reflected_at: int | None = None
    reflected_seen: int | None = None
    after = seen = 0
    touched = held = 0
    accepted = 0
    for trip in district.trips:
        for batch in split_trip(trip):
            if batch.tile != tile:
                continue
            now = batch.captured_at_ns
            before = updater.latest_update()
            if not updater.on_batch(batch, now).accepted:
                continue
            accepted += 1
            request = updater.poll(now)
            if request is None:
                continue
            publication = updater.on_fused(request, fuser.fuse(request.trips, request.extent), now,
                                           fuser.name, fuser.model_id)
            latest = updater.latest_update()
            shown = [e.with_points(frame.to_local(e.points)) for e in (latest.elements if latest else ())]
            if batch.captured_at_ns < change.at_ns:
                if publication is not None and accepted > 10:
                    d = publication.diff
                    touched += len(d.added) + len(d.removed) + len(d.modified)
                    held += len(publication.update.elements)
                    if breakdown is not None:
                        gone = {e.element_id: e for e in (before.elements if before else ())}
                        breakdown["modified"] += len(d.modified)
                        for name, elements in (("added", d.added), ("removed", [gone[i] for i in d.removed])):
                            for e in elements:
                                breakdown[name] += 1
                                local_e = e.with_points(frame.to_local(e.points))
                                breakdown[f"{name}_real"] += matched_share(truth, local_e, 1.0) >= SHOWN
                continue
            after += 1
            coverage = None if batch.coverage is None else frame.to_local(batch.coverage)
            seen += observes(coverage, added + removed)
            ok = all(matched_share(shown, e) >= SHOWN for e in added) and all(
                matched_share(shown, e) <= GONE for e in removed)
            if ok and reflected_at is None:
                reflected_at, reflected_seen = after, seen
            elif not ok:
                reflected_at = reflected_seen = None
    return reflected_at, reflected_seen, after, touched / held if held else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-5", help="inclusive range A-B")
    parser.add_argument("--trips", type=int, default=160, help="trips per district")
    add_smoke_flag(parser, seeds="0-0", trips=8)
    args = parse_args(parser)
    lo, hi = (int(v) for v in args.seeds.split("-"))
    churn = []
    breakdown: Counter[str] = Counter()
    for kind in KINDS:
        found = []
        for seed in range(lo, hi + 1):
            at, seen, after, share = run(kind, seed, args.trips, breakdown)
            churn.append(share)
            found.append(seen)
            when = "never" if at is None else f"{at} new trips of the tile ({seen} observing the change)"
            print(f"{kind} seed {seed}: shown after {when}, of {after} after the change; "
                  f"steady churn {100 * share:.2f} %")
        shown = [a for a in found if a is not None]
        median = statistics.median(shown) if shown else "-"
        print(f"{kind}: shown in {len(shown)}/{len(found)} runs; median {median}, "
              f"max {max(shown) if shown else '-'} new trips observing the change")
    valid = [c for c in churn if c == c]
    if valid:
        print(f"steady-state churn: mean {100 * statistics.mean(valid):.2f} % of elements per version "
              f"(max run {100 * max(valid):.2f} %)")
    else:
        print("steady-state churn: no run reached a full window (more --trips)")
    b = breakdown
    print(f"steady-state changes, all runs: {b['added']} added ({b['added_real']} real markings), "
          f"{b['removed']} removed ({b['removed_real']} real), {b['modified']} modified")
    return 0


if __name__ == "__main__":
    sys.exit(main())
