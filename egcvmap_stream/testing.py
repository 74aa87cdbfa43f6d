"""Test helpers shipped with the package: a fake clock and map comparison."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from egcvmap_stream.domain import MapElement


class FakeClock:
    """A clock that moves only when told; for core tests and offline replay."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = start_ns

    def now_ns(self) -> int:
        return self._now_ns

    def advance(self, delta_ns: int) -> int:
        if delta_ns < 0:
            raise ValueError("a clock never runs backwards")
        self._now_ns += delta_ns
        return self._now_ns

    def set(self, now_ns: int) -> None:
        if now_ns < self._now_ns:
            raise ValueError("a clock never runs backwards")
        self._now_ns = now_ns


def assert_maps_equal(
    actual: Sequence[MapElement], expected: Sequence[MapElement], atol: float = 0.0
) -> None:
    """Assert two element lists match one to one, in order, within ``atol`` per coordinate."""
    assert len(actual) == len(expected), f"{len(actual)} elements, expected {len(expected)}"
    for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
        assert a.cls is e.cls, f"[{i}] class {a.cls.value} != {e.cls.value}"
        assert a.element_id == e.element_id, f"[{i}] id {a.element_id} != {e.element_id}"
        assert a.points.shape == e.points.shape, f"[{i}] shape {a.points.shape} != {e.points.shape}"
        assert np.allclose(a.points, e.points, atol=atol, rtol=0), f"[{i}] points differ"
