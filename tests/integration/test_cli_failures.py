"""Commands as real processes meeting a busy port, a silent router, a locked state dir or
Ctrl-C: each ends with one line naming what is wrong, never a Python traceback."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from .conftest import wait_for
from .processes import Service

pytestmark = pytest.mark.integration

GOLDEN = Path(__file__).resolve().parents[2] / "replay" / "golden"


@pytest.fixture()
def busy_port() -> Iterator[int]:
    """A loopback port something listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen(1)
        yield sock.getsockname()[1]


@pytest.fixture()
def silent_port() -> Iterator[int]:
    """A loopback port held (bound) but not listening: every connection is refused."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        yield sock.getsockname()[1]


def ended(service: Service, timeout_s: float = 60.0) -> tuple[int, list[str]]:
    code = service.proc.wait(timeout=timeout_s)
    service.stop()
    assert not any("Traceback" in line for line in service.lines), service.lines
    return code, service.lines


@pytest.mark.parametrize("command", ["worker", "router"])
def test_listening_on_a_busy_port_is_one_line(command: str, busy_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{busy_port}"
    code, lines = ended(Service([command, "--listen", endpoint, *(["--metrics-interval", "0"]
                                                                 if command == "worker" else [])]))
    assert code == 1
    assert lines == [f"egcvmap {command}: --listen {endpoint}: address already in use (another router or "
                     "worker listens there? port 0 picks a free one)"]


def test_zenoh_messages_reach_standard_error_at_the_rust_log_level(busy_port: int) -> None:
    """zenoh's errors are printed (its warnings too under ``RUST_LOG=warn``), as plain text."""
    endpoint = f"tcp/127.0.0.1:{busy_port}"
    env = {k: v for k, v in os.environ.items() if k not in ("RUST_LOG", "NO_COLOR")}
    code, lines = ended(Service(["router", "--listen", endpoint], env=dict(env, RUST_LOG="warn")))
    assert code == 1
    zenoh_lines = [line for line in lines if " WARN " in line]
    assert zenoh_lines and all("Unable to open listener" in line for line in zenoh_lines), lines
    assert not any("\x1b[" in line for line in lines)  # no terminal colours in a pipe
    assert lines[-1].startswith(f"egcvmap router: --listen {endpoint}: address already in use")


@pytest.mark.parametrize("command", ["worker", "fleet"])
def test_connecting_where_nothing_listens_is_one_line(command: str, silent_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{silent_port}"
    extra = ["--metrics-interval", "0"] if command == "worker" else ["--seed", "1", "--trips", "2"]
    code, lines = ended(Service([command, "--connect", endpoint, *extra]))
    assert code == 1
    assert lines[-1] == (f"egcvmap {command}: --connect {endpoint}: no zenoh router answers there (is one "
                         "running and listening on it?)"), lines
    assert all(line.startswith("egcvmap fleet: district") for line in lines[:-1]), lines


def test_a_state_dir_held_by_a_live_worker_is_locked_not_damaged(tmp_path: Path) -> None:
    first = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--state-dir", str(tmp_path),
                     "--metrics-interval", "0"])
    try:
        first.wait_line("serving", 60.0)
        code, lines = ended(Service(["worker", "--listen", "tcp/127.0.0.1:0", "--state-dir", str(tmp_path),
                                     "--metrics-interval", "0"]))
    finally:
        assert first.stop() == 0
    assert code == 3 and len(lines) == 1, lines
    assert f"--state-dir {tmp_path}:" in lines[0] and "locked, not damaged" in lines[0]
    assert "--standby" in lines[0] and "damaged state" not in lines[0].split("(")[0]


@contextlib.contextmanager
def ctrl_c_deliverable() -> Iterator[None]:
    """Children started inside take SIGINT as a terminal's Ctrl-C would reach them, even when
    this process ignores it (started in the background, where shells set SIGINT ignored and
    an ignored signal stays ignored across exec)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def interrupted(service: Service) -> list[str]:
    service.proc.send_signal(signal.SIGINT)
    code, lines = ended(service)
    assert code == 130, lines
    return lines


def test_ctrl_c_of_simulate(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    with ctrl_c_deliverable():
        simulate = Service(["simulate", "--out", str(out), "--scenes", "100000"])
    try:
        # interrupted once it writes scenes (far from done: 100,000 of them)
        assert wait_for(lambda: simulate.proc.poll() is not None or any((out / "vec").glob("*")), 300.0)
        assert simulate.proc.poll() is None, simulate.lines
        assert interrupted(simulate)[-1] == "egcvmap simulate: interrupted"
    finally:
        simulate.stop()


def test_ctrl_c_of_replay_check() -> None:
    with ctrl_c_deliverable():
        replay = Service(["replay", str(GOLDEN / "corridor_learned.mcap"), "--check", "--no-progress"])
    try:
        # the learned fuser takes seconds to load and replay: interrupt it once it runs
        assert wait_for(lambda: replay.proc.poll() is not None or _has_loaded_torch(replay.proc.pid), 60.0)
        assert replay.proc.poll() is None, replay.lines
        assert interrupted(replay)[-1] == "egcvmap replay: interrupted"
    finally:
        replay.stop()


def _has_loaded_torch(pid: int) -> bool:
    try:
        return "libtorch" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def test_ctrl_c_of_demo(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    with ctrl_c_deliverable():
        demo = Service(["demo", "--out", str(out), "--fuser", "classical", "--trips", "200", "--rate", "2"])
    try:
        demo.wait_line(r"demo: trips \d+/200", 300.0)
        lines = interrupted(demo)
    finally:
        demo.stop()
    assert lines[-1] == "egcvmap demo: interrupted", lines
    assert all(line.startswith("demo: ") for line in lines[:-1]), lines
