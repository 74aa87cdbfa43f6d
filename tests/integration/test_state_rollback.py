"""A worker killed with SIGKILL whose state then loses commits refuses to start, in one line.

The cases a backup or a damaged disk produce: the write-ahead log cut in half or overwritten
with random bytes, the ``-wal`` and ``-shm`` files deleted, the database replaced by an older
copy. Without the high-water mark each one started on older state (or empty), lost
acknowledged trips and published used version numbers again with other content.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import TileUpdate
from egcvmap_stream.keyexpr import state_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.store import STATE_FILE
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.vehicle import VehiclePublisher

from .conftest import accepted_once, row_of_tiles, synthetic_trip, wait_for
from .processes import ROOT, Service

pytestmark = [pytest.mark.integration, pytest.mark.slow]

REFUSAL = re.compile(r"^egcvmap worker: refusing to start on state that lost acknowledged commits: .*"
                     r"--accept-state-rollback")


def _args(endpoint: str, state_dir: Path, *extra: str) -> list[str]:
    return ["worker", "--connect", endpoint, "--state-dir", str(state_dir), "--worker-id", "rolled",
            "--fuser", "classical", "--debounce-ms", "20", "--max-pending-trips", "1",
            "--metrics-interval", "0", *extra]


def _state(session, tile: str) -> TileUpdate | None:
    result = get_replies(session, state_key(tile), timeout_s=2.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    return updates[0] if updates else None


def _stream(endpoint: str, state_dir: Path, session, tile: str, trips: range) -> int:
    """Run a worker, send ``trips`` acknowledged, wait for the last one's version, SIGKILL it."""
    worker = Service(_args(endpoint, state_dir))
    try:
        worker.wait_line(r"egcvmap worker rolled .* serving", 60.0)
        with VehiclePublisher(session) as vehicle:
            for i in trips:
                batch = next(b for b in split_trip(synthetic_trip([tile], i, seed=22)) if b.tile == tile)
                ack = vehicle.publish_batch_acked(batch, retries=20, timeout_s=1.0)
                assert accepted_once(ack), ack
                assert wait_for(lambda t=batch.trip_id: (u := _state(session, tile)) is not None
                                and t in u.trip_ids, 60.0)
        latest = _state(session, tile)
        assert latest is not None
        return latest.version
    finally:
        os.kill(worker.proc.pid, signal.SIGKILL)
        worker.proc.wait(timeout=30)


def _cut_wal(state: Path, older: Path) -> None:
    wal = state / (STATE_FILE + "-wal")
    os.truncate(wal, wal.stat().st_size // 2)


def _random_bytes_in_wal(state: Path, older: Path) -> None:
    wal = state / (STATE_FILE + "-wal")
    with wal.open("r+b") as f:
        f.seek(wal.stat().st_size // 2)
        f.write(random.Random(22).randbytes(256))


def _wal_and_shm_deleted(state: Path, older: Path) -> None:
    for suffix in ("-wal", "-shm"):
        (state / (STATE_FILE + suffix)).unlink(missing_ok=True)


def _older_copy(state: Path, older: Path) -> None:
    for suffix in ("", "-wal", "-shm"):
        (state / (STATE_FILE + suffix)).unlink(missing_ok=True)
        if (older / (STATE_FILE + suffix)).exists():
            shutil.copy(older / (STATE_FILE + suffix), state / (STATE_FILE + suffix))


DAMAGE = [_cut_wal, _random_bytes_in_wal, _wal_and_shm_deleted, _older_copy]


def test_a_state_that_lost_commits_is_refused_until_the_operator_accepts_it(
        router_endpoint: str, client_session, tmp_path: Path) -> None:
    tile = row_of_tiles(1)[0]
    session = client_session()
    state = tmp_path / "state"
    _stream(router_endpoint, state, session, tile, range(0, 3))
    shutil.copytree(state, tmp_path / "older")
    last_version = _stream(router_endpoint, state, session, tile, range(3, 8))
    assert (state / (STATE_FILE + "-wal")).stat().st_size > 0

    for damage in DAMAGE:
        damaged = tmp_path / damage.__name__
        shutil.copytree(state, damaged)
        damage(damaged, tmp_path / "older")
        run = subprocess.run([sys.executable, "-m", "egcvmap_stream.cli", *_args(router_endpoint, damaged)],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert run.returncode == 3, (damage.__name__, run.stdout, run.stderr)
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and REFUSAL.match(lines[0]), (damage.__name__, run.stderr)

    # The operator's word: the worker starts on the older state, which serves an older version.
    accepted = Service(_args(router_endpoint, tmp_path / "_older_copy", "--accept-state-rollback"))
    try:
        accepted.wait_line(r"egcvmap worker rolled .* serving", 60.0)
        assert any("state rollback accepted" in line for line in accepted.lines), accepted.lines[-10:]
        # the state queryable reaches this session's router shortly after "serving"
        assert wait_for(lambda: _state(session, tile) is not None, 30.0)
        served = _state(session, tile)
        assert served is not None and served.version < last_version
    finally:
        assert accepted.stop() == 0
