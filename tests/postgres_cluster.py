"""A throw-away PostgreSQL cluster for tests and benchmarks (Debian's ``postgresql`` server binaries).

``ScratchCluster.start()`` runs ``initdb`` into a temporary directory and ``pg_ctl start`` on a
free loopback port (unix sockets inside the data directory, so nothing is shared with a
system cluster). The server refuses to run as root, so as root the directory is given to
the ``postgres`` user and the binaries run through ``runuser``. ``stop()`` shuts it down
(``immediate``: nothing in it is worth keeping) and deletes the directory.

Fixtures: ``postgres_server`` (one cluster per test session; skipped, with the reason,
where no server binaries are found), ``postgres_dsn`` (a fresh database per test) and
``open_store`` (each kind of tile store, for tests parametrised by store).
"""

from __future__ import annotations

import glob
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from egcvmap_stream.store import TileStore

SERVER_USER = "postgres"
DATABASE_USER = "egcvmap"
#: ``open_store``'s type: ``(name="state", **options) -> TileStore``.
StoreOpener = Callable[..., TileStore]


def server_bin_dir() -> Path | None:
    """The newest ``/usr/lib/postgresql/<n>/bin`` holding ``initdb``, else ``initdb`` on PATH."""
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                        key=lambda p: int(Path(p).parent.parent.name) if Path(p).parent.parent.name.isdigit()
                        else 0)
    if candidates:
        return Path(candidates[-1]).parent
    found = shutil.which("initdb")
    return Path(found).parent if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ScratchCluster:
    """One temporary PostgreSQL server on 127.0.0.1; ``dsn(database)`` connects to it."""

    def __init__(self, bin_dir: Path, root: Path) -> None:
        self.bin_dir = bin_dir
        self.root = root
        self.data = root / "data"
        self.port = 0
        self._names = itertools.count(1)
        self._as_user: list[str] = []
        if os.geteuid() == 0:
            pwd.getpwnam(SERVER_USER)  # KeyError: no user to run the server as
            self._as_user = ["runuser", "-u", SERVER_USER, "--"]

    @classmethod
    def start(cls, bin_dir: Path | None = None) -> ScratchCluster:
        found = bin_dir or server_bin_dir()
        if found is None:
            raise FileNotFoundError("no PostgreSQL server binaries (initdb) found")
        root = Path(tempfile.mkdtemp(prefix="egcvmap-pg-"))
        cluster = cls(found, root)
        try:
            cluster._init_and_start()
        except BaseException:
            shutil.rmtree(root, ignore_errors=True)
            raise
        return cluster

    def _run(self, *args: str) -> None:
        result = subprocess.run([*self._as_user, *args], capture_output=True, text=True, timeout=120)
        if result.returncode != 0:
            raise RuntimeError(f"{args[0]} failed ({result.returncode}): {result.stderr.strip()[-2000:]}")

    def _init_and_start(self) -> None:
        self.data.mkdir()
        if self._as_user:
            entry = pwd.getpwnam(SERVER_USER)
            os.chown(self.root, entry.pw_uid, entry.pw_gid)
            os.chown(self.data, entry.pw_uid, entry.pw_gid)
        # --no-sync only skips fsyncing initdb's own files; the running server fsyncs every commit.
        self._run(str(self.bin_dir / "initdb"), "-D", str(self.data), "-U", DATABASE_USER,
                  "--auth=trust", "-E", "UTF8", "--no-sync", "--no-instructions")
        for _ in range(5):
            self.port = _free_port()
            options = (f"-p {self.port} -c listen_addresses=127.0.0.1 "
                       f"-c unix_socket_directories={self.data} -c max_connections=200")
            try:
                self._run(str(self.bin_dir / "pg_ctl"), "-D", str(self.data), "-l", str(self.root / "log"),
                          "-o", options, "-w", "-t", "60", "start")
                return
            except RuntimeError:  # the port was taken between probing and binding: another one
                continue
        raise RuntimeError(f"the scratch server did not start; log: {self.log_tail()}")

    def log_tail(self) -> str:
        log = self.root / "log"
        return log.read_text(errors="replace")[-2000:] if log.exists() else ""

    def dsn(self, database: str = "postgres") -> str:
        return f"postgresql://{DATABASE_USER}@127.0.0.1:{self.port}/{database}"

    def create_database(self) -> str:
        """A new empty database; returns its DSN."""
        import psycopg

        name = f"t{os.getpid()}_{next(self._names)}"
        with psycopg.connect(self.dsn(), autocommit=True) as connection:
            connection.execute(f'CREATE DATABASE "{name}"')
        return self.dsn(name)

    def stop(self) -> None:
        try:
            self._run(str(self.bin_dir / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[ScratchCluster]:
    if server_bin_dir() is None:
        pytest.skip("PostgreSQL server binaries not found (install the Debian package `postgresql`)")
    cluster = ScratchCluster.start()
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture
def postgres_dsn(postgres_server: ScratchCluster) -> str:
    return postgres_server.create_database()


@pytest.fixture(params=["sqlite", "postgresql"])
def open_store(request: pytest.FixtureRequest, tmp_path: Path) -> StoreOpener:
    """``open_store(name="state", **options)``: a tile store of each kind, reopened by name.

    SQLite: ``<tmp_path>/<name>/state.sqlite3``; PostgreSQL: one database per name on the
    session's scratch server.
    """
    if request.param == "sqlite":
        def open_sqlite(name: str = "state", **options: object) -> TileStore:
            return TileStore.in_dir(tmp_path / name, **options)

        return open_sqlite
    from egcvmap_stream.store.postgres import PostgresTileStore

    cluster: ScratchCluster = request.getfixturevalue("postgres_server")
    databases: dict[str, str] = {}

    def open_postgres(name: str = "state", **options: object) -> TileStore:
        if name not in databases:
            databases[name] = cluster.create_database()
        return PostgresTileStore(databases[name], **options)  # type: ignore[arg-type]

    return open_postgres
