"""The zenoh session flags are the same on every command that opens a session."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from egcvmap_stream.cli import build_parser
from egcvmap_stream.commands.session_flags import open_flagged_session
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)

#: Each command with the other arguments it requires.
COMMANDS: dict[str, list[str]] = {
    "worker": [],
    "router": [],
    "fleet": ["--seed", "1"],
    "record": ["--out", "out.mcap"],
    "view": [],
}


def parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_session_command_takes_connect_or_a_zenoh_config(command: str) -> None:
    others = COMMANDS[command]
    assert parse(command, *others, "--zenoh-config", "site.json5").zenoh_config == "site.json5"
    by_endpoint = parse(command, *others, "--connect", "tcp/10.0.0.1:7447", "--connect", "tcp/10.0.0.2:7447")
    assert by_endpoint.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert by_endpoint.zenoh_config is None


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_a_zenoh_config_excludes_connect(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse(command, *COMMANDS[command], "--connect", "tcp/10.0.0.1:7447", "--zenoh-config", "site.json5")
    assert exit_info.value.code == 2
    assert "not allowed with argument --connect" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["fleet", "record"])
def test_clients_without_a_router_need_one_of_the_two(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse(command, *COMMANDS[command])
    assert exit_info.value.code == 2
    assert "one of the arguments --connect --zenoh-config is required" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["worker", "view"])
def test_the_others_default_to_their_own_endpoints(command: str) -> None:
    args = parse(command)
    assert (args.connect, args.zenoh_config) == ([], None)


def test_the_routers_older_config_flag_still_names_the_file() -> None:
    assert parse("router", "--config", "router-a.json5").zenoh_config == "router-a.json5"


@pytest.fixture()
def router() -> Iterator[zenoh.Session]:
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as session:
        yield session


def client_config_file(path: Path, endpoint: str) -> Path:
    path.write_text(json.dumps({
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }))
    return path


@pytest.mark.integration
def test_the_session_comes_from_the_file_when_one_is_named(router: zenoh.Session, tmp_path: Path) -> None:
    config = client_config_file(tmp_path / "client.json5", loopback_endpoint(listen_port(router)))

    def never() -> SessionConfig:
        raise AssertionError("the flags' session configuration was built although a file was named")

    with open_flagged_session(argparse.Namespace(zenoh_config=str(config)), never) as session:
        assert str(router.zid()) in {str(zid) for zid in session.info.routers_zid()}


@pytest.mark.integration
def test_the_session_comes_from_the_flags_without_a_file(router: zenoh.Session) -> None:
    endpoint = loopback_endpoint(listen_port(router))
    with open_flagged_session(argparse.Namespace(zenoh_config=None),
                              lambda: SessionConfig.client([endpoint])) as session:
        assert str(router.zid()) in {str(zid) for zid in session.info.routers_zid()}


@pytest.mark.integration
@pytest.mark.parametrize(("command", "others", "code"), [
    ("record", ["--out", "out.mcap"], 1),
    ("view", ["--port", "0"], 2),
])
def test_a_command_reports_an_unreadable_zenoh_config(
    tmp_path: Path, command: str, others: list[str], code: int
) -> None:
    missing = tmp_path / "absent.json5"
    result = subprocess.run(
        [sys.executable, "-m", "egcvmap_stream.cli", command, *others, "--zenoh-config", str(missing)],
        cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False,
    )
    assert result.returncode == code, result.stderr
    assert f"cannot read zenoh configuration {missing}" in result.stderr
    assert "Traceback" not in result.stderr
