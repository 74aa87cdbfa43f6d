"""What the tile updater keeps of each window trip's evidence between fusions.

A trip's observations (its pieces clipped to the tile and resampled) take a clip and a
resample to make, so they are kept while the trip is in the window. Its coverage polygon
is not: a prepared GEOS polygon holds one to two KiB outside Python's heap per trip
(its locator index), about what the observations themselves hold. The trip keeps its ring
(``LocalTrip.coverage_m``), and per fusion the window's rings become polygons again in one
pass, the same geometry as ``TripEvidence.of`` makes of each. A coverage estimated from a
trip's own pieces (no ring) is a raster that takes more work to make again: kept whole.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from egcvmap_stream.domain import FloatArray, LocalTrip, TileExtent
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
    """The window's evidence from what was kept of each of ``trips``, the rings' polygons made at once."""
    ringed = [i for i, k in enumerate(kept) if not isinstance(k, TripEvidence)]
    rings = [ring for i in ringed if (ring := trips[i].coverage_m) is not None]
    polygons = dict(zip(ringed, coverage_polygons(rings), strict=True))
    return [k if isinstance(k, TripEvidence) else TripEvidence(k.observations, polygons[i], k.aligned)
            for i, k in enumerate(kept)]


def keep_alignments(kept: Sequence[KeptEvidence], evidence: Sequence[TripEvidence]) -> None:
    """Carry each ringed trip's alignment memo from this fusion's ``evidence`` back to ``kept``."""
    for k, e in zip(kept, evidence, strict=True):
        if isinstance(k, RingedTrip):
            k.aligned = e.aligned


def coverage_polygons(rings: Sequence[FloatArray]) -> list[shapely.Geometry]:
    """Each ring's valid, prepared polygon, as ``TripEvidence.of`` makes it, all in one pass."""
    if not rings:
        return []
    closed = np.concatenate([np.vstack([r, r[:1]]) for r in rings])
    ring_of = np.repeat(np.arange(len(rings)), [len(r) + 1 for r in rings])
    polygons = shapely.make_valid(shapely.polygons(shapely.linearrings(closed, indices=ring_of)))
    shapely.prepare(polygons)
    return list(polygons.tolist())
