"""Synthetic tiles, noisy trips and a small median fuser for the tile updater's tests."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent, TripBatch
from egcvmap_stream.geometry import clip_element, resample
from egcvmap_stream.geometry.segments import point_to_polyline_mean
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame, tile_of
from egcvmap_stream.updater import Publication, TileUpdater

SECOND = 1_000_000_000
N_POINTS = 20


def tile_at(lat: float, lon: float = 11.57) -> str:
    return tile_of(lon, lat)


def ground_truth(extent: TileExtent, rng: np.random.Generator) -> list[MapElement]:
    """Dividers across the tile (into the margin), stop lines and crosswalks, local metres."""
    h = extent.size_m / 2 + extent.margin_m
    out: list[MapElement] = []
    for y in (-9.0, -5.5, -2.0, 1.5, 5.0, 8.5):
        tilt = rng.uniform(-0.05, 0.05)
        xs = np.linspace(-h, h, 7)
        out.append(MapElement(ElementClass.LANE_DIVIDER, np.c_[xs, y + tilt * xs]))
    for x in (-14.0, 14.0):
        out.append(MapElement(ElementClass.STOP_LINE, [[x, -9.0], [x, -2.0]]))
        out.append(MapElement(ElementClass.STOP_LINE, [[x, 1.5], [x, 8.5]]))
    for x in (-18.0, 18.0):
        ring = [[x - 1.5, -10.0], [x + 1.5, -10.0], [x + 1.5, 10.0], [x - 1.5, 10.0]]
        out.append(MapElement(ElementClass.CROSSWALK, ring))
    return out


@dataclass
class TripMaker:
    """Noisy observations of a ground truth: a per-trip offset, point jitter, misses."""

    tile: str
    rng: np.random.Generator
    offset_sigma_m: float = 0.5 / np.sqrt(2)  # 0.5 m RMS offset in the plane
    jitter_m: float = 0.05
    miss_rate: float = 0.05
    seq: int = 0

    def local_trip(self, truth: Sequence[MapElement], captured_at_ns: int,
                   visibility: dict[int, float] | None = None) -> LocalTrip:
        self.seq += 1
        offset = self.rng.normal(0.0, self.offset_sigma_m, 2)
        elements = []
        for i, e in enumerate(truth):
            p_seen = (visibility or {}).get(i, 1.0 - self.miss_rate)
            if self.rng.random() >= p_seen:
                continue
            pts = e.points + offset + self.rng.normal(0.0, self.jitter_m, e.points.shape)
            elements.append(MapElement(e.cls, pts, 0.9))
        return LocalTrip(f"v{self.seq % 7}", f"t{self.seq:05d}", captured_at_ns, tuple(elements))

    def batch(self, truth: Sequence[MapElement], captured_at_ns: int,
              visibility: dict[int, float] | None = None) -> TripBatch:
        trip = self.local_trip(truth, captured_at_ns, visibility)
        return to_batch(self.tile, trip)


def to_batch(tile: str, trip: LocalTrip) -> TripBatch:
    frame = TileFrame(tile)
    elements = tuple(MapElement(e.cls, frame.to_lonlat(e.points), e.score) for e in trip.elements)
    return TripBatch(trip.vehicle_id, trip.trip_id, tile, trip.captured_at_ns, elements)


class MedianFuser:
    """Cluster trip elements greedily, then take the coordinate-wise median of each cluster.

    An element joins the nearest cluster of its class whose running mean lies within
    ``join_m`` (polyline Chamfer), else starts a new one; score = share of trips observing it.
    """

    name = "median"
    model_id = "median-test-1"
    join_m = 1.5

    def __init__(self) -> None:
        self._pieces: dict[tuple[str, str, TileExtent], list[tuple[ElementClass, np.ndarray]]] = {}

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        clusters: list[tuple[ElementClass, list[np.ndarray]]] = []
        for trip in trips:
            for cls, pts in self._trip_pieces(trip, extent):
                self._assign(clusters, cls, pts)
        out = []
        for cls, members in clusters:
            fused = np.median(np.stack(members), axis=0)
            out.append(MapElement(cls, fused, len(members) / max(len(trips), 1), None, len(members)))
        return out

    def _trip_pieces(self, trip: LocalTrip, extent: TileExtent) -> list[tuple[ElementClass, np.ndarray]]:
        key = (trip.vehicle_id, trip.trip_id, extent)
        if key not in self._pieces:
            self._pieces[key] = [
                (e.cls, resample(piece, N_POINTS, e.cls.is_closed))
                for e in trip.elements
                for piece in clip_element(e.points, e.cls.is_closed, extent.bounds_m)
            ]
        return self._pieces[key]

    def _assign(self, clusters: list[tuple[ElementClass, list[np.ndarray]]], cls: ElementClass,
                pts: np.ndarray) -> None:
        same = [k for k, (c, _) in enumerate(clusters) if c is cls]
        if same:
            means = np.stack([np.mean(clusters[k][1], axis=0) for k in same])
            d = point_to_polyline_mean(pts[None], means, cls.is_closed)[0]
            best = int(np.argmin(d))
            if d[best] < self.join_m:
                members = clusters[same[best]][1]
                members.append(_align(pts, means[best], cls.is_closed))
                return
        clusters.append((cls, [pts]))


def _align(pts: np.ndarray, anchor: np.ndarray, closed: bool) -> np.ndarray:
    options = np.stack([pts, pts[::-1]])
    if closed:
        options = np.stack([np.roll(o, s, axis=0) for o in options for s in range(len(pts))])
    costs = np.abs(options - anchor[None]).sum(axis=(1, 2))
    return options[int(np.argmin(costs))]


def random_trip_batch(tile: str, rng: np.random.Generator, vehicle_id: str, trip_id: str,
                      captured_at_ns: int, n_elements: int = 3) -> TripBatch:
    """A batch of random dividers inside ``tile``."""
    h = TileFrame(tile).extent(5.0).size_m / 2
    elements = tuple(
        MapElement(ElementClass.LANE_DIVIDER, rng.uniform(-h, h, (4, 2)), 0.9) for _ in range(n_elements)
    )
    return to_batch(tile, LocalTrip(vehicle_id, trip_id, captured_at_ns, elements))


def drive_once(updater: TileUpdater, batch: TripBatch, fused: Sequence[MapElement],
               now_ns: int) -> Publication | None:
    """Offer one batch, fuse at the next deadline with ``fused`` as the fuser's result."""
    assert updater.on_batch(batch, now_ns).accepted
    deadline = updater.next_deadline_ns()
    assert deadline is not None
    request = updater.poll(max(deadline, now_ns))
    assert request is not None
    return updater.on_fused(request, fused, max(deadline, now_ns), "test", "test-1")


def settle(updater: TileUpdater, fuser: MedianFuser, clock: FakeClock, until_ns: int) -> list[Publication]:
    """Run the updater's deadlines up to ``until_ns``, fusing synchronously; the clock ends there."""
    publications: list[Publication] = []
    for _ in range(10_000):
        deadline = updater.next_deadline_ns()
        if deadline is None or deadline > until_ns:
            break
        clock.set(max(deadline, clock.now_ns()))
        request = updater.poll(clock.now_ns())
        if request is not None:
            fused = fuser.fuse(request.trips, request.extent)
            pub = updater.on_fused(request, fused, clock.now_ns(), fuser.name, fuser.model_id)
            if pub is not None:
                publications.append(pub)
    else:
        raise AssertionError("the updater never went idle")
    clock.set(max(until_ns, clock.now_ns()))
    return publications
