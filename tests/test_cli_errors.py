"""Bad options and inputs end a command with one line naming the option, never a traceback
(in-process: ``cli.main``; nothing here opens a network session)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from baseline_scenes import road_scene

from egcvmap_stream.cli import build_parser, main
from egcvmap_stream.commands.options import byte_size, endpoint, tile_grid
from egcvmap_stream.datasets import write_scene


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """The argparse error line of ``argv`` (exit 2)."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def test_endpoints_are_checked_before_a_command_starts() -> None:
    for good in ("tcp/127.0.0.1:7447", "tcp/[::1]:0", "tcp/localhost:7447", "tls/host.example:7447",
                 "udp/10.0.0.1:7447#iface=eth0", "unixsock-stream//tmp/zenoh.sock"):
        assert endpoint(good) == good
    for bad in ("foo", "notanendpoint", "tcp/", "tcp/127.0.0.1", "tcp/127.0.0.1:65536", "bogus/x:1",
                "tcp/127.0.0.1:port"):
        with pytest.raises(argparse.ArgumentTypeError):
            endpoint(bad)


@pytest.mark.parametrize(("argv", "option"), [
    (["worker", "--listen", "foo"], "--listen"),
    (["worker", "--connect", "notanendpoint"], "--connect"),
    (["router", "--listen", "foo"], "--listen"),
    (["router", "--connect", "tcp/127.0.0.1"], "--connect"),
    (["fleet", "--seed", "1", "--connect", "notanendpoint"], "--connect"),
    (["view", "--connect", "notanendpoint"], "--connect"),
    (["record", "--out", "x.mcap", "--connect", "foo"], "--connect"),
    (["replay", "x.mcap", "--publish", "--connect", "foo"], "--connect"),
])
def test_a_malformed_endpoint_names_its_option(argv: list[str], option: str, capsys) -> None:
    line = refused(argv, capsys)
    assert f"argument {option}:" in line and "endpoint" in line, line


@pytest.mark.parametrize("value", ["1.5", "-0.1", "nan", "high"])
def test_view_refuses_a_min_score_outside_0_to_1(value: str, capsys) -> None:
    line = refused(["view", "--min-score", value], capsys)
    assert "argument --min-score:" in line, line
    assert build_parser().parse_args(["view", "--min-score", "0.4"]).min_score == 0.4


def test_tile_grids_take_n_or_w_by_h() -> None:
    assert tile_grid("3") == (3, 3)
    assert tile_grid("4x2") == (4, 2)
    assert tile_grid("4X2") == (4, 2)
    for bad in ("0", "3x", "x3", "0x2", "2x2x2", "axb", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            tile_grid(bad)
    parser = build_parser()
    for command in (["demo"], ["fleet", "--connect", "tcp/127.0.0.1:7447", "--seed", "1"]):
        assert parser.parse_args([*command, "--tiles", "4x2"]).tiles == (4, 2)
        assert parser.parse_args([*command, "--tiles", "3"]).tiles == (3, 3)


@pytest.mark.parametrize(("option", "value"), [
    ("--tiles", "0"), ("--trips", "0"), ("--vehicles", "0"), ("--workers", "0"), ("--rate", "-1"),
    ("--rate", "0"),
])
def test_demo_refuses_empty_districts_and_leaves_nothing_behind(option: str, value: str, tmp_path: Path,
                                                              capsys) -> None:
    out = tmp_path / "demo-out"
    line = refused(["demo", "--out", str(out), option, value], capsys)
    assert f"argument {option}:" in line, line
    assert not out.exists()


def test_fleet_refuses_empty_districts(capsys) -> None:
    base = ["fleet", "--connect", "tcp/127.0.0.1:7447", "--seed", "1"]
    for option, value in (("--tiles", "0x3"), ("--trips", "0"), ("--vehicles", "0"), ("--rate", "-1")):
        assert f"argument {option}:" in refused([*base, option, value], capsys)


def write_labelled(root: Path, n: int = 2) -> None:
    for seed in range(n):
        gt, trips = road_scene(seed, n_trips=3)
        write_scene(root, f"scene-{seed}", [t.elements for t in trips], gt)


def test_eval_of_a_directory_without_predictions_is_an_error(tmp_path: Path, capsys) -> None:
    data, empty = tmp_path / "data", tmp_path / "empty"
    write_labelled(data)
    empty.mkdir()
    assert main(["eval", str(data), str(empty)]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "no prediction file for any of the 2 scenes" in lines[0], lines


def test_eval_says_how_many_scenes_have_no_prediction(tmp_path: Path, capsys) -> None:
    data, pred = tmp_path / "data", tmp_path / "pred"
    write_labelled(data)
    assert main(["fuse-dataset", str(data), "--out", str(pred), "--fuser", "single-trip"]) == 0
    (pred / "scene-1.txt").unlink()
    capsys.readouterr()
    assert main(["eval", str(data), str(pred)]) == 0
    captured = capsys.readouterr()
    assert "1 of 2 scenes have no prediction file" in captured.err and "mAP" in captured.out


def test_file_level_dataset_errors_carry_no_line_number(tmp_path: Path, capsys) -> None:
    data, pred = tmp_path / "data", tmp_path / "pred"
    write_labelled(data, n=1)
    (data / "label" / "scene-0.txt").unlink()
    pred.mkdir()
    assert main(["eval", str(data), str(pred)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"egcvmap eval: {data / 'label' / 'scene-0.txt'}: scene scene-0 has no ground truth"
    assert main(["plot-scene", str(tmp_path / "nowhere"), "scene-0", "--out", str(tmp_path / "x.png")]) != 0
    err = capsys.readouterr().err
    assert ":0:" not in err and "nowhere" in err


@pytest.mark.parametrize("checkpoint", ["missing.pt", "not-a-checkpoint.pt"])
def test_fuse_dataset_names_a_bad_checkpoint(checkpoint: str, tmp_path: Path, capsys) -> None:
    data = tmp_path / "data"
    write_labelled(data, n=1)
    (tmp_path / "not-a-checkpoint.pt").write_text("root:x:0:0:root:/root:/bin/bash\n")
    path = tmp_path / checkpoint
    argv = ["fuse-dataset", str(data), "--out", str(tmp_path / "pred"), "--fuser", "learned",
            "--checkpoint", str(path)]
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"egcvmap fuse-dataset: --checkpoint {path}: "), lines
    assert ("not a checkpoint file" if checkpoint.startswith("not") else "No such file") in lines[0]


def test_replay_of_a_file_that_is_not_mcap_says_so(tmp_path: Path, capsys) -> None:
    text = tmp_path / "passwd"
    text.write_text("root:x:0:0:root:/root:/bin/bash\n")
    for mode in ("--check", "--report"):
        assert main(["replay", str(text), mode]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"egcvmap replay: {text}: not an MCAP file"), lines


def test_worker_names_the_region_option(capsys) -> None:
    assert main(["worker", "--listen", "tcp/127.0.0.1:0", "--region", "999"]) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("egcvmap worker: --region: ") and "regions[]" not in line, line
    assert main(["worker", "--listen", "tcp/127.0.0.1:0", "--region", "0123012301230", "--region",
                 "012301230123"]) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("egcvmap worker: --region: ") and "inside" in line, line


#: The worker's bound options and the ``WorkerConfig`` field each sets.
BOUND_OPTIONS = {
    "--queue-capacity": "queue_capacity", "--queue-max-bytes": "queue_max_bytes",
    "--ingest-queue-capacity": "ingest_queue_capacity", "--ingest-queue-max-bytes": "ingest_queue_max_bytes",
    "--max-tiles": "max_tiles", "--max-stored-batch-bytes": "max_stored_batch_bytes",
    "--max-held-bytes": "max_held_bytes", "--max-refusal-reports": "max_refusal_reports",
    "--max-history-bytes": "max_history_bytes",
}


@pytest.mark.parametrize("option", sorted(BOUND_OPTIONS))
@pytest.mark.parametrize(("value", "reason"), [("0", "at least 1"), ("-5", "at least 1"),
                                               ("lots", "expected"), ("1.5", "expected"), ("", "expected")])
def test_a_bad_worker_bound_names_its_option(option: str, value: str, reason: str, capsys) -> None:
    line = refused(["worker", "--listen", "tcp/127.0.0.1:0", option, value], capsys)
    assert f"argument {option}:" in line and reason in line, line


def test_worker_bounds_default_to_the_configuration_and_take_byte_units() -> None:
    from egcvmap_stream.worker.config import WorkerConfig

    worker = subcommands()["worker"]
    defaults = vars(worker.parse_args([]))
    fields = WorkerConfig.__dataclass_fields__
    for option, field in BOUND_OPTIONS.items():
        assert defaults[option[2:].replace("-", "_")] == fields[field].default, option
    given = vars(worker.parse_args(["--queue-max-bytes", "3MiB", "--max-held-bytes", "2G",
                                    "--max-stored-batch-bytes", "512k", "--ingest-queue-max-bytes", "4096"]))
    assert (given["queue_max_bytes"], given["max_held_bytes"], given["max_stored_batch_bytes"],
            given["ingest_queue_max_bytes"]) == (3 << 20, 2 << 30, 512 << 10, 4096)
    with pytest.raises(argparse.ArgumentTypeError, match="byte count"):
        byte_size("3 parsecs")


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_help_describes_every_command_and_option_and_states_defaults() -> None:
    for name, parser in subcommands().items():
        text = parser.format_help()
        assert parser.description, name
        assert "``" not in text, name
        for action in parser._actions:
            if not action.option_strings or action.dest == "help":
                continue
            assert action.help, (name, action.option_strings)
            default = action.default
            if default is None or default is False or default == [] or action.required:
                continue
            if "(default" in action.help or "default:" in action.help:
                continue  # the help names its default in words
            shown = "x".join(map(str, default)) if isinstance(default, tuple) else str(default)
            assert f"(default: {shown})" in " ".join(text.split()), (name, action.option_strings, shown)


def test_help_states_the_fusers_each_command_defaults_to() -> None:
    commands = subcommands()
    assert "(default: classical)" in " ".join(commands["worker"].format_help().split())
    assert "(default: learned)" in " ".join(commands["demo"].format_help().split())
