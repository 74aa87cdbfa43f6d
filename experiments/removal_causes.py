"""Which rule of the updater removes the real markings that leave the published map.

Streams single-tile scenes trip by trip through ``TileUpdater`` as
``bench/bench_publication.py`` does (its configuration, 10-trip window, each trip fused at
once, classical fuser), in its ``contract`` (no coverage, no scores) and ``scenes``
(coverage rings) settings, and finds its false removals the same way: a published element
that matched the truth when it was added (``SHOWN`` of its points within 1 m), removed with
nothing published covering it afterwards (the truth never changes). Each one is attributed
to the step of ``hysteresis.reconcile`` (its module docstring) that dropped its id, read off
the updater's own decisions for that version (the matching, the existence tests and each
element's ``Outcome``, recorded as ``reconcile`` takes them):

* ``rejected, matched``: its test rejected it while a fused element was matched to it (4b,
  the fused element's test did not add it in its place);
* ``rejected, not proposed``: its test rejected it with no fused element matched to it (4d);
* ``merged into a kept element``: not rejected, no fused element matched to it, and
  ``publication.merge_share`` of it lies along the elements kept before it (4d);
* ``empty window``: no trips left;

each also split by whether its geometry still matched the truth when removed (a real
element moved off it by the tolerance, extent or shift rules first), and, for a merged
one, by what the kept element it lies along is. Per removal it records the llr history of
its test (one value per version), its observed / covering counts, its history of geometry
changes, and what the fused element lying along it became (added elsewhere, a fragment,
held with its test, or none proposed).

    .venv/bin/python experiments/removal_causes.py [--scenes 12] [--trips 40] [--seed 900000]
        [--noise standard] [--settings contract,scenes] [--verbose]
"""

from __future__ import annotations

import argparse
import collections
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_map_change import SHOWN, matched_share
from bench_publication import CONFIG
from bench_updater import TILE, to_batch
from change_latency import contract_only
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import MapElement
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.sim.noise import NOISE_CHOICES, with_noise
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import hysteresis
from egcvmap_stream.updater.existence import Existence
from egcvmap_stream.updater.hysteresis import Fate, Outcome
from egcvmap_stream.updater.publication import explained_share

CAUSES = ("rejected, matched", "rejected, not proposed", "merged into a kept element", "empty window",
          "other")


@dataclass
class Decisions:
    """What ``reconcile`` decided in its latest call: the matching, the tests and every fate."""

    measured: Any = None
    tests: Any = None
    fates: list[Fate] = field(default_factory=list)

    def clear(self) -> None:
        self.measured, self.tests, self.fates = None, None, []


def record_decisions() -> Decisions:
    """Make ``hysteresis.reconcile`` leave its decisions in the returned ``Decisions`` (it
    calls its steps through the module, so wrapping them there reads them unchanged)."""
    seen = Decisions()

    def wrap(name: str, keep: Callable[[Any, tuple[Any, ...]], None]) -> None:
        step = getattr(hysteresis, name)

        def recorded(*args: Any) -> Any:
            out = step(*args)
            keep(out, args)
            return out

        setattr(hysteresis, name, recorded)

    wrap("_measure", lambda out, _: setattr(seen, "measured", out))
    wrap("_existence_tests", lambda out, _: setattr(seen, "tests", out))
    wrap("_assemble", lambda _, args: setattr(seen, "fates", list(args[0])))
    return seen


@dataclass(frozen=True, slots=True)
class Removal:
    """One false removal and what the updater did."""

    seed: int
    trip: int
    element: MapElement
    cause: str
    on_truth: bool  # its geometry still matched the truth when removed
    fused_covers: bool  # the fuser's output covered it (SHOWN of it within 1 m) when removed
    test: Existence | None
    llr_history: tuple[float, ...]
    changes: tuple[str, ...]  # its geometry changes before, "<trip>:<outcome>"
    detail: str


def previous_fates(decisions: Decisions, count: int) -> dict[int, Fate]:
    """The fate of every previous element of the latest ``reconcile`` by its index.

    ``reconcile`` decides the matched previous elements first (by index), then the unmatched
    ones in order, then the unmatched candidates."""
    m = decisions.measured
    matched = sorted(m.matched_prev)
    unmatched = [i for i in range(count) if i not in m.matched_prev]
    order = [*matched, *unmatched]
    return dict(zip(order, decisions.fates[:len(order)], strict=True))


def candidate_fates(decisions: Decisions) -> list[tuple[MapElement, str, Existence]]:
    """Every candidate of the latest ``reconcile`` with its outcome and its test."""
    m = decisions.measured
    matched = sorted(m.matched_prev.items())
    unmatched_prev = m.candidate_row - len(matched)
    unmatched = [j for j in range(len(m.candidates)) if j not in m.matched_cur]
    out = [(m.candidates[j], decisions.fates[k].outcome.value, decisions.tests.proposed[j])
           for k, (_, j) in enumerate(matched)]
    start = len(matched) + unmatched_prev
    out += [(m.candidates[j], decisions.fates[start + k].outcome.value, decisions.tests.proposed[j])
            for k, j in enumerate(unmatched)]
    return out


def fused_there(element: MapElement, decisions: Decisions) -> str:
    """What became of the fused elements lying along ``element`` (``explain_share`` of it)."""
    pub, n = CONFIG.publication, CONFIG.identity.resample_points
    found = []
    for cand, outcome, test in candidate_fates(decisions):
        share = explained_share(element, [cand], pub, n)
        if share >= pub.explain_share:
            found.append(f"{outcome} ({100 * share:.0f} % along, test llr {test.llr:+.2f}, "
                         f"{test.seen:.1f}/{test.passes:.1f}, decision {test.decision:+d})")
    return "; ".join(found) or "none proposed there"


def kept_along(element: MapElement, kept: Sequence[MapElement], truth: Sequence[MapElement]) -> str:
    """The kept element ``element`` lies along most, and whether it is real."""
    pub, n = CONFIG.publication, CONFIG.identity.resample_points
    best = max(kept, key=lambda k: explained_share(element, [k], pub, n), default=None)
    if best is None:
        return "no kept element"
    real = "real" if matched_share(truth, best, 1.0) >= SHOWN else "spurious"
    covers = matched_share([best], element, 1.0)
    return (f"{real} {best.element_id} ({100 * explained_share(element, [best], pub, n):.0f} % of it "
            f"along, covering {100 * covers:.0f} %)")


def kept_kind(element: MapElement, kept: Sequence[MapElement], truth: Sequence[MapElement]) -> str:
    pub, n = CONFIG.publication, CONFIG.identity.resample_points
    best = max(kept, key=lambda k: explained_share(element, [k], pub, n), default=None)
    if best is None:
        return "none"
    return "real" if matched_share(truth, best, 1.0) >= SHOWN else "spurious"


def stream(seed: int, trips: int, noise: str, strip: bool, decisions: Decisions) -> tuple[list[Removal], int]:
    """One scene streamed as ``bench_publication.run_tile`` streams it: its false removals with
    their causes, and its number of real elements."""
    frame = TileFrame(TILE)
    scene = simulate_scene(seed, with_noise(SimConfig(n_trips=trips), noise))
    truth = list(scene.ground_truth)
    updater, fuser = CONFIG.build(TILE), make_fuser("classical")
    local = lambda e: e.with_points(frame.to_local(e.points))  # noqa: E731
    real_ids: set[str] = set()
    removed_real: set[str] = set()
    llrs: dict[str, list[float]] = collections.defaultdict(list)
    changes: dict[str, list[str]] = collections.defaultdict(list)
    removals: list[Removal] = []
    for k, trip in enumerate(scene.trips):
        batch = to_batch(trip, frame)
        batch = contract_only(batch) if strip else batch
        latest = updater.latest_update()
        before = {e.element_id: e for e in (latest.elements if latest else ())}
        state = updater.snapshot().latest
        previous = list(state.elements_m) if state is not None else []
        if not updater.on_batch(batch, batch.captured_at_ns).accepted:
            continue
        request = updater.poll(batch.captured_at_ns)
        if request is None:
            continue
        decisions.clear()
        fused = list(fuser.fuse(request.trips, request.extent))
        pub = updater.on_fused(request, fused, batch.captured_at_ns, fuser.name, fuser.model_id)
        if pub is None:
            continue
        now = updater.snapshot().latest
        assert now is not None
        for e, test in zip(now.elements_m, now.existence, strict=True):
            llrs[e.element_id or ""].append(round(test.llr, 2))
        for e in pub.diff.added:
            if matched_share(truth, local(e), 1.0) >= SHOWN:
                real_ids.add(e.element_id or "")
        for e in pub.diff.modified:
            changes[e.element_id or ""].append(f"{k}:{_geometry_change(e.element_id, decisions, previous)}")
        shown = [local(e) for e in pub.update.elements]
        gone = {i for i in set(pub.diff.removed) & real_ids - removed_real
                if matched_share(shown, local(before[i]), 1.0) < SHOWN}
        removed_real |= gone
        fates = previous_fates(decisions, len(previous)) if decisions.measured is not None else {}
        for idx, element in enumerate(previous):
            eid = element.element_id or ""
            if eid not in gone:
                continue
            removals.append(_removal(seed, k, idx, element, fates, decisions, now.elements_m, truth,
                                     tuple(llrs[eid]), tuple(changes[eid])))
    return removals, len(real_ids)


def _geometry_change(element_id: str | None, decisions: Decisions, previous: Sequence[MapElement]) -> str:
    fates = previous_fates(decisions, len(previous))
    for i, e in enumerate(previous):
        if e.element_id == element_id:
            return fates[i].outcome.value
    return "?"


def _removal(seed: int, trip: int, idx: int, element: MapElement, fates: dict[int, Fate],
             decisions: Decisions, kept: Sequence[MapElement], truth: Sequence[MapElement],
             llr_history: tuple[float, ...], changes: tuple[str, ...]) -> Removal:
    on_truth = matched_share(truth, element, 1.0) >= SHOWN
    if not fates:
        return Removal(seed, trip, element, CAUSES[3], on_truth, False, None, llr_history, changes, "")
    covers = matched_share(decisions.measured.candidates, element, 1.0) >= SHOWN
    fate = fates[idx]
    test = decisions.tests.tested[idx]
    there = fused_there(element, decisions)
    if fate.outcome is Outcome.HELD:
        cause = CAUSES[0]
        j = decisions.measured.matched_prev[idx]
        cand = decisions.tests.proposed[j]
        detail = (f"matched fused element's test llr {cand.llr:+.2f}, {cand.seen:.1f}/{cand.passes:.1f}, "
                  f"decision {cand.decision:+d}; fused there: {there}")
    elif fate.outcome is Outcome.REMOVED:
        cause, detail = CAUSES[1], f"fused there: {there}"
    elif fate.outcome is Outcome.MERGED:
        cause = CAUSES[2]
        detail = f"along {kept_along(element, kept, truth)}; fused there: {there}"
        cause = f"{cause} ({kept_kind(element, kept, truth)})"
    else:
        cause, detail = CAUSES[4], f"outcome {fate.outcome.value}; fused there: {there}"
    return Removal(seed, trip, element, cause, on_truth, covers, test, llr_history, changes, detail)


def describe(r: Removal) -> str:
    t = r.test
    test = "" if t is None else (f"test llr {t.llr:+.2f}, seen {t.seen:.1f} of {t.passes:.1f} passes "
                                 f"({100 * t.seen / max(t.passes, 1e-9):.0f} %), decision {t.decision:+d}; ")
    place = "on the truth" if r.on_truth else "moved off the truth"
    place += ", the fuser's output covers it" if r.fused_covers else ", the fuser's output does not cover it"
    return (f"{r.seed} trip {r.trip}: {r.element.cls.value} {r.element.element_id} {r.cause}, {place}; {test}"
            f"geometry changes [{' '.join(r.changes)}]; "
            f"llr by version [{' '.join(map(str, r.llr_history))}]; {r.detail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--trips", type=int, default=40)
    parser.add_argument("--seed", type=int, default=900_000)
    parser.add_argument("--noise", choices=NOISE_CHOICES, default="standard", help="perception-noise model")
    parser.add_argument("--settings", type=lambda t: t.split(","), default=["contract", "scenes"],
                        help="comma-separated, of contract,scenes")
    parser.add_argument("--verbose", action="store_true", help="print every false removal")
    add_smoke_flag(parser, scenes=1, trips=6)
    args = parse_args(parser)
    unknown = [s for s in args.settings if s not in ("contract", "scenes")]
    if unknown:
        parser.error(f"--settings: unknown {', '.join(unknown)}")
    decisions = record_decisions()
    print(f"seeds {args.seed}..{args.seed + args.scenes - 1}, noise {args.noise}, {args.trips} trips")
    for name in args.settings:
        removals: list[Removal] = []
        real = 0
        for seed in range(args.seed, args.seed + args.scenes):
            got, count = stream(seed, args.trips, args.noise, name == "contract", decisions)
            removals += got
            real += count
            if args.verbose:
                for r in got:
                    print(f"  {name} {describe(r)}")
        print(f"{name}: false removals {len(removals)}/{real} real elements "
              f"({100 * len(removals) / max(real, 1):.1f} %)")
        print("| cause | on the truth | moved off the truth | the fuser's output covers it | example |")
        print("|---|---|---|---|---|")
        by_cause: dict[str, list[Removal]] = collections.defaultdict(list)
        for r in removals:
            by_cause[r.cause].append(r)
        for cause, rs in sorted(by_cause.items(), key=lambda kv: -len(kv[1])):
            on = sum(r.on_truth for r in rs)
            example = f"{rs[0].seed} trip {rs[0].trip} {rs[0].element.cls.value}"
            covered = sum(r.fused_covers for r in rs)
            print(f"| {cause} | {on} | {len(rs) - on} | {covered} | {example} |")


if __name__ == "__main__":
    main()
