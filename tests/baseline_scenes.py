"""A small seeded scene generator for fuser tests: a straight road with trips of partial views.

Deliberately simpler than the simulator: parallel lane dividers along a rotated road, one
stop line and one crosswalk; each trip sees a window along the road, shifted by its own
pose error, with point noise, a missed element now and then, a fragment gap and a false
positive.
"""

from __future__ import annotations

import numpy as np

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.geometry import clip_element

EXTENT = TileExtent()
LANE = ElementClass.LANE_DIVIDER
STOP = ElementClass.STOP_LINE
CROSS = ElementClass.CROSSWALK


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def road_scene(seed: int, n_trips: int = 6, shift_sigma_m: float = 0.3, noise_m: float = 0.05):
    """Ground truth (clipped to the tile) and trips, in tile-local metres."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, np.pi)
    rot = _rot(theta)
    offset = rng.uniform(-4, 4, size=2)
    n_lanes = int(rng.integers(2, 5))
    width = rng.uniform(3.0, 3.6)
    lateral = (np.arange(n_lanes + 1) - n_lanes / 2) * width
    along = np.linspace(-45, 45, 46)

    def world(pts: np.ndarray) -> np.ndarray:
        return pts @ rot.T + offset

    road: list[tuple[ElementClass, np.ndarray]] = [
        (LANE, world(np.stack([along, np.full_like(along, y)], axis=1))) for y in lateral
    ]
    stop_at = rng.uniform(5, 15)
    road.append((STOP, world(np.array([[stop_at, lateral[0]], [stop_at, 0.0]]))))
    cx = stop_at + rng.uniform(2, 3)
    road.append(
        (
            CROSS,
            world(
                np.array([[cx, lateral[0]], [cx + 4, lateral[0]], [cx + 4, lateral[-1]], [cx, lateral[-1]]])
            ),
        )
    )
    ground_truth = [
        MapElement(cls, piece)
        for cls, pts in road
        for piece in clip_element(pts, cls.is_closed, EXTENT.bounds_m)
    ]
    trips = []
    for t in range(n_trips):
        start = rng.uniform(-45, -5)
        window = (start, start + 50.0)
        shift = rng.normal(0, shift_sigma_m, size=2)
        elements: list[MapElement] = []
        for cls, pts in road:
            if rng.random() < 0.1:
                continue  # missed
            local = (pts - offset) @ rot  # road frame
            box = (window[0], -15.0, window[1], 15.0)
            for piece in clip_element(local, cls.is_closed, box):
                if cls is LANE and rng.random() < 0.3 and len(piece) > 10:
                    cut = int(rng.integers(3, len(piece) - 3))
                    parts = [piece[:cut], piece[cut + 1 :]]  # a 2 m gap
                else:
                    parts = [piece]
                for part in parts:
                    noisy = world(part) + shift + rng.normal(0, noise_m, size=part.shape)
                    elements.append(MapElement(cls, noisy))
        if rng.random() < 0.5:
            p = rng.uniform(-25, 25, size=2)
            d = rng.normal(size=2)
            elements.append(MapElement(LANE, np.stack([p, p + 5 * d / np.linalg.norm(d)])))
        coverage = world(np.array([[window[0], -15], [window[1], -15], [window[1], 15], [window[0], 15]]))
        trips.append(LocalTrip(f"vehicle-{t}", f"trip-{t}", t, tuple(elements), coverage_m=coverage + shift))
    return ground_truth, trips
