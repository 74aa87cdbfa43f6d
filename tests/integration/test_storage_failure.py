"""A worker whose disk fails: transient refusals on a full disk, death made visible otherwise.

Real failures, no mocks: the state lives on a small tmpfs that a filler file fills up
(needs the right to mount; skipped otherwise), or the worker runs under a file-size limit
(``RLIMIT_FSIZE``), which makes its next growing write fail with an I/O error.
"""

from __future__ import annotations

import contextlib
import os
import resource
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import TileUpdate, TripBatch
from egcvmap_stream.keyexpr import state_key, worker_key
from egcvmap_stream.protocol import IngestStatus, MessageKind
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.loop import STORAGE_FULL_DETAIL

from .conftest import accepted_once, row_of_tiles, synthetic_trip, wait_for
from .processes import ROOT, Service

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _args(endpoint: str, state_dir: Path, worker_id: str) -> list[str]:
    return ["worker", "--connect", endpoint, "--state-dir", str(state_dir), "--worker-id", worker_id,
            "--fuser", "classical", "--debounce-ms", "20", "--max-pending-trips", "1",
            "--metrics-interval", "0", "--rate-limit", "0"]


def _batches(tile: str, n: int) -> list[TripBatch]:
    return [next(b for b in split_trip(synthetic_trip([tile], i, seed=23)) if b.tile == tile)
            for i in range(n)]


def _alive(session, worker_id: str) -> bool:
    return any(reply.ok is not None for reply in session.liveliness().get(worker_key(worker_id), timeout=1.0))


def _state(session, tile: str) -> TileUpdate | None:
    result = get_replies(session, state_key(tile), timeout_s=2.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    return updates[0] if updates else None


@contextlib.contextmanager
def small_disk(where: Path, size: str) -> Iterator[Path]:
    where.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _fill(disk: Path) -> Path:
    """A file taking every free byte of ``disk``."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for size in (64 * 1024, 512, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, bytes(size))
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_refuses_at_once_as_transient_and_the_worker_resumes(
        router_endpoint: str, client_session, tmp_path: Path) -> None:
    tile = row_of_tiles(1)[0]
    batches = _batches(tile, 4)
    session = client_session()
    with small_disk(tmp_path / "disk", "8m") as disk:
        worker = Service(_args(router_endpoint, disk / "state", "fullish"))
        try:
            worker.wait_line(r"egcvmap worker fullish .* serving", 60.0)
            with VehiclePublisher(client_session()) as vehicle:
                ack = vehicle.publish_batch_acked(batches[0], retries=20, timeout_s=1.0)
                assert accepted_once(ack), ack
                filler = _fill(disk)
                for batch in batches[1:3]:
                    started = time.monotonic()
                    ack = vehicle.publish_batch_acked(batch, retries=0, timeout_s=10.0)
                    assert time.monotonic() - started < 5.0  # answered, not left to time out
                    assert ack.status is IngestStatus.REJECTED and ack.reason == "overloaded", ack
                    assert ack.detail == STORAGE_FULL_DETAIL
                assert _alive(session, "fullish") and worker.proc.poll() is None
                filler.unlink()
                for batch in batches[1:]:  # the refused ones sent again, and a new one
                    ack = vehicle.publish_batch_acked(batch, retries=5, timeout_s=2.0)
                    assert accepted_once(ack), ack
            assert wait_for(lambda: (u := _state(session, tile)) is not None
                            and batches[-1].trip_id in u.trip_ids, 60.0)
            assert set(_state(session, tile).trip_ids) >= {b.trip_id for b in batches[-3:]}  # type: ignore[union-attr]
        finally:
            assert worker.stop() == 0, worker.lines[-10:]


def test_a_loop_that_cannot_go_on_withdraws_liveliness_and_exits_non_zero(
        router_endpoint: str, client_session, tmp_path: Path) -> None:
    tile = row_of_tiles(1)[0]
    session = client_session()
    limit = 400_000  # bytes per file: the state's write-ahead log reaches it after a few trips

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    output = tmp_path / "worker.log"  # not under the limit: only files the worker opens are
    with output.open("w") as out:
        worker = subprocess.Popen([sys.executable, "-m", "egcvmap_stream.cli",
                                   *_args(router_endpoint, tmp_path / "state", "doomed")],
                                  cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, preexec_fn=limited)
    try:
        assert wait_for(lambda: _alive(session, "doomed"), 60.0)
        statuses = []
        with VehiclePublisher(client_session()) as vehicle:
            for batch in _batches(tile, 200):
                ack = vehicle.publish_batch_acked(batch, retries=0, timeout_s=5.0)
                statuses.append((ack.status, ack.reason))
                if ack.status is not IngestStatus.ACCEPTED:
                    break
        assert statuses[-1] == (IngestStatus.REJECTED, "internal_error"), statuses
        assert len(statuses) > 1  # it worked until the disk failed
        code = worker.wait(timeout=60)
        assert code == 4
        assert not _alive(session, "doomed")
        lines = output.read_text().splitlines()
        assert "egcvmap worker: stopped because the worker loop failed: StateError: tile state " \
            f"{tmp_path / 'state' / 'state.sqlite3'}: a write failed: disk I/O error" in lines, lines[-20:]
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()
