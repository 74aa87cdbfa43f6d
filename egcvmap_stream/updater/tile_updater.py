"""The per-tile state machine: window -> trigger -> fusion request -> version and diff.

It never fuses, publishes or reads a clock itself. The owner (a worker loop, or replay with
a virtual clock) drives it:

* ``on_batch(batch, now_ns)`` for each received trip batch;
* ``poll(now_ns)`` whenever ``now_ns >= next_deadline_ns()``; a returned ``FusionRequest``
  is run by the owner (``fuser.fuse(request.trips, request.extent)``, off the receive
  thread) and answered with ``on_fused`` (or ``on_fusion_failed``);
* ``next_deadline_ns()`` after every call, to know when to poll next.

At most one fusion is in flight per tile; changes meanwhile coalesce into the next one.

Publishing rule: a fusion result becomes a new version when the elements changed (any
element added, removed or modified after hysteresis), or the fused window's trip ids,
fuser name or model id differ from the latest version's. A re-fusion of the same window
that changes nothing publishes nothing. So in steady state every window change publishes
a version whose diff is usually empty, and ``trip_ids`` always name the trips behind it.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from egcvmap_stream.domain import LocalTrip, MapElement, TileDiff, TileExtent, TileUpdate, TripBatch, TripKey
from egcvmap_stream.errors import InvalidMessage, StateError
from egcvmap_stream.geometry.points import split_rows
from egcvmap_stream.limits import new_elements
from egcvmap_stream.protocol import IngestStatus, Reason
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater.config import part_from_dict
from egcvmap_stream.updater.diff import diff_updates, empty_update
from egcvmap_stream.updater.evidence import EvidenceConfig
from egcvmap_stream.updater.existence import ACCEPTED, Existence, ExistenceConfig, thresholds
from egcvmap_stream.updater.hashing import content_hash_local
from egcvmap_stream.updater.hysteresis import reconcile
from egcvmap_stream.updater.identity import IdentityConfig
from egcvmap_stream.updater.inputs import quantise_fused, trip_observations
from egcvmap_stream.updater.publication import PublicationConfig
from egcvmap_stream.updater.state import PublishedState, UpdaterCounters, UpdaterState
from egcvmap_stream.updater.tolerance import ToleranceConfig
from egcvmap_stream.updater.triggers import Pending, TriggerConfig
from egcvmap_stream.updater.window import TripWindow, WindowConfig
from egcvmap_stream.updater.window_evidence import KeptEvidence, evidence_of, keep_alignments, kept_evidence

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class BatchOutcome:
    """What became of one offered batch.

    ``status``: the ingest reply's status; ``reason``: None when accepted, else
    ``duplicate_trip``, ``stale_trip``, ``outside_tile`` or ``future_trip``; ``evicted``:
    trips the admission pushed out.
    """

    key: TripKey
    status: IngestStatus
    reason: Reason | None
    detail: str
    evicted: tuple[TripKey, ...] = ()

    @property
    def accepted(self) -> bool:
        return self.status is IngestStatus.ACCEPTED


@dataclass(frozen=True, slots=True)
class FusionRequest:
    """One fusion to run: ``fuser.fuse(trips, extent)``, then ``TileUpdater.on_fused``.

    ``trips``: the window in tile-local metres, oldest first (may be empty once every trip
    expired; the result of fusing no trips is ``[]``). ``trigger``: ``debounce``, ``count``,
    ``staleness``, ``expiry`` or ``retry``. ``base_version``: the latest version when asked.
    """

    request_id: int
    tile: str
    trips: tuple[LocalTrip, ...]
    extent: TileExtent
    trip_keys: tuple[TripKey, ...]
    trip_ids: tuple[str, ...]
    requested_at_ns: int
    trigger: str
    base_version: int


@dataclass(frozen=True, slots=True)
class Publication:
    """A new version: the full state and the diff from the previous version (WGS84)."""

    update: TileUpdate
    diff: TileDiff


@dataclass(frozen=True, slots=True)
class UpdaterConfig:
    """The whole tile updater's configuration, one part per concern; ``build`` makes one tile's updater.

    ``window``: which trips a tile keeps (``window``); ``triggers``: when it fuses
    (``triggers``); ``identity``: which fused element is which published one
    (``identity``); ``tolerance``: how far a geometry may move unpublished
    (``tolerance``); ``evidence``: what a trip covers and observes (``evidence``);
    ``existence``: the test of whether an element exists (``existence``); ``publication``:
    what the recent trips must show before a published element changes
    (``publication``). How they combine is the ``hysteresis`` module docstring.
    ``to_dict()`` gives the plain form a recording stores as metadata and ``from_dict()``
    rebuilds it for replay.
    """

    window: WindowConfig = field(default_factory=WindowConfig)
    triggers: TriggerConfig = field(default_factory=TriggerConfig)
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    tolerance: ToleranceConfig = field(default_factory=ToleranceConfig)
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    existence: ExistenceConfig = field(default_factory=ExistenceConfig)
    publication: PublicationConfig = field(default_factory=PublicationConfig)

    def build(self, tile: str, resume: UpdaterState | None = None) -> TileUpdater:
        """A fresh updater for ``tile``, or one continuing from a snapshot (``resume``)."""
        return TileUpdater(self, tile, resume)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain JSON/msgpack-able form: ``{"window": {...}, "triggers": {...}, ...}``, one map per part."""
        return {f.name: asdict(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: object) -> UpdaterConfig:
        """Inverse of ``to_dict``; missing fields take defaults, unknown ones are refused.

        Also reads the form of earlier recordings, whose one ``diff`` section held what
        ``identity`` to ``publication`` hold now (``LEGACY_DIFF_FIELDS``).
        """
        if not isinstance(data, dict):
            raise InvalidMessage("config", "must be a map")
        sections = {name: dict(part) if isinstance(part, dict) else part for name, part in data.items()}
        if "diff" in sections:
            _merge_legacy_diff(sections)
        defaults = cls()
        parts: dict[str, Any] = {}
        for f in fields(cls):
            parts[f.name] = part_from_dict(type(getattr(defaults, f.name)), sections.get(f.name, {}), f.name)
        unknown = set(sections) - set(parts)
        if unknown:
            raise InvalidMessage(f"config.{sorted(map(str, unknown))[0]}", "unknown section")
        return cls(**parts)


# Each field of the one ``diff`` section of earlier recordings, and where it is now. A
# field that meant several things is now several fields of the same default value.
LEGACY_DIFF_FIELDS: dict[str, tuple[str, ...]] = {
    "match_distance_m": ("identity.match_distance_m", "tolerance.measure_distance_m"),
    "resample_points": ("identity.resample_points",),
    **{name: (f"tolerance.{name}",) for name in (
        "tolerance_floor_m", "tolerance_k", "tolerance_cap_m", "refine_ratio", "extent_tolerance_m")},
    **{name: (f"evidence.{name}",) for name in (
        "cover_share", "sight_length_m", "coverage_cell_m", "coverage_dilate_m", "align_radius_m",
        "align_min_points")},
    "observe_distance_m": ("evidence.observe_distance_m", "publication.shift_agree_m"),
    "observe_share": ("evidence.observe_share", "publication.explain_share", "publication.shift_share"),
    **{name: (f"existence.{name}",) for name in (
        "existence_alpha", "existence_beta", "removal_rate", "prior_detection_lane_divider",
        "prior_detection_stop_line", "prior_detection_crosswalk", "prior_weight", "min_detection_rate",
        "max_detection_rate")},
    **{name: (f"publication.{name}",) for name in (
        "evidence_trips", "move_distance_m", "shift_trips", "shift_distance_m", "shift_reach_m",
        "explain_distance_m")},
}


#: Fields added since recordings had one ``diff`` section: such a recording takes their defaults.
FIELDS_AFTER_LEGACY_DIFF = frozenset({"publication.merge_share", "tolerance.ring_extent_tolerance_m"})


def _merge_legacy_diff(sections: dict[str, Any]) -> None:
    """Spread an earlier recording's ``diff`` section over the parts that hold its fields now."""
    legacy = sections.pop("diff")
    if not isinstance(legacy, dict):
        raise InvalidMessage("diff", "must be a map")
    for name, value in legacy.items():
        if name not in LEGACY_DIFF_FIELDS:
            raise InvalidMessage(f"diff.{name}", "unknown field")
        for target in LEGACY_DIFF_FIELDS[name]:
            part, _, field_name = target.partition(".")
            section = sections.setdefault(part, {})
            if not isinstance(section, dict):
                raise InvalidMessage(part, "must be a map")
            section.setdefault(field_name, value)


class TileUpdater:
    """One tile's window, triggers, versions and stable ids. Build with ``UpdaterConfig.build``."""

    def __init__(self, config: UpdaterConfig, tile: str, resume: UpdaterState | None = None) -> None:
        self._config = config
        self._frame = TileFrame(tile)
        self._local_frame = self._frame.frame  # computed from the quadkey on each access: once
        self._extent = self._frame.extent(config.window.margin_m)
        self._window = TripWindow(config.window, self._frame)
        self._pending = Pending()
        self._in_flight: tuple[FusionRequest, Pending] | None = None
        self._next_request_id = 1
        self._latest: PublishedState | None = None
        self._counts: Counter[str] = Counter()
        self._observations: dict[tuple[str, str, str], KeptEvidence] = {}  # by TripKey's fields
        if resume is not None:
            self._restore(resume)

    @property
    def tile(self) -> str:
        return self._frame.quadkey

    @property
    def config(self) -> UpdaterConfig:
        return self._config

    @property
    def version(self) -> int:
        """The latest published version, 0 before the first."""
        return 0 if self._latest is None else self._latest.version

    @property
    def in_flight(self) -> FusionRequest | None:
        return None if self._in_flight is None else self._in_flight[0]

    @property
    def window_keys(self) -> tuple[TripKey, ...]:
        """The window's trips, oldest first."""
        return self._window.keys

    @property
    def counters(self) -> UpdaterCounters:
        return UpdaterCounters(**self._counts)

    def latest_update(self) -> TileUpdate | None:
        """The latest published version in WGS84 (what ``.../state`` answers), None before any.

        Made from the local-metre state on each call (``_to_update``, deterministic): a tile
        holds one form of its latest version, not two."""
        return None if self._latest is None else self._to_update(self._latest)

    def on_batch(self, batch: TripBatch, now_ns: int) -> BatchOutcome:
        """Offer a received batch; admitted trips mark the window changed."""
        self._expire(now_ns)
        verdict = self._window.offer(batch, now_ns)
        if verdict.reason is not None:
            self._counts[verdict.reason] += 1
            duplicate = verdict.reason is Reason.DUPLICATE_TRIP
            status = IngestStatus.DUPLICATE if duplicate else IngestStatus.REJECTED
            log.debug("tile %s: %s %s/%s: %s", self.tile, verdict.reason, batch.vehicle_id,
                      batch.trip_id, verdict.detail)
            return BatchOutcome(batch.key, status, verdict.reason, verdict.detail)
        self._counts["accepted"] += 1
        self._counts["evicted"] += len(verdict.evicted)
        self._pending = self._pending.with_arrival(now_ns)
        evicted = tuple(e.key for e in verdict.evicted)
        return BatchOutcome(batch.key, IngestStatus.ACCEPTED, None, "", evicted)

    def quarantine(self, keys: Sequence[TripKey]) -> None:
        """Drop trips the fuser cannot take from the window (they stay known: a resend is a duplicate)."""
        self._window.discard(keys)

    def next_deadline_ns(self) -> int | None:
        """When ``poll`` has work next (may be in the past: poll now); None when idle."""
        deadlines = [self._window.next_expiry_ns()]
        if self._in_flight is None:
            due = self._pending.due(self._config.triggers)
            deadlines.append(None if due is None else due[0])
        present = [d for d in deadlines if d is not None]
        return min(present) if present else None

    def poll(self, now_ns: int) -> FusionRequest | None:
        """Expire old trips; return a fusion request when one is due and none is in flight."""
        self._expire(now_ns)
        if self._in_flight is not None:
            return None
        due = self._pending.due(self._config.triggers)
        if due is None or due[0] > now_ns:
            return None
        entries = self._window.entries
        if not entries and self._latest is None:
            self._pending = Pending()  # nothing was ever published and nothing is left
            return None
        request = FusionRequest(
            request_id=self._next_request_id,
            tile=self.tile,
            trips=self._window.local_trips,
            extent=self._extent,
            trip_keys=tuple(e.key for e in entries),
            trip_ids=tuple(e.key.trip_id for e in entries),
            requested_at_ns=now_ns,
            trigger=due[1],
            base_version=self.version,
        )
        self._next_request_id += 1
        self._in_flight = (request, self._pending)
        self._pending = Pending()
        self._counts["fusions_requested"] += 1
        return request

    def on_fusion_failed(self, request: FusionRequest, now_ns: int) -> None:
        """The fusion raised: its changes become pending again, retried after a backoff."""
        pending = self._take_in_flight(request).merged(self._pending)
        self._pending = replace(pending, not_before_ns=now_ns + self._config.triggers.retry_backoff_ns)
        self._counts["fusions_failed"] += 1

    def on_fused(
        self,
        request: FusionRequest,
        elements_m: Sequence[MapElement],
        now_ns: int,
        fuser_name: str,
        model_id: str,
    ) -> Publication | None:
        """Turn the fuser's result into the next version, or None when nothing changed.

        ``elements_m``: the fuser's output for ``request`` (tile-local metres). Malformed
        output raises ``InvalidMessage`` and leaves the request in flight, so the owner can
        answer ``on_fusion_failed`` instead.
        """
        self._check_in_flight(request)
        fused = quantise_fused(elements_m)
        self._take_in_flight(request)
        self._counts["fusions_completed"] += 1
        # Trip keys as tuples of their fields (the same equality), hashed without a Python call each.
        keys = [(k.vehicle_id, k.trip_id, k.tile) for k in request.trip_keys]
        kept = list(map(self._observations_of, keys, request.trips))
        observations = evidence_of(kept, request.trips)
        self._prune_observations()
        previous = () if self._latest is None else self._latest.elements_m
        previous_se = () if self._latest is None else self._latest.standard_errors_m
        tested = set() if self._latest is None else {(k.vehicle_id, k.trip_id, k.tile)
                                                     for k in self._latest.tested_trips}
        fresh = [k not in tested for k in keys]
        version = self.version + 1
        held = () if self._latest is None else tuple(
            zip(self._latest.held_m, self._latest.held_existence, strict=True))
        result = reconcile(
            previous, previous_se, self._existence_of_latest(), fused, observations, fresh, self.tile,
            version, self._config, held,
        )
        keep_alignments(kept, observations)
        latest = self._latest
        if (
            latest is not None
            and not result.changed
            and latest.trip_ids == request.trip_ids
            and (latest.fuser, latest.model_id) == (fuser_name, model_id)
        ):
            self._counts["unchanged_fusions"] += 1
            return None
        published = PublishedState(
            version=version,
            parent_version=None if latest is None else latest.version,
            created_at_ns=now_ns,
            trip_ids=request.trip_ids,
            fuser=fuser_name,
            model_id=model_id,
            content_hash=content_hash_local(result.elements),
            elements_m=result.elements,
            standard_errors_m=result.standard_errors_m,
            existence=result.existence,
            tested_trips=request.trip_keys,
            held_m=tuple([e for e, _ in result.held]),
            held_existence=tuple([x for _, x in result.held]),
        )
        before = self.latest_update() or empty_update(self.tile)
        update = self._to_update(published, None if latest is None else (latest, before))
        self._latest = published
        self._counts["published"] += 1
        self._counts["elements_added"] += result.added
        self._counts["elements_removed"] += result.removed
        self._counts["elements_modified"] += result.modified
        log.debug("tile %s: version %d (+%d -%d ~%d) from %d trips", self.tile, version, result.added,
                  result.removed, result.modified, len(request.trips))
        return Publication(update, diff_updates(before, update))

    def snapshot(self) -> UpdaterState:
        pending = self._pending
        if self._in_flight is not None:
            pending = self._in_flight[1].merged(pending)
        return UpdaterState(
            tile=self.tile,
            window=self._window.batches,
            seen=self._window.seen_keys,
            latest=self._latest,
            pending=pending,
            next_request_id=self._next_request_id,
            counters=self.counters,
        )

    def _restore(self, state: UpdaterState) -> None:
        if state.tile != self.tile:
            raise StateError(f"state of tile {state.tile} restored into tile {self.tile}")
        self._window.restore(state.window, state.seen)
        self._pending = state.pending
        self._next_request_id = state.next_request_id
        self._counts = Counter({f.name: getattr(state.counters, f.name) for f in fields(UpdaterCounters)})
        if state.latest is not None:
            self._latest = state.latest

    def _check_in_flight(self, request: FusionRequest) -> None:
        if self._in_flight is None or self._in_flight[0].request_id != request.request_id:
            raise StateError(f"tile {self.tile}: fusion request {request.request_id} is not in flight")

    def _take_in_flight(self, request: FusionRequest) -> Pending:
        self._check_in_flight(request)
        assert self._in_flight is not None
        pending = self._in_flight[1]
        self._in_flight = None
        return pending

    def _expire(self, now_ns: int) -> None:
        expired = self._window.expire(now_ns)
        if expired:
            self._counts["expired"] += len(expired)
            self._pending = self._pending.with_expiry(now_ns)

    def _existence_of_latest(self) -> tuple[Existence, ...]:
        """The latest version's tests; a state stored without them counts each element accepted."""
        if self._latest is None:
            return ()
        if self._latest.existence or not self._latest.elements_m:
            return self._latest.existence
        accepted = Existence(llr=thresholds(self._config.existence)[1], decision=ACCEPTED)
        return (accepted,) * len(self._latest.elements_m)

    def _observations_of(self, key: tuple[str, str, str], trip: LocalTrip) -> KeptEvidence:
        obs = self._observations.get(key)
        if obs is None:
            pieces = trip_observations(trip, self._extent, self._config.identity.resample_points)
            obs = self._observations[key] = kept_evidence(pieces, trip, self._extent, self._config.evidence)
        return obs

    def _prune_observations(self) -> None:
        keep = {(k.vehicle_id, k.trip_id, k.tile) for k in self.window_keys}
        for key in [k for k in self._observations if k not in keep]:
            del self._observations[key]

    def _to_update(self, state: PublishedState, previous: tuple[PublishedState, TileUpdate] | None = None
                   ) -> TileUpdate:
        """WGS84 form of a version (a deterministic function of the local-metre state).

        ``previous``: a version and its WGS84 form; an element ``state`` holds as that version
        held it keeps its WGS84 form (the same function of the same element), so that a diff
        sees it unchanged without comparing it."""
        local = state.elements_m
        known: dict[int, MapElement] = {}
        if previous is not None:
            known = dict(zip(map(id, previous[0].elements_m), previous[1].elements, strict=True))
        ids = list(map(id, local))
        fresh = [e for e, i in zip(local, ids, strict=True) if i not in known]
        # Every new element's points converted in one pass (the conversion is point by point)
        # into one read-only buffer, each element's points a view of it.
        points = [e.points for e in fresh]
        lonlat = self._local_frame.to_lonlat(np.concatenate(points)) if fresh else np.zeros((0, 2))
        lonlat.flags.writeable = False
        views = split_rows(lonlat, np.fromiter(map(len, points), np.int64, len(fresh)))
        converted = new_elements([e.cls for e in fresh], views, [e.score for e in fresh],
                                 [e.element_id for e in fresh], [e.support for e in fresh])
        known.update(zip(map(id, fresh), converted, strict=True))
        elements = tuple(map(known.__getitem__, ids))
        return TileUpdate(
            tile=self.tile,
            version=state.version,
            parent_version=state.parent_version,
            created_at_ns=state.created_at_ns,
            trip_ids=state.trip_ids,
            fuser=state.fuser,
            model_id=state.model_id,
            content_hash=state.content_hash,
            elements=elements,
        )
