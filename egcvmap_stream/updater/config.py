"""Configuration of the tile updater's parts: window, triggers, diffs. Frozen values, apart from state.

Every field has a documented default. ``tile_updater.UpdaterConfig`` holds the three parts
and builds a tile's updater, beside the updater itself, so this module imports no part of
the updater.
"""

from __future__ import annotations

from dataclasses import dataclass

from egcvmap_stream.errors import InvalidMessage

SECOND_NS = 1_000_000_000
DAY_NS = 86_400 * SECOND_NS


@dataclass(frozen=True, slots=True)
class WindowConfig:
    """The per-tile sliding window of trips.

    ``max_trips``: the most recent trips kept, by ``captured_at_ns`` (ties broken by
    ``(vehicle_id, trip_id)``). ``max_age_ns``: a trip leaves the window once
    ``now_ns >= captured_at_ns + max_age_ns``. ``max_future_skew_ns``: a batch captured
    more than this after ``now_ns`` is rejected as ``future_trip``. ``seen_capacity``: how
    many accepted trip keys are remembered (oldest forgotten first), window or not, so a
    retried trip that already left the window is still a duplicate. ``margin_m``: the
    context margin around the tile; a batch with no element inside the tile plus this
    margin is rejected as ``outside_tile``, and fusion requests carry it in their extent.
    """

    max_trips: int = 10
    max_age_ns: int = 30 * DAY_NS
    max_future_skew_ns: int = 60 * SECOND_NS
    seen_capacity: int = 4096
    margin_m: float = 5.0

    def __post_init__(self) -> None:
        _require(self.max_trips >= 1, "window.max_trips", "must be >= 1")
        _require(self.max_age_ns > 0, "window.max_age_ns", "must be > 0")
        _require(self.max_future_skew_ns >= 0, "window.max_future_skew_ns", "must be >= 0")
        _require(self.seen_capacity >= self.max_trips, "window.seen_capacity", "must be >= max_trips")
        _require(self.margin_m >= 0, "window.margin_m", "must be >= 0")


@dataclass(frozen=True, slots=True)
class TriggerConfig:
    """When a changed window is fused.

    ``debounce_ns``: fuse once no new trip arrived for this quiet period.
    ``max_pending_trips``: fuse at once when this many new trips accumulated.
    ``max_staleness_ns``: fuse at the latest this long after the first unfused change, even
    while trips keep arriving. ``retry_backoff_ns``: after a failed fusion, wait this long
    before asking again. Trips expiring by age trigger a fusion at once.
    """

    debounce_ns: int = SECOND_NS // 2
    max_pending_trips: int = 5
    max_staleness_ns: int = 5 * SECOND_NS
    retry_backoff_ns: int = SECOND_NS

    def __post_init__(self) -> None:
        _require(self.debounce_ns >= 0, "triggers.debounce_ns", "must be >= 0")
        _require(self.max_pending_trips >= 1, "triggers.max_pending_trips", "must be >= 1")
        _require(self.max_staleness_ns >= 0, "triggers.max_staleness_ns", "must be >= 0")
        _require(self.retry_backoff_ns >= 0, "triggers.retry_backoff_ns", "must be >= 0")


@dataclass(frozen=True, slots=True)
class DiffConfig:
    """Stable ids, geometric and existence hysteresis.

    Distances are measured from points to polylines (``identity``) on elements resampled
    to ``resample_points`` points.

    ``match_distance_m``: a fused element keeps the id of a previous element of the same
    class when one lies along the other closer than this (the smaller one-sided mean
    distance; one-to-one, minimum total Chamfer distance). It is also the radius within
    which a trip's element counts as an observation of a fused element.

    Geometric hysteresis: a matched element is unchanged (keeps its previous geometry,
    score and support verbatim) while it moved less than its tolerance
    ``clip(tolerance_k * sqrt(se_prev^2 + se^2), tolerance_floor_m, tolerance_cap_m)``,
    ``se`` its standard error across the window's trips and ``se_prev`` the one remembered
    for the previous geometry (``hysteresis``, exact rule). ``refine_ratio``: an element
    whose standard error fell to at most this fraction of the remembered one is updated
    as soon as it moved ``tolerance_floor_m``.

    The distance of a matched pair is the *lateral offset on the overlap*: the smaller of
    the two one-sided mean point-to-polyline distances (``identity``), so a line whose
    ends grew or shrank has not moved. For open lines the *extent change* is the largest
    distance of an end of either line to the other line; a change under
    ``extent_tolerance_m`` alone is no modification.

    Existence by a sequential test per element (``existence``, ``evidence``): a trip's
    pass *covers* an element when the part of it inside the trip's coverage (its ring, or,
    without one, estimated from where its own elements lie as the classical fuser does:
    ``coverage_cell_m`` cells, dilated by ``coverage_dilate_m``) is at least
    ``min(sight_length_m, cover_share * length)`` long; its weight is the covered share of
    the element. It *observes* the element when at least ``observe_share`` of the covered
    points lie within ``observe_distance_m`` of the trip's same-class pieces. Wald's test at
    ``existence_alpha``, ``existence_beta`` weighs each pass: detection rate ``p1`` (the
    element's own, shrunk towards ``prior_detection_<class>`` with ``prior_weight`` passes,
    within ``[min_detection_rate, max_detection_rate]``) against ``removal_rate`` (remnants,
    false positives). A published element is removed when its test accepts *absent*; a fused
    element is added when its test over the window's trips accepts *exists*; the fuser's
    score plays no part. The geometry rules below read the most recent ``evidence_trips``
    covering trips. A matched element's geometry is replaced (tolerance rule above) only when
    more of the recent covering trips observe the fused geometry than the published one
    within ``move_distance_m``. A matched published element that not all of them observe
    there (nor its fused element), but that at least ``shift_trips`` of them see displaced
    alike, by ``shift_distance_m`` or more (pieces across it between ``move_distance_m``
    and ``shift_reach_m``, more of its points displaced than in place:
    ``evidence.recent_shift``), moves by the median displacement; faint old paint seen by
    a few trips does not hold a repainted line back. An unmatched fused element
    with ``observe_share`` of its points within ``explain_distance_m`` of a published one
    is a piece of it, not a new element. Trips are laid onto the published map first
    (``evidence.trip_offset``: closest points within ``align_radius_m``, then half and a
    quarter of it; not with fewer than ``align_min_points`` points). The evidence defaults
    were chosen on simulator validation seeds (900,000+), classical fuser; the class priors
    are the shares of covering passes that observed the truth's elements there (seeds
    900,000-900,003, 20 trips each: dividers and crosswalks 0.7, stop lines 0.27).
    """

    match_distance_m: float = 1.5
    resample_points: int = 20
    tolerance_floor_m: float = 0.15
    tolerance_k: float = 3.0
    tolerance_cap_m: float = 0.7
    refine_ratio: float = 0.5
    extent_tolerance_m: float = 10.0
    evidence_trips: int = 4
    cover_share: float = 0.5
    observe_distance_m: float = 1.0
    observe_share: float = 0.3
    move_distance_m: float = 0.5
    explain_distance_m: float = 1.0
    existence_alpha: float = 0.02
    existence_beta: float = 0.02
    removal_rate: float = 0.1
    prior_detection_lane_divider: float = 0.7
    prior_detection_stop_line: float = 0.3
    prior_detection_crosswalk: float = 0.7
    prior_weight: float = 4.0
    min_detection_rate: float = 0.2
    max_detection_rate: float = 0.95
    sight_length_m: float = 5.0
    coverage_cell_m: float = 2.0
    coverage_dilate_m: float = 6.0
    align_radius_m: float = 1.5
    align_min_points: int = 20
    shift_trips: int = 3
    shift_distance_m: float = 0.8
    shift_reach_m: float = 2.0

    def __post_init__(self) -> None:
        _require(self.match_distance_m > 0, "diff.match_distance_m", "must be > 0")
        _require(self.resample_points >= 2, "diff.resample_points", "must be >= 2")
        _require(self.tolerance_floor_m > 0, "diff.tolerance_floor_m", "must be > 0")
        _require(self.tolerance_k >= 0, "diff.tolerance_k", "must be >= 0")
        _require(
            self.tolerance_cap_m >= self.tolerance_floor_m, "diff.tolerance_cap_m", "must be >= floor"
        )
        _require(0 <= self.refine_ratio < 1, "diff.refine_ratio", "must be in [0, 1)")
        _require(self.extent_tolerance_m >= 0, "diff.extent_tolerance_m", "must be >= 0")
        _require(self.evidence_trips >= 1, "diff.evidence_trips", "must be >= 1")
        _require(0 < self.cover_share <= 1, "diff.cover_share", "must be in (0, 1]")
        _require(self.observe_distance_m > 0, "diff.observe_distance_m", "must be > 0")
        _require(0 < self.observe_share <= 1, "diff.observe_share", "must be in (0, 1]")
        _require(0 < self.existence_alpha < 0.5, "diff.existence_alpha", "must be in (0, 0.5)")
        _require(0 < self.existence_beta < 0.5, "diff.existence_beta", "must be in (0, 0.5)")
        _require(0 < self.removal_rate < self.min_detection_rate, "diff.removal_rate",
                 "must be in (0, min_detection_rate)")
        _require(self.min_detection_rate <= self.max_detection_rate < 1, "diff.max_detection_rate",
                 "must be in [min_detection_rate, 1)")
        for cls in ("lane_divider", "stop_line", "crosswalk"):
            _require(0 < getattr(self, f"prior_detection_{cls}") < 1, f"diff.prior_detection_{cls}",
                     "must be in (0, 1)")
        _require(self.prior_weight > 0, "diff.prior_weight", "must be > 0")
        _require(self.sight_length_m > 0, "diff.sight_length_m", "must be > 0")
        _require(self.coverage_cell_m > 0, "diff.coverage_cell_m", "must be > 0")
        _require(self.coverage_dilate_m >= 0, "diff.coverage_dilate_m", "must be >= 0")
        _require(1 <= self.shift_trips <= self.evidence_trips, "diff.shift_trips",
                 "must be in [1, evidence_trips]")
        _require(self.shift_distance_m > 0, "diff.shift_distance_m", "must be > 0")
        _require(self.shift_reach_m > self.move_distance_m, "diff.shift_reach_m", "must be > move_distance_m")


def _require(ok: bool, field_path: str, detail: str) -> None:
    if not ok:
        raise InvalidMessage(field_path, detail, reason="invalid_config")
