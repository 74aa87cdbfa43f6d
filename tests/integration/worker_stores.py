"""Worker processes on either store, for durability tests parametrised by store.

``worker_store`` is ``sqlite`` (one ``--state-dir`` that every worker of the test shares,
as on a shared volume; workers run from the repository root) or ``postgresql`` (a fresh
database on the scratch server, ``--store`` and ``--region``, and each worker in a
working directory of its own: processes that share nothing but the store and the router).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

from egcvmap_stream.services import ChildService
from egcvmap_stream.store import TileStore

from .processes import ROOT

#: Short leases keep the tests short; the default (5 s) is what the benchmarks measure.
TEST_LEASE_TIMEOUT_S = 2.0  # lease rows live 1.6 s: a loaded machine still renews in time


@dataclass(frozen=True)
class WorkerStore:
    kind: str
    state_dir: Path
    dsn: str = ""

    def options(self, region: str) -> list[str]:
        if self.kind == "sqlite":
            return ["--state-dir", str(self.state_dir)]
        return ["--store", self.dsn, "--region", region, "--lease-timeout", str(TEST_LEASE_TIMEOUT_S)]

    def start(self, worker_id: str, region: str, args: Sequence[str]) -> ChildService:
        """``egcvmap worker ARGS`` with this store's options, in the worker's working directory."""
        if self.kind == "sqlite":
            cwd = Path(ROOT)
        else:
            cwd = self.state_dir.parent / f"machine-{worker_id}"
            cwd.mkdir(exist_ok=True)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            p for p in (ROOT, os.environ.get("PYTHONPATH", "")) if p))
        # The store's options first: a repeated option in ``args`` overrides them.
        return ChildService(["worker", *self.options(region), "--worker-id", worker_id, *args], cwd=cwd,
                            env=env)

    def open(self) -> TileStore:
        """The store itself, unfenced, to check what it holds."""
        if self.kind == "sqlite":
            return TileStore.in_dir(self.state_dir)
        from egcvmap_stream.store.postgres import PostgresTileStore

        return PostgresTileStore(self.dsn)


def stored_worker(store: WorkerStore, endpoint: str, worker_id: str, region: str,
                  *extra: str) -> ChildService:
    """A classical worker fusing after every trip (window 6), a client of ``endpoint``."""
    return store.start(worker_id, region, [
        "--connect", endpoint, "--fuser", "classical", "--window-trips", "6", "--debounce-ms", "20",
        "--max-pending-trips", "1", "--metrics-interval", "0", *extra])


@pytest.fixture(params=["sqlite", "postgresql"])
def worker_store(request: pytest.FixtureRequest, tmp_path: Path) -> WorkerStore:
    if request.param == "sqlite":
        return WorkerStore("sqlite", tmp_path / "shared-state")
    cluster = request.getfixturevalue("postgres_server")
    return WorkerStore("postgresql", tmp_path / "store", cluster.create_database())
