"""Across processes: a router, a fleet, two workers on different regions, a planner."""

from __future__ import annotations

import json
from collections import defaultdict

import msgpack
import pytest

from egcvmap_stream import codec
from egcvmap_stream.keyexpr import metrics_key, state_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import TileFrame, region_of, split_trip, tile_xy_to_quadkey
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.transport.session import SessionConfig, open_session

from .conftest import wait_for
from .processes import Service, endpoint_from

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SEED = 4
TRIPS = 24
WINDOW = 10
#: The first tile column of a z12 region (x divisible by 128): a 3x3 district centred on it
#: has its west column in the neighbouring region.
CENTRE = TileFrame(tile_xy_to_quadkey(279_040, 181_600)).frame


def _expected_windows() -> dict[str, list[str]]:
    """Per tile, the trip ids of the last WINDOW batches the fleet sends (send order)."""
    district = simulate_district(SEED, DistrictConfig(centre_lon=CENTRE.lon0, centre_lat=CENTRE.lat0,
                                                      n_trips=TRIPS, change_at_fraction=None))
    per_tile: dict[str, list[str]] = defaultdict(list)
    for trip in district.trips:
        for batch in split_trip(trip):
            per_tile[batch.tile].append(batch.trip_id)
    return {tile: ids[-WINDOW:] for tile, ids in per_tile.items()}


def _metrics(session, worker_id: str) -> dict:
    result = get_replies(session, metrics_key(worker_id), timeout_s=5.0)
    assert result.replies, result.errors
    return msgpack.unpackb(result.replies[0].payload)


def _state(session, tile: str):
    result = get_replies(session, state_key(tile), timeout_s=5.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    return updates[0] if len(updates) == 1 else None


def test_fleet_two_workers_and_a_planner_in_separate_processes(tmp_path) -> None:
    expected = _expected_windows()
    regions = sorted({region_of(t) for t in expected})
    assert len(regions) == 2
    services: list[Service] = []
    try:
        router = Service(["router", "--listen", "tcp/127.0.0.1:0"])
        services.append(router)
        endpoint = endpoint_from(router.wait_line(r"listening on (tcp/\S+)", 30.0))
        workers = {}
        for n, region in enumerate(regions):
            worker_id = f"proc-w{n}"
            workers[worker_id] = region
            services.append(Service(["worker", "--connect", endpoint, "--region", region, "--worker-id",
                                     worker_id, "--debounce-ms", "50", "--metrics-interval", "0"]))
        for service in services[1:]:
            service.wait_line(r"serving \d{12}", 60.0)
        out = tmp_path / "planner.json"
        planner_args = ["--connect", endpoint, "--out", str(out)]
        for region in regions:
            planner_args += ["--region", region]
        planner = Service(planner_args, module="workers.planner_demo")
        services.append(planner)
        planner.wait_line(r"planner ready", 60.0)
        fleet = Service(["fleet", "--connect", endpoint, "--seed", str(SEED), "--trips", str(TRIPS),
                         "--rate", "0", "--no-change", "--centre", f"{CENTRE.lon0},{CENTRE.lat0}"])
        services.append(fleet)
        summary = json.loads(fleet.wait_line(r"fleet summary (\{.*\})", 120.0).group(1))
        assert fleet.proc.wait(timeout=60) == 0
        assert summary["trips"] == TRIPS
        assert set(summary["tiles"]) == set(expected)

        with open_session(SessionConfig.client([endpoint])) as session:

            def settled() -> bool:
                for tile, ids in expected.items():
                    state = _state(session, tile)
                    if state is None or sorted(state.trip_ids) != sorted(ids):
                        return False
                return True

            assert wait_for(settled, 90.0, interval_s=0.3)
            metrics = {w: _metrics(session, w) for w in workers}
            accepted = sum(m["counters"].get("accepted", 0) for m in metrics.values())
            rejected = {k: n for m in metrics.values() for k, n in m["counters"].items()
                        if k.startswith("rejected.")}
            assert accepted == summary["batches"], (accepted, summary["batches"], rejected)
            assert not rejected
            served = {w: set(m["tiles"]) for w, m in metrics.items()}
            assert set.union(*served.values()) == set(expected)
            assert not set.intersection(*served.values())
            for worker_id, tiles in served.items():
                assert {region_of(t) for t in tiles} == {workers[worker_id]}
            finals = {tile: _state(session, tile) for tile in expected}

        def shown() -> dict[str, int]:
            latest: dict[str, int] = {}
            for line in planner.lines:
                parts = line.split()
                if len(parts) >= 3 and parts[0] == "tile":
                    latest[parts[1]] = int(parts[2].split("->v")[1])
            return latest

        def behind() -> dict[str, tuple[int | None, int]]:
            latest = shown()
            return {t: (latest.get(t), u.version) for t, u in finals.items()
                    if u is not None and latest.get(t) != u.version}

        assert wait_for(lambda: not behind(), 30.0, interval_s=0.1), (behind(), planner.lines[-20:])
        assert planner.stop() == 0
        replicas = json.loads(out.read_text())
        assert replicas["hash_mismatches"] == 0
        for tile, update in finals.items():
            assert update is not None
            got = replicas["tiles"][tile]
            assert (got["version"], got["content_hash"]) == (update.version, update.content_hash)
    finally:
        for service in reversed(services):
            service.stop()
