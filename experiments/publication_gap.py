"""Where the published map differs from the offline fusion of its final window, and which rule made it.

Streams single-tile scenes trip by trip through ``TileUpdater`` as
``bench/bench_publication.py`` does (default configuration, 10-trip window, each trip fused
at once, classical fuser), in its ``contract`` (no coverage, no scores) and ``scenes``
(coverage rings) settings, and compares each tile's final published map with the offline
fusion of exactly its final window (the fuser's last output):

* **(a) lost**: offline elements that match the truth (``SHOWN`` of their points within
  1 m of a same-class truth element) with no published counterpart (nothing published
  covers ``SHOWN`` of them);
* **(b) stale**: published elements that match no truth and that nothing offline covers.

Each is attributed to the rule that caused it, read off the final version (its elements,
and the held elements with their existence tests):

* ``old geometry kept``: a published element has the offline one's identity (the
  updater's one-to-one matching) but keeps another geometry (the tolerance, extent or
  shift rules);
* ``fragment beside a fused line``: the offline element lies along a published one
  (``publication.explained``) that does not cover it, so the fused line was dropped as a
  fragment of it;
* ``rejected, needs acceptance``: it lies where a held element whose test rejected it is;
* ``new, test leans absent``: where a held element whose test is undecided at llr <= 0 is;
* ``stale, no fused counterpart``: a published element the fuser no longer proposes, kept
  because its test has not rejected it;
* ``other``.

Beside them, **(c)**: published elements matching the truth whose identity the offline
element has but whose geometry or score differs (the hysteresis keeping the published
geometry, score and support verbatim), re-scored once with the offline geometry and score
and once with the offline score alone.

It prints the counts per cause and setting, and the mAP each cause costs: the final maps
re-scored with that cause's elements fixed (the offline element published in place of its
counterpart, or the stale element dropped). Validation seeds (900,000+) by default.

    .venv/bin/python experiments/publication_gap.py [--scenes 3] [--trips 40] [--seed 900000]
        [--settings contract,scenes] [--verbose]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_map_change import SHOWN, matched_share
from bench_updater import TILE, to_batch
from change_latency import contract_only
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import MapElement
from egcvmap_stream.evaluation import EvalConfig, evaluate
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.sim.noise import NOISE_CHOICES, with_noise
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.updater.existence import REJECTED, Existence
from egcvmap_stream.updater.identity import match_one_to_one
from egcvmap_stream.updater.publication import explained
from egcvmap_stream.updater.tolerance import displacement

CONFIG = UpdaterConfig(window=WindowConfig(max_age_ns=10**18, max_future_skew_ns=10**18),
                       triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))
CAUSES = ("old geometry kept", "fragment beside a fused line", "rejected, needs acceptance",
          "new, test leans absent", "stale, no fused counterpart", "other")
KEPT = ("(c) real, old geometry and score kept", "(c) real, old score kept")


@dataclass(frozen=True, slots=True)
class Gap:
    """One difference: ``lost`` (offline, real, not published) or not (published, spurious)."""

    cause: str
    lost: bool
    element: MapElement
    counterpart: MapElement | None  # the published element a fix replaces or drops
    test: Existence | None = None  # the existence test of the element behind it, if any


@dataclass
class Final:
    """One tile's end of run."""

    truth: list[MapElement]
    published: list[MapElement]
    offline: list[MapElement]
    existence: list[Existence]  # of the published elements
    gaps: list[Gap] = field(default_factory=list)


Held = list[tuple[MapElement, Existence]]


def stream(seed: int, trips: int, noise: str, strip: bool) -> tuple[Final, Held]:
    """One scene streamed through the updater: its final maps and the final version's held elements."""
    frame = TileFrame(TILE)
    scene = simulate_scene(seed, with_noise(SimConfig(n_trips=trips), noise))
    updater, fuser = CONFIG.build(TILE), make_fuser("classical")
    fused: list[MapElement] = []
    for trip in scene.trips:
        batch = to_batch(trip, frame)
        batch = contract_only(batch) if strip else batch
        if not updater.on_batch(batch, batch.captured_at_ns).accepted:
            continue
        request = updater.poll(batch.captured_at_ns)
        if request is None:
            continue
        fused = list(fuser.fuse(request.trips, request.extent))
        updater.on_fused(request, fused, batch.captured_at_ns, fuser.name, fuser.model_id)
    latest = updater.snapshot().latest
    assert latest is not None, "a scene publishes"
    held = list(zip(latest.held_m, latest.held_existence, strict=True))
    return Final(list(scene.ground_truth), list(latest.elements_m), fused, list(latest.existence)), held


def attribute(final: Final, held: Sequence[tuple[MapElement, Existence]],
              config: UpdaterConfig = CONFIG) -> list[Gap]:
    """Every (a) and (b) difference of one tile with its cause (module docstring), read by the
    publication and identity rules of ``config`` (the updater's that published it)."""
    pub = config.publication
    n, match_m = config.identity.resample_points, config.identity.match_distance_m
    pairs = match_one_to_one(final.published, final.offline, match_m, n)
    published_of = {j: final.published[i] for i, j, _ in pairs}
    offline_of = {i: final.offline[j] for i, j, _ in pairs}
    held_pairs = match_one_to_one([e for e, _ in held], final.offline, match_m, n)
    held_of = {j: held[r][1] for r, j, _ in held_pairs}
    gaps: list[Gap] = []
    for j, o in enumerate(final.offline):
        if matched_share(final.truth, o, 1.0) < SHOWN or matched_share(final.published, o, 1.0) >= SHOWN:
            continue
        test = held_of.get(j)
        if j in published_of:
            gaps.append(Gap(CAUSES[0], True, o, published_of[j]))
        elif explained(o, final.published, pub, n):
            gaps.append(Gap(CAUSES[1], True, o, None))
        elif test is not None and test.decision == REJECTED:
            gaps.append(Gap(CAUSES[2], True, o, None, test))
        elif test is not None and test.llr <= 0.0:
            gaps.append(Gap(CAUSES[3], True, o, None, test))
        else:
            gaps.append(Gap(CAUSES[5], True, o, None))
    for i, p in enumerate(final.published):
        if matched_share(final.truth, p, 1.0) >= SHOWN or matched_share(final.offline, p, 1.0) >= SHOWN:
            continue
        gaps.append(Gap(CAUSES[0] if i in offline_of else CAUSES[4], False, p, p, final.existence[i]))
    taken = {id(g.counterpart) for g in gaps}
    for i, o in offline_of.items():  # (c): both real, the published one differs from the fused
        p = final.published[i]
        same = p.points.shape == o.points.shape and bool(np.abs(p.points - o.points).max() < 1e-3) \
            and abs((p.score or 0.0) - (o.score or 0.0)) < 1e-3
        if id(p) in taken or same or matched_share(final.truth, p, 1.0) < SHOWN:
            continue
        gaps.append(Gap(KEPT[0], True, o, p))
        gaps.append(Gap(KEPT[1], True, replace(p, score=o.score), p))
    return gaps


def fixed(final: Final, gaps: Sequence[Gap]) -> list[MapElement]:
    """The final published map with ``gaps`` put right."""
    drop = {id(g.counterpart) for g in gaps if g.counterpart is not None}
    return [e for e in final.published if id(e) not in drop] + [g.element for g in gaps if g.lost]


def describe(gap: Gap, config: UpdaterConfig = CONFIG) -> str:
    n = config.identity.resample_points
    what = f"{gap.element.cls.value} {'lost' if gap.lost else 'stale'}: {gap.cause}"
    if gap.lost and gap.counterpart is not None:
        offset, grown, shrunk = displacement(gap.counterpart, gap.element, n)
        what += f" (published offset {offset:.2f} m, fused grows {grown:.1f} m, shrinks {shrunk:.1f} m)"
    if gap.test is not None:
        t = gap.test
        what += f" (test llr {t.llr:+.2f}, seen {t.seen:.1f} of {t.passes:.1f} passes, " \
            f"decision {t.decision:+d})"
    return what


Score = Callable[[list[list[MapElement]], list[list[MapElement]]], float]
"""The mAP of maps (one per tile) against their truths."""


def report(name: str, finals: Sequence[Final], score_of: Score) -> None:
    truths = [f.truth for f in finals]
    published = score_of(truths, [f.published for f in finals])
    offline = score_of(truths, [f.offline for f in finals])
    print(f"{name}: {len(finals)} tiles; published {published:.1f} mAP, offline {offline:.1f} "
          f"({published - offline:+.1f})")
    print("| cause | lost real (a) | stale spurious (b) | mAP with it fixed | gain |")
    print("|---|---|---|---|---|")
    every = [g for f in finals for g in f.gaps]
    for cause in (*CAUSES, *KEPT):
        mine = [g for g in every if g.cause == cause]
        if not mine:
            continue
        maps = [fixed(f, [g for g in f.gaps if g.cause == cause]) for f in finals]
        score = score_of(truths, maps)
        lost = sum(g.lost for g in mine)
        print(f"| {cause} | {lost} | {len(mine) - lost} | {score:.1f} | {score - published:+.1f} |")
    every = [g for g in every if g.cause in CAUSES]
    everything = score_of(truths, [fixed(f, [g for g in f.gaps if g.cause in CAUSES]) for f in finals])
    lost = sum(g.lost for g in every)
    gain = everything - published
    print(f"| all of (a), (b) | {lost} | {len(every) - lost} | {everything:.1f} | {gain:+.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--trips", type=int, default=40)
    parser.add_argument("--seed", type=int, default=900_000)
    parser.add_argument("--noise", choices=NOISE_CHOICES, default="standard", help="perception-noise model")
    parser.add_argument("--settings", type=lambda t: t.split(","), default=["contract", "scenes"],
                        help="comma-separated, of contract,scenes")
    parser.add_argument("--verbose", action="store_true", help="print every difference")
    add_smoke_flag(parser, scenes=1, trips=6)
    args = parse_args(parser)
    unknown = [s for s in args.settings if s not in ("contract", "scenes")]
    if unknown:
        parser.error(f"--settings: unknown {', '.join(unknown)}")
    cfg = EvalConfig(half_range_m=TileFrame(TILE).extent().size_m / 2)

    def score_of(truths: list[list[MapElement]], maps: list[list[MapElement]]) -> float:
        return evaluate(truths, maps, cfg).mean_ap

    print(f"seeds {args.seed}..{args.seed + args.scenes - 1}, noise {args.noise}, {args.trips} trips")
    for name in args.settings:
        finals = []
        for seed in range(args.seed, args.seed + args.scenes):
            final, held = stream(seed, args.trips, args.noise, name == "contract")
            final.gaps = attribute(final, held)
            finals.append(final)
            if args.verbose:
                for gap in final.gaps:
                    print(f"  {name} {seed}: {describe(gap)}")
        report(name, finals, score_of)


if __name__ == "__main__":
    main()
