"""The golden recordings (real worker, real zenoh) replay exactly, and identically anywhere.

Re-record them with ``python -m replay.make_golden`` after a deliberate change to fusion,
windowing or diffing (``replay/README.md``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from egcvmap_stream.cli import main
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import read_messages, read_metadata
from egcvmap_stream.replay.check import ModelMismatch
from egcvmap_stream.replay.recorder import DETERMINISM, SOFTWARE, RecordedRun
from egcvmap_stream.replay.runner import check_recording

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = sorted((ROOT / "replay" / "golden").glob("*.mcap"))
RERECORD = "re-record the golden files with `python -m replay.make_golden` (replay/README.md)"
#: A deliberate change: fused elements keep their ids only within 0.3 m (1.5 m recorded).
STRICT = {"identity.match_distance_m": 0.3}


def test_golden_recordings_are_there_and_small() -> None:
    assert len(GOLDEN) >= 2
    assert sum(p.stat().st_size for p in GOLDEN) < 5 * 1024 * 1024


@pytest.mark.parametrize("path", GOLDEN, ids=lambda p: p.stem)
def test_golden_recording_replays_identically(path: Path) -> None:
    try:
        checked = check_recording([path])
    except ModelMismatch as exc:
        pytest.fail(f"{exc}\nthe fuser changed: if that was meant, {RERECORD}")
    result = checked.result
    if result.divergence is not None:
        pytest.fail(f"{result.divergence.describe(result.first_ns)}\nif this change was meant, {RERECORD}")
    assert checked.completeness.complete, checked.completeness.problems  # ends with its own counts
    tiles = {m.topic.rsplit("/", 2)[-2] for m in read_messages([path], kinds=[MessageKind.TILE_UPDATE])}
    assert len(tiles) >= 2  # several tiles
    assert result.updates == result.diffs > len(tiles)
    assert result.error_reports >= 3  # a duplicate, a malformed payload, a payload on the wrong tile
    assert result.state_replies >= 2  # the late planner's state queries were answered
    metadata = read_metadata([path])
    assert metadata[SOFTWARE]["egcvmap_stream"] and metadata[DETERMINISM]["ordering"]
    assert checked.run.fuser_name in path.stem.replace("_", "-")


@pytest.mark.parametrize("path", GOLDEN[:1], ids=lambda p: p.stem)
def test_a_deliberate_change_fails_the_golden_check_readably(path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    strict = [arg for name, value in STRICT.items() for arg in ("--override", f"{name}={value}")]
    assert main(["replay", "--check", str(path), "--no-progress", *strict]) == 1
    out = capsys.readouterr().out
    assert "first divergence at t=" in out and "tile " in out and "version " in out
    assert "differs" in out


def _check_in_subprocess(path: Path, threads: int, end_ns: int) -> dict[str, object]:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
               OPENBLAS_NUM_THREADS=str(threads))
    proc = subprocess.run([sys.executable, "-m", "egcvmap_stream.cli", "replay", "--check", str(path),
                           "--json", "--no-progress", "--threads", str(threads), "--end", str(end_ns)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    body = json.loads(proc.stdout.strip().splitlines()[-1])
    body.pop("wall_s")
    return dict(body)


def test_identical_across_processes_and_thread_counts() -> None:
    """Fresh processes with 1 and 2 threads (torch and BLAS) reproduce the same run."""
    learned = [p for p in GOLDEN if RecordedRun.from_metadata(read_metadata([p])).fuser_name == "learned"]
    path = (learned or GOLDEN)[0]
    times = [m.log_time_ns for m in read_messages([path])]
    end_ns = times[len(times) // 3]  # a prefix keeps it quick (two threads on a loaded machine are slow)
    one, two = _check_in_subprocess(path, 1, end_ns), _check_in_subprocess(path, 2, end_ns)
    assert one == two
    assert one["identical"] is True and one["fusions"]


def test_a_cut_recording_replays_up_to_the_cut(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = GOLDEN[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = check_recording([cut]).result
    assert result.identical and result.updates > 0
    repaired = tmp_path / "repaired.mcap"
    assert main(["replay", "--recover", str(cut), "--out", str(repaired)]) == 0
    assert check_recording([repaired]).result.updates == result.updates
    capsys.readouterr()


def test_report_with_ground_truth(capsys: pytest.CaptureFixture[str]) -> None:
    path = GOLDEN[0]
    truth = path.with_suffix(".truth.tsv")
    assert main(["replay", "--report", str(path), "--ground-truth", str(truth)]) == 0
    out = capsys.readouterr().out
    assert "versions, refused:" in out and "mAP" in out
    rows = [line.split() for line in out.splitlines() if line.startswith("  ") and line.split()[0].isdigit()]
    scored = [float(r[11]) for r in rows if len(r) == 12]  # tiles holding ground truth
    assert scored and all(0.0 <= v <= 100.0 for v in scored) and max(scored) > 20.0
