"""What the tile updater keeps of each window trip's evidence between fusions.

A trip's observations (its pieces clipped to the tile and resampled) take a clip and a
resample to make, so they are kept while the trip is in the window. Its coverage is its ring
(``LocalTrip.coverage_m``), which the trip holds anyway and which is tested as it is
(``coverage.ring_contains``: no polygon is made unless the ring needs GEOS's repair). A
coverage estimated from a trip's own pieces (no ring) is a raster that takes more work to
make again: kept whole.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from egcvmap_stream.domain import LocalTrip, TileExtent
from egcvmap_stream.updater.evidence import EvidenceConfig, Observations, TripEvidence


@dataclass(slots=True)
class RingedTrip:
    """What a trip that sent a ring keeps: its observations and its alignment memo
    (``TripEvidence.aligned``, carried from one fusion's evidence to the next)."""

    observations: Observations
    aligned: bytes = b""


# What a window trip keeps: its observations when it sent a ring, else its whole evidence.
KeptEvidence = RingedTrip | TripEvidence


def has_ring(trip: LocalTrip) -> bool:
    """Whether the trip's coverage is its ring (``TripEvidence.of``), not an estimate."""
    return trip.coverage_m is not None and len(trip.coverage_m) >= 3


def kept_evidence(
    observations: Observations, trip: LocalTrip, extent: TileExtent, config: EvidenceConfig
) -> KeptEvidence:
    """What to keep of the evidence of ``trip``, whose ``observations`` these are
    (``TripEvidence.of_trip``; ``evidence_of`` makes the rest per fusion)."""
    if has_ring(trip):
        return RingedTrip(observations)
    return TripEvidence.of_trip(observations, trip.coverage_m, extent, config)


def evidence_of(kept: Sequence[KeptEvidence], trips: Sequence[LocalTrip]) -> list[TripEvidence]:
    """The window's evidence from what was kept of each of ``trips``, each ring its coverage."""
    return [k if k.__class__ is TripEvidence else TripEvidence(k.observations, trip.coverage_m, k.aligned)
            for k, trip in zip(kept, trips, strict=True)]  # (the class read: isinstance is a call)


def keep_alignments(kept: Sequence[KeptEvidence], evidence: Sequence[TripEvidence]) -> None:
    """Carry each ringed trip's alignment memo from this fusion's ``evidence`` back to ``kept``."""
    for k, e in zip(kept, evidence, strict=True):
        if isinstance(k, RingedTrip):
            k.aligned = e.aligned

