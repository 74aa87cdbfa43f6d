"""Change latency of the published map per changed element, against Wald's expected sample size.

A single-tile scene whose map changes at trip ``at`` (one of the simulator's change kinds:
a divider shifted or removed, a crosswalk added or removed, a stop line moved) is streamed
trip by trip through ``TileUpdater`` (each trip fused at once, classical fuser). Each
changed element (an old one removed, a new one added; a shifted divider and a moved stop
line are one of each) is followed on its own:

* **covering trips**: trips whose coverage ring (the simulator's, also when the updater is
  not sent it) holds 80 % of the element (``bench_map_change.observes``);
* **reported**: the trip has a same-class piece along 30 % of the element, within
  ``REPORTED_M`` (less than the 1.2 m of a shifted divider);
* **p1, p0**: a removed element's share of covering trips that reported it before the
  change (p1) and after it (p0: remnants of the old paint, false positives); an added
  one's after (p1) and before (p0);
* **latency**: covering trips (and all new trips) from the change until the published map
  shows it for good: an added element has 80 % of its points within 0.5 m of a published
  same-class element, a removed one at most 20 % (``bench_map_change``'s criteria);
* **groups**: a removed divider, a removed or added crosswalk are existence decisions (the
  test); a shifted divider and a moved stop line are moves (the shift and tolerance rules,
  old and new line one element), reported without a Wald ratio;
* **Wald**: the expected number of passes for the decision at ``alpha = beta = 0.02`` from
  ``llr = 0`` (``[(1 - a) ln((1 - b) / a) + a ln(b / (1 - a))] / KL``, the KL of the truth
  after the change against the other rate), and from the opposite threshold (a published
  element's test starts at ``+ln 49``: ``2 ln 49 / KL``), where the published map starts a
  removal; an addition is a new candidate tested from ``llr = 0``;
* **configured test**: the passes the updater's own test needs on average, with its
  configured removal rate and its prior detection rate (not the measured ones): the
  distance to its threshold over its mean step under the measured rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bench_map_change import GONE, SHOWN, matched_share, observes
from bench_updater import TILE, to_batch

from egcvmap_stream.domain import Condition, MapElement, TripBatch
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import ChangeConfig, SimConfig, simulate_scene
from egcvmap_stream.sim.noise import with_noise
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import UpdaterConfig
from egcvmap_stream.updater.existence import prior_detection_rate, thresholds

REPORTED_M = 0.6
REPORTED_SHARE = 0.3
ALPHA = BETA = 0.02
EXISTENCE_KINDS = ("divider_removed", "crosswalk_added", "crosswalk_removed")
MOVE_KINDS = ("divider_shifted", "stop_line_moved")
RATE_FLOOR = 0.02  # measured rates are kept within [floor, 1 - floor] (a rate of 0 has no KL)


@dataclass(frozen=True, slots=True)
class ElementLatency:
    """One changed element: how long the published map took, against what the evidence allows."""

    kind: str
    seed: int
    role: str  # "removed" or "added"
    covering: int | None  # covering trips until shown for good; None: not within the run
    new_trips: int | None  # all trips of the tile until shown for good
    covering_after: int  # covering trips after the change
    p1: float
    p0: float
    wald_from_zero: float
    wald_from_threshold: float
    configured: float  # the updater's own test, its configured rates, from its starting point


def contract_only(batch: TripBatch) -> TripBatch:
    """What a client from the contract alone sends: elements without scores, nothing optional."""
    return TripBatch(batch.vehicle_id, batch.trip_id, batch.tile, batch.captured_at_ns,
                     tuple(MapElement(e.cls, e.points) for e in batch.elements), Condition.UNKNOWN, None)


def kl(p: float, q: float) -> float:
    """KL divergence of Bernoulli(p) from Bernoulli(q)."""
    return p * math.log(p / q) + (1.0 - p) * math.log((1.0 - p) / (1.0 - q))


def wald_expected(truth: float, other: float) -> float:
    """Wald's expected passes from ``llr = 0`` to decide for the rate ``truth`` against ``other``."""
    numerator = (1.0 - BETA) * math.log((1.0 - BETA) / ALPHA) + BETA * math.log(BETA / (1.0 - ALPHA))
    return numerator / kl(truth, other) if truth != other else math.inf


def configured_passes(config: UpdaterConfig, target: MapElement, role: str, truth: float) -> float:
    """Mean passes of the updater's test, configured p1 (the class prior) and p0, under ``truth``.

    A removal starts at the upper threshold and ends at the lower one; an addition goes from
    0 to above 0 (published while undecided but leaning to *exists*), one pass if its mean
    step is positive.
    """
    lower, upper = thresholds(config.existence)
    p1c, p0c = prior_detection_rate(target.cls, config.existence), config.existence.removal_rate
    step = truth * math.log(p1c / p0c) + (1.0 - truth) * math.log((1.0 - p1c) / (1.0 - p0c))
    if role == "removed":
        return (upper - lower) / -step if step < 0 else math.inf
    return 1.0 if step > 0 else math.inf


def measure_change(seed: int, kind: str, trips: int, at: int, config: UpdaterConfig,
                   noise: str = "standard", strip_optional: bool = False) -> list[ElementLatency]:
    """Every changed element of the scene (``seed``, ``kind``); empty when the layout has no such change.

    ``strip_optional``: send the batches as a contract-only client would (``contract_only``).
    """
    sim = SimConfig(n_trips=trips, change=ChangeConfig(at_trip=at, kinds=(kind,)))
    scene = simulate_scene(seed, with_noise(sim, noise))
    change = scene.change
    if change is None or not (change.removed or change.added):
        return []
    targets = [("removed", e) for e in change.removed] + [("added", e) for e in change.added]
    frame = TileFrame(TILE)
    updater, fuser = config.build(TILE), make_fuser("classical")
    n = len(targets)
    shown_at: list[tuple[int, int] | None] = [None] * n
    covering = [0] * n
    seen = {"before": [0] * n, "after": [0] * n}
    looked = {"before": [0] * n, "after": [0] * n}
    new_trips = 0
    for i, trip in enumerate(scene.trips):
        batch: TripBatch = to_batch(trip, frame)
        updater.on_batch(contract_only(batch) if strip_optional else batch, trip.captured_at_ns)
        request = updater.poll(trip.captured_at_ns)
        if request is not None:
            updater.on_fused(request, fuser.fuse(request.trips, request.extent), trip.captured_at_ns,
                             fuser.name, fuser.model_id)
        when = "before" if i < at else "after"
        for j, (_, target) in enumerate(targets):
            if observes(trip.coverage_m, [target]):
                looked[when][j] += 1
                seen[when][j] += matched_share(trip.elements, target, REPORTED_M) >= REPORTED_SHARE
        if i < at:
            continue
        new_trips += 1
        latest = updater.latest_update()
        shown = [e.with_points(frame.to_local(e.points)) for e in (latest.elements if latest else ())]
        for j, (role, target) in enumerate(targets):
            covering[j] += observes(trip.coverage_m, [target])
            share = matched_share(shown, target)
            ok = share >= SHOWN if role == "added" else share <= GONE
            if not ok:
                shown_at[j] = None
            elif shown_at[j] is None:
                shown_at[j] = (covering[j], new_trips)
    out = []
    for j, (role, target) in enumerate(targets):
        rate = {w: seen[w][j] / looked[w][j] if looked[w][j] else math.nan for w in seen}
        p1, p0 = (rate["before"], rate["after"]) if role == "removed" else (rate["after"], rate["before"])
        p1 = min(max(p1, RATE_FLOOR), 1 - RATE_FLOOR) if p1 == p1 else math.nan
        p0 = min(max(p0, RATE_FLOOR), 1 - RATE_FLOOR) if p0 == p0 else math.nan
        valid = p1 == p1 and p0 == p0 and p1 > p0
        truth, other = (p0, p1) if role == "removed" else (p1, p0)
        from_zero = wald_expected(truth, other) if valid else math.inf
        from_threshold = 2 * math.log((1 - BETA) / ALPHA) / kl(truth, other) if valid else math.inf
        got = shown_at[j]
        out.append(ElementLatency(
            kind, seed, role, got[0] if got else None, got[1] if got else None, covering[j], p1, p0,
            from_zero, from_threshold if role == "removed" else from_zero,
            configured_passes(config, target, role, truth) if truth == truth else math.nan))
    return out


def describe(r: ElementLatency) -> str:
    when = "never" if r.covering is None else f"{r.covering} covering ({r.new_trips} new) trips"
    wald = r.wald_from_threshold
    ratio = r.covering / wald if r.covering and math.isfinite(wald) else math.nan
    return (f"{r.kind} seed {r.seed} {r.role}: shown after {when} of {r.covering_after} covering; "
            f"p1 {r.p1:.2f} p0 {r.p0:.2f}; Wald from 0 {r.wald_from_zero:.1f}, from the published start "
            f"{r.wald_from_threshold:.1f} (ratio {ratio:.2f}); the configured test {r.configured:.1f}")


def summarise(name: str, rows: list[ElementLatency]) -> list[str]:
    """Per group (existence changes by the test; moves, by the shift rule): shown, latency, ratio to
    Wald (existence only: a move is not an existence decision), the 5-trip target where p1 >= 0.8."""
    lines = []
    for group, kinds in (("existence", EXISTENCE_KINDS), ("moves", MOVE_KINDS)):
        mine = [r for r in rows if r.kind in kinds]
        for role in ("removed", "added"):
            part = [r for r in mine if r.role == role]
            if not part:
                continue
            shown = sorted(r.covering for r in part if r.covering is not None)
            text = (f"{name} {group} {role}: {len(shown)}/{len(part)} shown; covering trips median "
                    f"{shown[len(shown) // 2] if shown else '-'}, max {shown[-1] if shown else '-'}")
            if group == "existence":
                pairs = [(r.covering, r.wald_from_threshold) for r in part
                         if r.covering is not None and math.isfinite(r.wald_from_threshold)]
                ratios = sorted(c / w for c, w in pairs)
                mid = ratios[len(ratios) // 2] if ratios else math.nan
                within = sum(c <= 1.25 * w for c, w in pairs)
                text += f"; ratio to Wald (from the published start) median {mid:.2f}, {within} within 1.25x"
            strong = [r for r in part if r.p1 >= 0.8]
            new5 = sum(r.new_trips is not None and r.new_trips <= 5 for r in strong)
            cov5 = sum(r.covering is not None and r.covering <= 5 for r in strong)
            lines.append(f"{text}; p1 >= 0.8: {len(strong)}, shown within 5 new trips {new5}, "
                         f"within 5 covering {cov5}")
    return lines
