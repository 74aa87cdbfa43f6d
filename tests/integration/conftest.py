"""Fixtures for tests on real zenoh: a loopback router, client sessions, synthetic trips."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import pytest

from egcvmap_stream.domain import Condition, ElementClass, MapElement, Trip
from egcvmap_stream.protocol import IngestStatus
from egcvmap_stream.services import RouterProcess
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_xy_to_quadkey
from egcvmap_stream.transport.ingest import IngestAck
from egcvmap_stream.transport.session import (
    SessionConfig,
    open_session,
)
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import UpdaterConfig

#: A z19 tile in Munich; ``row_of_tiles`` walks east from it.
BASE_TILE = tile_xy_to_quadkey(278_912 + 127, 181_600)
SECOND_NS = 1_000_000_000
#: Capture times of synthetic trips start an hour before the test run (well inside max age).
EPOCH_NS = time.time_ns() - 3600 * SECOND_NS


def fast_updater_config(window_trips: int = 10) -> UpdaterConfig:
    """Short debounce so tests see versions quickly."""
    return UpdaterConfig(
        window=WindowConfig(max_trips=window_trips, max_future_skew_ns=365 * 86_400 * SECOND_NS),
        triggers=TriggerConfig(debounce_ns=50_000_000, max_pending_trips=5, max_staleness_ns=500_000_000),
    )


def row_of_tiles(n: int, start: str = BASE_TILE) -> list[str]:
    x, y, _ = quadkey_to_tile_xy(start)
    return [tile_xy_to_quadkey(x + i, y) for i in range(n)]


def synthetic_trip(tiles: Sequence[str], index: int, seed: int = 0, vehicle: str | None = None,
                   dividers_y_m: Sequence[float] = (-3.5, 0.0, 3.5)) -> Trip:
    """A noisy observation of a straight road running east across ``tiles`` (one row).

    Lane dividers at ``dividers_y_m`` north of the first tile's centre and one crosswalk
    per tile; each trip shifts every element by about 0.2 m and jitters points by 5 cm.
    """
    rng = np.random.default_rng([seed, index])
    frame = TileFrame(tiles[0])
    length = 60.0 * len(tiles)
    x = np.linspace(-28.0, length - 32.0, 40)
    elements = []
    for y in dividers_y_m:
        pts = np.column_stack([x, np.full_like(x, y + rng.normal(0, 0.2))]) + rng.normal(0, 0.05, (len(x), 2))
        elements.append(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(pts)))
    for i in range(len(tiles)):
        cx = 60.0 * i + 10.0 + rng.normal(0, 0.2)
        ring = np.array([[cx - 2, -6.0], [cx + 2, -6.0], [cx + 2, 6.0], [cx - 2, 6.0]])
        ring = ring + rng.normal(0, 0.05, (4, 2))
        elements.append(MapElement(ElementClass.CROSSWALK, frame.to_lonlat(ring)))
    coverage = np.array([[-29.0, -12.0], [length - 31.0, -12.0], [length - 31.0, 12.0], [-29.0, 12.0]])
    return Trip(
        vehicle_id=vehicle or f"veh{index % 7}",
        trip_id=f"trip{seed}-{index}",
        captured_at_ns=EPOCH_NS + index * SECOND_NS,
        elements=tuple(elements),
        condition=Condition.NORMAL,
        coverage=frame.to_lonlat(coverage),
    )


def accepted_once(ack: IngestAck) -> bool:
    """The batch was accepted: answered so, or answered "duplicate" to a retry (the try before
    was accepted but its answer came after the per-try timeout, as under load it may)."""
    return ack.status is IngestStatus.ACCEPTED or (ack.status is IngestStatus.DUPLICATE and ack.attempts > 1)


def all_accepted_once(acks: Sequence[IngestAck]) -> bool:
    return bool(acks) and all(accepted_once(a) for a in acks)


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until true or ``timeout_s`` (for state owned by other threads)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


@pytest.fixture()
def router_endpoint() -> Iterator[str]:
    """A router of its own process, as production runs one (``RouterProcess`` says why)."""
    with RouterProcess() as endpoint:
        yield endpoint


@pytest.fixture()
def client_session(router_endpoint: str):
    """A factory of client sessions on the router, all closed at teardown."""
    opened = []

    def make():
        session = open_session(SessionConfig.client([router_endpoint]))
        opened.append(session)
        return session

    yield make
    for session in reversed(opened):
        session.close()


from .worker_stores import worker_store  # noqa: E402, F401 (a fixture for the store-parametrised tests)
