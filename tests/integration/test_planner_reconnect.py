"""A planner cut off from the map while its tile moves on catches up once its router is back,
though no later diff comes to reveal the gap."""

from __future__ import annotations

import pytest

from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.services import RouterProcess
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher

from .conftest import row_of_tiles, wait_for
from .test_live_path import _send_one_by_one, _settled, _worker

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("by_region", [False, True], ids=["tiles", "region"])
def test_a_planner_whose_router_restarts_gets_the_versions_it_missed(by_region: bool) -> None:
    """Worker and vehicle on router A; the planner on router B, chained to A. B goes down,
    the worker publishes three versions, B comes back on the same endpoint: the planner must
    reach the worker's latest version with no trip sent after B is back."""
    tile = row_of_tiles(1)[0]
    trips: list[str] = []
    with RouterProcess() as a, open_session(SessionConfig.client([a])) as worker_session, \
            open_session(SessionConfig.client([a])) as vehicle_session, \
            _worker(worker_session) as worker, \
            VehiclePublisher(vehicle_session, match_timeout_s=20.0) as vehicle:
        b_router = RouterProcess(["--connect", a])
        b = b_router.start()
        try:
            with open_session(SessionConfig.client([b], lease_ms=1000)) as planner_session, \
                    (TileSubscriber(planner_session, region=tile[:12]) if by_region
                     else TileSubscriber(planner_session, tiles=[tile])) as planner:
                _send_one_by_one(worker, vehicle, tile, trips, range(4), seed=3)
                assert wait_for(lambda: _settled(worker, planner, [tile], trips), 20.0)
                cut_off_at = planner.replica(tile)
                assert cut_off_at is not None
                b_router.stop()
                _send_one_by_one(worker, vehicle, tile, trips, range(4, 7), seed=3)
                latest = worker.loop.history.latest_version(tile)
                assert latest is not None and latest >= cut_off_at.version + 3
                assert planner.replica(tile) == cut_off_at  # nothing reached it meanwhile
                b_router = RouterProcess(["--connect", a], listen=b)
                b_router.start()
                assert planner.wait_version(tile, latest, 30.0), (planner.versions(), latest)
                assert _settled(worker, planner, [tile], trips)
                assert planner.worker_appearances >= 1 and planner.hash_mismatches == 0
        finally:
            b_router.stop()
