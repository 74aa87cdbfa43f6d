"""When a published element changes: what the most recent covering trips say about it.

The existence test (``existence``) weighs every pass; the geometry rules read only the
most recent ``evidence_trips`` trips that covered an element (``recent_evidence``, newest
last), at two radii (``EvidenceConfig.observe_distance_m`` and ``move_distance_m``), and
whether they see it displaced alike (``recent_shift``) or lying along another element
(``explained_share``). How ``hysteresis.reconcile`` combines them is its module docstring.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ELEMENT_CLASSES, ElementClass, MapElement
from egcvmap_stream.geometry.row_kernels import masked_median_compiled
from egcvmap_stream.geometry.segments import count_near, displaced_rows
from egcvmap_stream.updater.config import require
from egcvmap_stream.updater.evidence import MISSED, OBSERVED, UNCOVERED, TripEvidence
from egcvmap_stream.updater.identity import RINGS, ResampleCache


@dataclass(frozen=True, slots=True)
class PublicationConfig:
    """What the recent covering trips must show before a published element changes.

    ``evidence_trips``: how many of the most recent covering trips are read.
    ``move_distance_m``: within it a trip sees an element where it is (a new geometry
    replaces the published one only when more recent trips see it there). ``shift_trips``,
    ``shift_distance_m``, ``shift_reach_m``, ``shift_share``, ``shift_agree_m``: a published
    element moves when at least ``shift_trips`` trips see ``shift_share`` of its points
    displaced alike, by ``shift_distance_m`` or more, within ``shift_reach_m``, their
    displacements within ``shift_agree_m`` of each other (``recent_shift``).
    ``explain_distance_m``, ``explain_share``: an element with that share of its points
    that close to another is a piece of it (``explained_share``; a new fused candidate
    within ``hysteresis.duplicate_distance_m`` when that is wider). ``merge_share``: a
    published element the fuser no longer proposes merges into the elements kept before it
    only when that share of its points lies that close to them (they cover it: the share at
    which the benchmarks call a marking covered); with less it stays, its own test deciding.
    Chosen on simulator validation seeds (900,000+), classical fuser.
    """

    evidence_trips: int = 4
    move_distance_m: float = 0.5
    shift_trips: int = 3
    shift_distance_m: float = 0.8
    shift_reach_m: float = 2.0
    shift_share: float = 0.3
    shift_agree_m: float = 1.0
    explain_distance_m: float = 1.0
    explain_share: float = 0.3
    merge_share: float = 0.8

    def __post_init__(self) -> None:
        section = "publication"
        require(self, section, "evidence_trips", self.evidence_trips >= 1, "must be >= 1")
        require(self, section, "move_distance_m", self.move_distance_m > 0, "must be > 0")
        require(self, section, "shift_trips", 1 <= self.shift_trips <= self.evidence_trips,
                "must be in [1, evidence_trips]")
        require(self, section, "shift_distance_m", self.shift_distance_m > 0, "must be > 0")
        require(self, section, "shift_reach_m", self.shift_reach_m > self.move_distance_m,
                "must be > move_distance_m")
        require(self, section, "shift_share", 0 < self.shift_share <= 1, "must be in (0, 1]")
        require(self, section, "shift_agree_m", self.shift_agree_m > 0, "must be > 0")
        require(self, section, "explain_distance_m", self.explain_distance_m > 0, "must be > 0")
        require(self, section, "explain_share", 0 < self.explain_share <= 1, "must be in (0, 1]")
        require(self, section, "merge_share", 0 < self.merge_share <= 1, "must be in (0, 1]")


class Recent(Enum):
    """What the most recent ``evidence_trips`` covering trips say about an element."""

    OBSERVED_ALL = "observed"  # every one observed it
    MISSED_ALL = "missed"  # every one missed it
    MIXED = "mixed"  # some did, some did not
    UNKNOWN = "unknown"  # fewer than evidence_trips trips covered it


def recent_evidence(row: NDArray[np.int8], config: PublicationConfig) -> NDArray[np.int8]:
    """The flags of the most recent ``evidence_trips`` trips that covered the element, newest last."""
    covered = row[row != UNCOVERED]
    return covered[-config.evidence_trips :]


def recent_verdict(row: NDArray[np.int8], config: PublicationConfig) -> Recent:
    """``Recent`` of one element's evidence row (``evidence.evidence_matrix``)."""
    recent = recent_evidence(row, config)
    if len(recent) < config.evidence_trips:
        return Recent.UNKNOWN
    if (recent == OBSERVED).all():
        return Recent.OBSERVED_ALL
    if (recent == MISSED).all():
        return Recent.MISSED_ALL
    return Recent.MIXED


def observed_recently(row: NDArray[np.int8], config: PublicationConfig) -> int:
    """How many of the most recent ``evidence_trips`` covering trips observed the element."""
    return int((recent_evidence(row, config) == OBSERVED).sum())


def recent_verdicts(rows: NDArray[np.int8], config: PublicationConfig) -> tuple[list[Recent], list[int]]:
    """``recent_verdict`` and ``observed_recently`` of every row of ``rows`` ``(E, T)`` at once."""
    covered = rows != UNCOVERED
    later = covered[:, ::-1].cumsum(axis=1)[:, ::-1]  # covering trips from each one to the newest
    recent = covered & (later <= config.evidence_trips)
    read = np.add.reduce(recent, axis=1)
    observed = np.add.reduce(recent & (rows == OBSERVED), axis=1)
    missed = np.add.reduce(recent & (rows == MISSED), axis=1)
    code = np.where(read < config.evidence_trips, 3,
                    np.where(observed == read, 0, np.where(missed == read, 1, 2)))
    return [_RECENT[c] for c in code.tolist()], observed.tolist()


_RECENT = (Recent.OBSERVED_ALL, Recent.MISSED_ALL, Recent.MIXED, Recent.UNKNOWN)


def explained_share(
    element: MapElement, others: Sequence[MapElement], config: PublicationConfig, n: int,
    cache: ResampleCache | None = None,
) -> float:
    """Share of ``element``'s points within ``explain_distance_m`` of a same-class one of ``others``."""
    same = [o for o in others if o.cls is element.cls]
    if not same:
        return 0.0
    cache = ResampleCache() if cache is None else cache
    lines = cache.rows(same, n)
    own = cache.rows([element], n)[0]
    segments = cache.segments(n, element.cls in RINGS)
    return count_near(cache.table(n)[own], segments, lines, config.explain_distance_m) / n


def explained(
    element: MapElement, others: Sequence[MapElement], config: PublicationConfig, n: int,
    cache: ResampleCache | None = None,
) -> bool:
    """Whether ``element`` lies along one of ``others`` (a piece of it): ``explain_share`` of it does."""
    return explained_share(element, others, config, n, cache) >= config.explain_share


def recent_shift(
    element: MapElement,
    row: NDArray[np.int8],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: PublicationConfig,
    n: int,
    cache: ResampleCache | None = None,
) -> NDArray[np.float64] | None:
    """Where the recent trips see ``element`` now: a translation, or None if they do not agree.

    Each of the most recent ``evidence_trips`` covering trips (``row``) is read point by
    point on the element's resampled points (after the trip's offset): a point sees the
    element *in place* when a same-class piece lies across from it (nearest vector along
    the element's direction under ``move_distance_m``) closer than ``move_distance_m``,
    *displaced* when the nearest such piece lies between ``move_distance_m`` and
    ``shift_reach_m``. A trip sees the element displaced when at least ``shift_share``
    of the points are displaced and no more are in place; its displacement is the median
    nearest-point vector of the displaced points. Old paint still faintly seen where the
    element was leaves its in-place points to a few trips, which then still count, so a
    repainted line is followed without all trips missing the old one. When at least
    ``shift_trips`` trips see it displaced within ``shift_agree_m`` of their median,
    the median of those is returned.
    """
    return recent_shifts([element], row[None], trips, offsets, config, n, cache)[0]


def recent_shifts(
    elements: Sequence[MapElement],
    rows: NDArray[np.int8],
    trips: Sequence[TripEvidence],
    offsets: Sequence[NDArray[np.float64]],
    config: PublicationConfig,
    n: int,
    cache: ResampleCache | None = None,
) -> list[NDArray[np.float64] | None]:
    """``recent_shift`` of each element (its evidence row ``rows[k]``), all the pairs of element
    and recent covering trip of a class read in one pass."""
    out: list[NDArray[np.float64] | None] = [None] * len(elements)
    if not elements:
        return out
    covered = rows != UNCOVERED
    later = covered[:, ::-1].cumsum(axis=1)[:, ::-1]  # covering trips from each one to the newest
    enough = np.add.reduce(covered, axis=1) >= config.evidence_trips
    recent = covered & (later <= config.evidence_trips) & enough[:, None]
    cache = ResampleCache() if cache is None else cache
    voters: list[NDArray[np.intp]] = []  # per class: the element of each vote, and the vote
    votes: list[NDArray[np.float64]] = []
    classes = [e.cls for e in elements]
    reported = [list(trip.observations) for trip in trips]  # each trip's classes, read without hashing
    for cls in [c for c in ELEMENT_CLASSES if c in classes]:  # each element votes within its class only
        has = np.array([cls in seen for seen in reported], dtype=bool)
        member = np.array([e.cls is cls for e in elements], dtype=bool)
        pair_element, pair_trip = (recent & member[:, None] & has[None, :]).nonzero()  # trips oldest first
        if len(pair_element) == 0:
            continue
        voter, vote = _shift_votes(cls, elements, pair_element, pair_trip, trips, offsets, config, n, cache)
        voters.append(voter)
        votes.append(vote)
    if not voters:
        return out
    voter, vote = np.concatenate(voters), np.concatenate(votes)
    counts = np.bincount(voter, minlength=len(elements))
    voted = (counts >= config.shift_trips).nonzero()[0]
    if not len(voted):
        return out
    # Every voted element's votes in one padded (K, V, 2) table, element by element (a median
    # takes them in any order): their median, those within shift_agree_m of it, and the median
    # of these, for all elements at once (as np.median).
    order = np.argsort(voter, kind="stable")
    taken = order[counts[voter[order]] >= config.shift_trips]
    sizes = counts[voted]
    slot = np.arange(len(taken)) - np.repeat(sizes.cumsum() - sizes, sizes)
    owner = np.repeat(np.arange(len(voted)), sizes)
    table = np.zeros((len(voted), int(sizes.max()), 2))
    table[owner, slot] = vote[taken]
    present = np.zeros(table.shape[:2], dtype=bool)
    present[owner, slot] = True
    gap = table - masked_median_compiled(table, present)[:, None, :]
    agree = present & (np.hypot(gap[..., 0], gap[..., 1]) < config.shift_agree_m)
    agreed = masked_median_compiled(table, agree)
    for k, count, shift in zip(voted.tolist(), np.add.reduce(agree, axis=1).tolist(), agreed, strict=True):
        if count >= config.shift_trips:
            out[k] = shift
    return out


def _shift_votes(
    cls: ElementClass, elements: Sequence[MapElement], pair_element: NDArray[np.intp],
    pair_trip: NDArray[np.intp], trips: Sequence[TripEvidence], offsets: Sequence[NDArray[np.float64]],
    config: PublicationConfig, n: int, cache: ResampleCache,
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """The displacement of each pair whose trip sees the element displaced: the pairs' elements
    ``(V,)`` and their displacements ``(V, 2)``."""
    closed = cls.is_closed
    used = sorted(set(pair_trip.tolist()))
    pieces = [trips[t].observations[cls] for t in used]
    sizes = np.array([p.shape[0] for p in pieces])
    first = dict(zip(used, (np.cumsum(sizes) - sizes).tolist(), strict=True))
    lo = np.array([first[t] for t in pair_trip.tolist()], dtype=np.intp)
    hi = lo + sizes[np.searchsorted(used, pair_trip)]
    pts = cache.stack([elements[k] for k in pair_element.tolist()], n)  # (G, n, 2)
    # Across, not along: a dash ending near a point's gap is not a displaced line.
    in_place, displaced, vec = displaced_rows(pts, np.asarray(offsets, dtype=np.float64)[pair_trip], lo, hi,
                                              np.concatenate(pieces), closed, config.move_distance_m,
                                              config.shift_reach_m)
    need = max(2, int(np.ceil(config.shift_share * n)))
    count = np.add.reduce(displaced, axis=1)
    seen = ((count >= need) & ~(np.add.reduce(in_place, axis=1) > count)).nonzero()[0]
    return pair_element[seen], masked_median_compiled(vec[seen], displaced[seen])
