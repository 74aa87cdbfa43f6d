"""The published map against the fuser's own: quality, churn, flicker, false removals, change latency.

Streams tiles trip by trip through ``TileUpdater`` (default configuration, 10-trip window,
each trip fused at once) with the classical fuser (``--fuser`` another), in three settings:

* ``contract``: simulator single-tile scenes sent as a client written from the contract
  alone would send them: no coverage, no scores, no condition;
* ``scenes``: the same scenes with the simulator's coverage rings, scores and conditions;
* ``districts``: every tile of simulated 3x3-tile districts (``split_trip``), with coverage.

Per setting it prints the mAP (``evaluation.evaluate``, each tile's box) of the final
published maps and of the offline fusion of exactly the trips of each tile's final window
(``fuser.fuse(trips, extent)``, what ``egcvmap fuse-dataset`` runs), the steady-state churn
(elements added, removed or modified per element-version once the window is full), the
flicker (an element removed and a same-class one re-added where it was within 20 versions,
or added and removed again within 20 versions; per element-version) and the false removals
(published elements matching the truth, 80 % of their points within 1 m, that were
removed at some point, with no published element covering them after, although the truth
never changed; share of such elements).

Map change (``--changes`` scenes per kind, every change kind of the simulator, contract
and scenes settings): single-tile scenes whose map changes at trip ``--change-at`` give,
per changed element, the latency in trips whose coverage holds it until the published map
shows the change for good, next to Wald's expected sample size for the element's measured
detection rate ``p1`` and removal rate ``p0`` (``change_latency.py``).

``--noise`` picks the simulator's perception-noise model (``sim/noise.py``) for every
setting; ``--only publication|changes`` runs one part, ``--settings`` and ``--kinds`` some
settings and change kinds (to run them side by side as separate processes).

    .venv/bin/python bench/bench_publication.py [--scenes 4] [--trips 40] [--seed 900000]
        [--fuser learned [--checkpoint C]] [--districts 1] [--district-trips 80] [--changes 4]
        [--noise standard] [--only changes]
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from bench_map_change import SHOWN, matched_share
from bench_updater import TILE, to_batch
from change_latency import ElementLatency, contract_only, describe, measure_change, summarise
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import MapElement, TripBatch
from egcvmap_stream.evaluation import EvalConfig, evaluate
from egcvmap_stream.fusers import FUSER_NAMES, make_fuser
from egcvmap_stream.sim import CHANGE_KINDS, DistrictConfig, SimConfig, simulate_district, simulate_scene
from egcvmap_stream.sim.noise import MIXTURE, NOISE_CHOICES, NOISE_MODELS, TRAINING_NOISE, with_noise
from egcvmap_stream.tiles import TileFrame, split_trip
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig

FLICKER_VERSIONS = 20
SETTINGS = ("contract", "scenes", "districts")
CONFIG = UpdaterConfig(window=WindowConfig(max_age_ns=10**18, max_future_skew_ns=10**18),
                       triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))


@dataclass
class Tally:
    """Figures of one setting, summed over its tiles."""

    truths: list[list[MapElement]] = field(default_factory=list)
    published: list[list[MapElement]] = field(default_factory=list)
    offline: list[list[MapElement]] = field(default_factory=list)
    touched: int = 0
    held: int = 0
    flicker: int = 0
    real: int = 0
    falsely_removed: int = 0


def run_tile(tile: str, batches: Iterable[TripBatch], truth: Sequence[MapElement], tally: Tally,
             fuser_name: str = "classical", checkpoint: str | None = None) -> None:
    """Stream ``batches`` (capture order) through one updater, fusing with ``fuser_name`` (the
    offline fusion too; ``checkpoint``: the learned fuser's weights, default the default
    shipped ones); add the tile's figures to ``tally``."""
    frame = TileFrame(tile)
    options = {} if checkpoint is None else {"checkpoint_path": checkpoint}
    updater, fuser = CONFIG.build(tile), make_fuser(fuser_name, **options)
    fused: list[MapElement] = []
    history: list[tuple[list[MapElement], list[MapElement]]] = []  # per version: added, removed
    real_ids: set[str] = set()
    removed_real: set[str] = set()
    accepted = 0
    for batch in batches:
        latest = updater.latest_update()
        before = {e.element_id: e for e in (latest.elements if latest else ())}
        if not updater.on_batch(batch, batch.captured_at_ns).accepted:
            continue
        accepted += 1
        request = updater.poll(batch.captured_at_ns)
        if request is None:
            continue
        fused = list(fuser.fuse(request.trips, request.extent))
        pub = updater.on_fused(request, fused, batch.captured_at_ns, fuser.name, fuser.model_id)
        if pub is None:
            continue
        local = lambda e: e.with_points(frame.to_local(e.points))  # noqa: E731
        added = [local(e) for e in pub.diff.added]
        gone = [local(before[i]) for i in pub.diff.removed]
        for e in pub.diff.added:
            if matched_share(truth, local(e), 1.0) >= SHOWN:
                real_ids.add(e.element_id or "")
        shown = [local(e) for e in pub.update.elements]
        # A real element is falsely removed when nothing published covers it afterwards (a
        # fragment merged into a longer line is not).
        removed_real |= {i for i in set(pub.diff.removed) & real_ids
                         if matched_share(shown, local(before[i]), 1.0) < SHOWN}
        if accepted > CONFIG.window.max_trips:
            d = pub.diff
            tally.touched += len(d.added) + len(d.removed) + len(d.modified)
            tally.held += len(pub.update.elements)
            tally.flicker += flickers(history[-FLICKER_VERSIONS:], added, gone)
        history.append((added, gone))
    latest = updater.latest_update()
    if latest is None:
        return
    tally.truths.append(list(truth))
    tally.published.append([e.with_points(frame.to_local(e.points)) for e in latest.elements])
    tally.offline.append(fused)
    tally.real += len(real_ids)
    tally.falsely_removed += len(removed_real)


def flickers(recent: Sequence[tuple[list[MapElement], list[MapElement]]], added: Sequence[MapElement],
             removed: Sequence[MapElement]) -> int:
    """Elements of this version's diff that undo a change of the last versions at the same place."""
    def same(a: MapElement, b: MapElement) -> bool:
        return a.cls is b.cls and matched_share([b], a, 1.0) >= SHOWN

    count = sum(any(same(e, r) for _, rs in recent for r in rs) for e in added)
    return count + sum(any(same(e, a) for ads, _ in recent for a in ads) for e in removed)


def report(name: str, tally: Tally, frame_size_m: float) -> None:
    cfg = EvalConfig(half_range_m=frame_size_m / 2)
    published = evaluate(tally.truths, tally.published, cfg).mean_ap
    offline = evaluate(tally.truths, tally.offline, cfg).mean_ap
    versions = max(tally.held, 1)
    print(f"{name:>9}: {len(tally.truths)} tiles; final published {published:.1f} mAP, offline fusion of the "
          f"final windows {offline:.1f} mAP ({published - offline:+.1f}); churn "
          f"{100 * tally.touched / versions:.2f} %, flicker {100 * tally.flicker / versions:.3f} % per "
          f"element-version; false removals {tally.falsely_removed}/{tally.real} real elements "
          f"({100 * tally.falsely_removed / max(tally.real, 1):.1f} %)")


def district_config(seed: int, trips: int, noise: str) -> DistrictConfig:
    """A change-free district under noise model ``noise`` (``mixture``: one training model per seed)."""
    if noise == MIXTURE:
        noise = TRAINING_NOISE[int(np.random.default_rng([seed, 7]).integers(len(TRAINING_NOISE)))]
    model = NOISE_MODELS[noise]
    return DistrictConfig(
        n_trips=trips, change_at_fraction=None,
        errors=replace(DistrictConfig().errors, **dict(model.errors)),  # type: ignore[arg-type]
        fov=replace(DistrictConfig().fov, **dict(model.fov)),  # type: ignore[arg-type]
        n_vehicles=model.n_vehicles or DistrictConfig().n_vehicles)


def publication(args: argparse.Namespace) -> None:
    """Final mAP against the offline fusion, churn, flicker, false removals per setting."""
    frame = TileFrame(TILE)
    seeds = range(args.seed, args.seed + args.scenes)
    for name, strip in (("contract", True), ("scenes", False)):
        if name not in args.settings:
            continue
        tally = Tally()
        for seed in seeds:
            scene = simulate_scene(seed, with_noise(SimConfig(n_trips=args.trips), args.noise))
            batches = [to_batch(t, frame) for t in scene.trips]
            run_tile(TILE, [contract_only(b) if strip else b for b in batches], scene.ground_truth, tally,
                     args.fuser, args.checkpoint)
        report(name, tally, frame.extent().size_m)
    tally = Tally()
    for seed in range(args.seed, args.seed + (args.districts if "districts" in args.settings else 0)):
        district = simulate_district(seed, district_config(seed, args.district_trips, args.noise))
        by_tile: dict[str, list[TripBatch]] = {}
        for trip in district.trips:
            for batch in split_trip(trip):
                by_tile.setdefault(batch.tile, []).append(batch)
        for tile in district.tiles:
            if len(by_tile.get(tile, ())) >= CONFIG.window.max_trips:
                run_tile(tile, by_tile[tile], district.ground_truth_tile(tile), tally, args.fuser,
                         args.checkpoint)
    if tally.truths:
        report("districts", tally, TileFrame(district.tiles[0]).extent().size_m)


def changes(args: argparse.Namespace) -> None:
    """Change latency per changed element, every change kind, beside Wald's expected sample size."""
    for name, strip in (("contract", True), ("scenes", False)):
        if name not in args.settings:
            continue
        rows: list[ElementLatency] = []
        for kind in args.kinds:
            for seed in range(args.seed, args.seed + args.changes):
                got = measure_change(seed, kind, args.trips, args.change_at, CONFIG, args.noise, strip)
                for r in got:
                    print(f"{name} {describe(r)}")
                rows += got
        for line in summarise(f"{name} change latency", rows):
            print(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--trips", type=int, default=40)
    parser.add_argument("--seed", type=int, default=900_000)
    parser.add_argument("--districts", type=int, default=1)
    parser.add_argument("--district-trips", type=int, default=80)
    parser.add_argument("--changes", type=int, default=4, help="scenes per change kind")
    parser.add_argument("--change-at", type=int, default=20)
    parser.add_argument("--noise", choices=NOISE_CHOICES, default="standard", help="perception-noise model")
    parser.add_argument("--fuser", choices=FUSER_NAMES, default="classical",
                        help="the fuser of the streams and of the offline fusion (publication part)")
    parser.add_argument("--checkpoint", default=None, metavar="FILE.pt",
                        help="weights for --fuser learned: a file, or package:NAME for a shipped one")
    parser.add_argument("--only", choices=("publication", "changes"), help="run one part only")
    parser.add_argument("--settings", type=lambda t: t.split(","), default=list(SETTINGS),
                        help=f"comma-separated, of {','.join(SETTINGS)} (changes: the first two)")
    parser.add_argument("--kinds", type=lambda t: t.split(","), default=list(CHANGE_KINDS),
                        help=f"change kinds, comma-separated, of {','.join(CHANGE_KINDS)}")
    add_smoke_flag(parser, scenes=1, trips=6, districts=1, district_trips=6, changes=1, change_at=3)
    args = parse_args(parser)
    unknown = [v for v in (*args.settings, *args.kinds) if v not in (*SETTINGS, *CHANGE_KINDS)]
    if unknown:
        parser.error(f"--settings/--kinds: unknown {', '.join(unknown)}")
    if args.checkpoint is not None and args.fuser != "learned":
        parser.error("--checkpoint is for --fuser learned")
    print(f"seeds {args.seed}.., noise {args.noise}: {args.scenes} scenes of {args.trips} trips, "
          f"{args.districts} districts of {args.district_trips} trips, {args.changes} scenes per change kind")
    if args.only != "changes":
        publication(args)
    if args.only != "publication":
        changes(args)


if __name__ == "__main__":
    main()
