"""The road surface as vehicles see it: worn paint and persistent paint that is not on the map.

Real markings fade unevenly, so some are missed by most trips (``ErrorConfig.wear_beta``),
and roads carry paint no survey maps: lines left from an earlier lane layout, tar seams
and cracks running along the lanes, old stop lines. Unlike random false positives, this
clutter sits at the same place for every trip (each detects it with its visibility), so
fusing more trips does not remove it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.geometry import Box
from egcvmap_stream.sim.config import ErrorConfig
from egcvmap_stream.sim.markings import Marking, offset_polyline

_LINE_ROLES = ("lane", "centre", "median", "edge")


def _stretch(m: Marking, rng: np.random.Generator, area: Box, length: int) -> np.ndarray | None:
    """A run of about ``length`` dense points of ``m`` starting inside ``area``."""
    p = m.points
    inside = np.flatnonzero(
        (p[:, 0] >= area[0]) & (p[:, 0] <= area[2]) & (p[:, 1] >= area[1]) & (p[:, 1] <= area[3])
    )
    if len(inside) < 4:
        return None
    a = int(inside[int(rng.integers(len(inside)))])
    run = p[a : a + length]
    return run if len(run) >= 4 else None


def weather_surface(
    markings: Sequence[Marking], rng: np.random.Generator, errors: ErrorConfig, area: Box
) -> tuple[Marking, ...]:
    """Markings with drawn wear, followed by clutter placed inside ``area``."""
    a, b = errors.wear_beta
    worn = [m.worn(float(rng.beta(a, b)) if a > 0 else 0.0) for m in markings]
    lines = [m for m in markings if m.role in _LINE_ROLES and len(m.points) >= 8]
    stops = [m for m in markings if m.role == "stop" and m.away is not None]
    clutter: list[Marking] = []
    for _ in range(int(rng.poisson(errors.clutter_per_scene))):
        wear = 1.0 - float(rng.uniform(*errors.clutter_visibility))
        kind = float(rng.random())
        if kind < 0.8 and lines:
            src = lines[int(rng.integers(len(lines)))]
            run = _stretch(src, rng, area, int(rng.integers(6, 30)))
            if run is None:
                continue
            side = float(rng.choice([-1.0, 1.0]))
            if kind < 0.45:  # an old line of a former lane layout
                d = np.full(len(run), side * float(rng.uniform(0.6, 1.8)))
            else:  # a tar seam or crack drifting across the lane
                d = side * (float(rng.uniform(0.8, 2.5)) + float(rng.normal(0.0, 0.04)) * np.arange(len(run)))
            clutter.append(Marking(ElementClass.LANE_DIVIDER, "clutter", offset_polyline(run, d), None, wear))
        elif stops:  # an old stop line before or behind the current one
            src = stops[int(rng.integers(len(stops)))]
            assert src.away is not None
            shift = np.asarray(src.away) * float(rng.choice([-1.0, 1.0])) * float(rng.uniform(1.5, 4.0))
            clutter.append(Marking(ElementClass.STOP_LINE, "clutter", src.points + shift, None, wear))
    return tuple(worn + clutter)
