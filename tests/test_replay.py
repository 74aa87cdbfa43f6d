"""Offline replay: a worker loop's recording replays exactly; a changed core diverges readably."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from road_trips import EPOCH_NS, SECOND_NS, RoadTruth, road_batch

from egcvmap_stream import codec
from egcvmap_stream.cli import main
from egcvmap_stream.decision_records import FUSION_KIND, CompletionEvent, PollEvent, decode_event
from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.single_trip import SingleTripFuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.limits import wire_model_id
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import read_messages, read_metadata
from egcvmap_stream.replay.check import ModelMismatch, Replayer
from egcvmap_stream.replay.recorder import FUSER, UPDATER, WORKER, RecordedRun
from egcvmap_stream.replay.runner import check_recording
from egcvmap_stream.tiles import tile_of
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.virtual import record_virtual_run

TILE = tile_of(11.575, 48.137)
MOVED = RoadTruth(dividers_y_m=(-3.5, 1.0, 3.5), crosswalks_x_m=(-12.0,))
CONFIG = UpdaterConfig(window=WindowConfig(max_trips=6, max_future_skew_ns=10**18),
                       triggers=TriggerConfig(debounce_ns=300_000_000, max_pending_trips=3,
                                              max_staleness_ns=2 * SECOND_NS))
#: A deliberate change: fused elements keep their ids only within 0.3 m (1.5 m recorded).
STRICT = {"identity.match_distance_m": 0.3}


def _inputs(n: int = 14, gap_ns: int = 200_000_000) -> list[tuple[int, str, bytes]]:
    """Trips on one tile (the road changes halfway), one duplicate, one malformed payload."""
    out = []
    t = EPOCH_NS + 100 * SECOND_NS
    for i in range(n):
        truth = RoadTruth() if i < n // 2 else MOVED
        batch = road_batch(TILE, truth, i, seed=3)
        out.append((t, trips_key(TILE), codec.encode_trip_batch(batch)))
        if i == 4:
            out.append((t + 1, trips_key(TILE), codec.encode_trip_batch(batch)))  # duplicate
            out.append((t + 2, trips_key(TILE), b"\x92\x01\x02"))  # malformed
        t += gap_ns * (1 if i % 4 else 6)  # bursts and quiet gaps
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "virtual.mcap"
    published = record_virtual_run(path, _inputs(), updater_config=CONFIG, fuser=ClassicalFuser(),
                                   fuser_name="classical")
    assert published >= 3
    return path


def test_recording_holds_inputs_decisions_outputs_and_metadata(recording: Path) -> None:
    kinds = [m.kind for m in read_messages([recording])]
    assert kinds.count(MessageKind.TRIP_BATCH) == 16
    assert kinds.count(MessageKind.ERROR_REPORT) == 2
    events = [decode_event(m.payload) for m in read_messages([recording], kinds=[FUSION_KIND])]
    polls = [e for e in events if isinstance(e, PollEvent)]
    done = [e for e in events if isinstance(e, CompletionEvent)]
    updates = kinds.count(MessageKind.TILE_UPDATE)
    assert len(polls) == len(done) == updates + sum(e.version is None for e in done)
    assert all(p.request_id == d.request_id for p, d in zip(polls, done, strict=True))
    run = RecordedRun.from_metadata(read_metadata([recording]))
    assert run.updater == CONFIG
    assert run.fuser_name == "classical" and run.model_id == wire_model_id(ClassicalFuser().model_id)
    assert read_metadata([recording])[FUSER]["weights_sha256"] == "none"


def test_replay_reproduces_every_output(recording: Path) -> None:
    result = check_recording([recording]).result
    assert result.identical, result.divergence
    assert result.updates == result.diffs >= 3
    assert result.error_reports == 2
    assert result.inputs == 16


def test_the_replayed_updater_state_is_the_last_recorded_version(recording: Path) -> None:
    run = RecordedRun.from_metadata(read_metadata([recording]))
    replayer = Replayer(run, ClassicalFuser())
    assert replayer.updater_state(TILE) is None  # nothing admitted yet
    updates = [codec.decode_tile_update(m.payload) for m in read_messages([recording])
               if m.kind == MessageKind.TILE_UPDATE and m.topic.endswith("/update")]
    assert replayer.feed_all(read_messages([recording])).identical
    state = replayer.updater_state(TILE)
    assert state is not None and state.latest is not None
    last = updates[-1]
    assert state.latest.version == last.version and state.latest.trip_ids == last.trip_ids
    assert [e.element_id for e in state.latest.elements_m] == [e.element_id for e in last.elements]
    assert len(state.latest.existence) == len(last.elements)
    assert replayer.updater_state(tile_of(2.35, 48.85)) is None  # a tile the recording never held


def test_a_changed_tolerance_diverges_with_a_readable_report(recording: Path) -> None:
    result = check_recording([recording], overrides=STRICT).result
    assert result.divergence is not None
    text = result.divergence.describe(result.first_ns)
    assert f"tile {TILE}" in text and "version" in text
    assert "content_hash: recorded" in text
    assert "ids only in the" in text or "max point displacement" in text


def test_a_changed_trigger_diverges_at_the_poll(recording: Path) -> None:
    result = check_recording([recording], overrides={"triggers.max_pending_trips": 10}).result
    assert result.divergence is not None
    assert "none due" in result.divergence.what or "request differs" in result.divergence.what


def test_unknown_override_and_other_model_are_refused(recording: Path) -> None:
    with pytest.raises(InvalidMessage, match="no such configuration field"):
        check_recording([recording], overrides={"diff.no_such_field": 1})
    with pytest.raises(ModelMismatch, match="recorded with"):
        check_recording([recording], make_fuser=lambda run: SingleTripFuser())


def test_cli_check_exit_codes_and_divergence_text(recording: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", "--check", str(recording), "--no-progress"]) == 0
    assert "identical" in capsys.readouterr().out
    strict = [arg for name, value in STRICT.items() for arg in ("--override", f"{name}={value}")]
    assert main(["replay", "--check", str(recording), "--no-progress", *strict]) == 1
    out = capsys.readouterr().out
    assert "first divergence at t=" in out and "content_hash" in out
    unknown = ["--override", "identity.no_such_field=1"]
    assert main(["replay", "--check", str(recording), "--no-progress", *unknown]) == 2


class _FailingOnce:
    """The classical fuser, except that its second call raises (a fusion failure to replay)."""

    def __init__(self) -> None:
        self._inner = ClassicalFuser()
        self.calls = 0

    @property
    def name(self) -> str:
        return self._inner.name

    @property
    def model_id(self) -> str:
        return self._inner.model_id

    def fuse(self, trips: list[LocalTrip], extent: TileExtent) -> list[MapElement]:
        self.calls += 1
        if self.calls == 2:
            raise RuntimeError("fusion failed")
        return self._inner.fuse(trips, extent)


def test_failed_fusions_replay_as_recorded(tmp_path: Path) -> None:
    path = tmp_path / "failing.mcap"
    record_virtual_run(path, _inputs(8), updater_config=CONFIG, fuser=_FailingOnce(), fuser_name="classical")
    events = [decode_event(m.payload) for m in read_messages([path], kinds=[FUSION_KIND])]
    assert any(isinstance(e, CompletionEvent) and e.failed for e in events)
    result = check_recording([path]).result
    assert result.identical, result.divergence


def test_topic_filter_replays_whole_tiles_and_report_runs(recording: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    result = check_recording([recording], topics=[f"**/{TILE}", f"**/{TILE}/*"]).result
    assert result.identical and result.updates >= 3
    assert main(["replay", "--report", str(recording)]) == 0
    out = capsys.readouterr().out
    assert f"tile {TILE}: 16 trip payloads" in out and "invalid_message 1" in out


def test_the_served_regions_come_back_from_the_metadata_and_combine(recording: Path) -> None:
    def run_serving(*regions: str) -> RecordedRun:
        metadata = {name: dict(values) for name, values in read_metadata([recording]).items()}
        metadata[WORKER].update(WorkerConfig("w", regions=regions).to_metadata())
        return RecordedRun.from_metadata(metadata)

    west, east = TILE[:13], TILE[:12] + str((int(TILE[12]) + 1) % 4)
    assert run_serving(west).regions == (west,)
    assert RecordedRun.combined([run_serving(west), run_serving(east)]).regions == tuple(sorted((west, east)))
    assert RecordedRun.combined([run_serving(west), run_serving()]).regions == ()  # one served every region
    with pytest.raises(InvalidMessage, match="lies inside"):  # nested shards: no one worker served them
        RecordedRun.combined([run_serving(west), run_serving(TILE[:14])])


def test_metadata_without_worker_records_is_refused(tmp_path: Path, recording: Path) -> None:
    metadata = dict(read_metadata([recording]))
    del metadata[UPDATER]
    with pytest.raises(InvalidMessage, match="egcvmap worker --record"):
        RecordedRun.from_metadata(metadata)


@pytest.mark.slow
def test_learned_replay_is_identical_across_thread_counts_and_processes(tmp_path: Path) -> None:
    """Recorded with torch on 2 threads; replayed in fresh processes on 1 and on 2 threads."""
    import json
    import subprocess
    import sys

    from egcvmap_stream.errors import ModelError
    from egcvmap_stream.fusers import make_fuser

    try:
        fuser = make_fuser("learned", num_threads=2)
    except ModelError as exc:
        pytest.skip(f"no trained checkpoint: {exc}")
    path = tmp_path / "learned.mcap"
    record_virtual_run(path, _inputs(8), updater_config=CONFIG, fuser=fuser, fuser_name="learned")
    bodies = []
    for threads in (1, 2):
        command = [sys.executable, "-m", "egcvmap_stream.cli", "replay", "--check", str(path), "--json",
                   "--no-progress", "--threads", str(threads)]
        proc = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        body = json.loads(proc.stdout.strip().splitlines()[-1])
        body.pop("wall_s")
        bodies.append(body)
    assert bodies[0] == bodies[1] and bodies[0]["identical"] is True and bodies[0]["fusions"] > 0


def test_a_learned_recording_naming_no_checkpoint_replays_with_the_shipped_weights_it_ran(
        tmp_path: Path) -> None:
    """As a worker recorded when the standard-trained checkpoint was the default: its options
    name no checkpoint, only its recorded weights say which shipped one ran."""
    from egcvmap_stream.fusers import load_learned_fuser
    from egcvmap_stream.weights import PACKAGE_PREFIX, SIMULATOR_NOISE_CHECKPOINT, read_checkpoint

    fuser = load_learned_fuser(PACKAGE_PREFIX + SIMULATOR_NOISE_CHECKPOINT)
    path = tmp_path / "earlier-default.mcap"
    record_virtual_run(path, _inputs(6), updater_config=CONFIG, fuser=fuser, fuser_name="learned")
    run = RecordedRun.from_metadata(read_metadata([path]))
    default_weights = read_checkpoint(None)[0]["card"]["weights_hash"]
    assert run.fuser_options == {} and run.weights_sha256 not in ("none", default_weights)
    checked = check_recording([path])
    assert checked.result.identical and checked.result.fusions > 0 and checked.run.model_id == run.model_id


def test_recordings_of_two_workers_replay_together(tmp_path: Path, recording: Path) -> None:
    other_tile = tile_of(11.62, 48.15)
    batches = [road_batch(other_tile, RoadTruth(), i, seed=4) for i in range(6)]
    inputs = [(EPOCH_NS + (100 + i) * SECOND_NS, trips_key(other_tile), codec.encode_trip_batch(b))
              for i, b in enumerate(batches)]
    second = tmp_path / "second.mcap"
    record_virtual_run(second, inputs, updater_config=CONFIG, fuser=ClassicalFuser(), fuser_name="classical",
                       worker_id="second")
    both = check_recording([recording, second]).result
    alone = check_recording([recording]).result
    assert both.identical and both.updates > alone.updates
    different = tmp_path / "different.mcap"
    record_virtual_run(different, inputs, updater_config=UpdaterConfig(), fuser=ClassicalFuser(),
                       fuser_name="classical")
    with pytest.raises(InvalidMessage, match="different configurations"):
        check_recording([recording, different])


@settings(max_examples=8, deadline=None)
@given(gaps_ms=st.lists(st.integers(0, 1500), min_size=4, max_size=12), seed=st.integers(0, 1000),
       debounce_ms=st.sampled_from([0, 100, 400]), pending=st.integers(1, 4))
def test_any_timing_replays_exactly(tmp_path_factory: pytest.TempPathFactory, gaps_ms: list[int], seed: int,
                                    debounce_ms: int, pending: int) -> None:
    """Bursts, quiet gaps, equal times, duplicates: the recording replays exactly whatever the timing."""
    config = UpdaterConfig(window=WindowConfig(max_trips=4, max_future_skew_ns=10**18),
                           triggers=TriggerConfig(debounce_ns=debounce_ms * 1_000_000,
                                                  max_pending_trips=pending, max_staleness_ns=SECOND_NS))
    t = EPOCH_NS + 100 * SECOND_NS
    inputs = []
    for i, gap in enumerate(gaps_ms):
        t += gap * 1_000_000
        batch = road_batch(TILE, RoadTruth() if i % 5 else MOVED, seed % 3 + i % 4, seed=seed)  # repeats
        inputs.append((t, trips_key(TILE), codec.encode_trip_batch(batch)))
    path = tmp_path_factory.mktemp("timing") / "run.mcap"
    record_virtual_run(path, inputs, updater_config=config, fuser=SingleTripFuser(), fuser_name="single-trip",
                       tick_ns=20_000_000)
    result = check_recording([path]).result
    assert result.identical, result.divergence
    assert result.inputs == len(inputs)


def test_element_differences_tell_moved_from_renamed_elements() -> None:
    from egcvmap_stream.domain import ElementClass
    from egcvmap_stream.replay.compare import element_differences
    from egcvmap_stream.tiles import TileFrame

    frame = TileFrame(TILE)

    def line(y_m: float, element_id: str) -> MapElement:
        xs = [-20.0, 0.0, 20.0]
        return MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(np.array([[x, y_m] for x in xs])),
                          0.9, element_id, 3)

    recorded = [line(0.0, "a"), line(10.0, "b"), line(-5.0, "c")]
    replayed = [line(0.3, "a"), line(-20.0, "b"), line(4.0, "d")]
    lines = element_differences(TILE, recorded, replayed)
    text = "\n".join(lines)
    assert "ids only in the replay (added): d" in text and "ids only in the recording (removed): c" in text
    assert "1 elements with the same id differ; max point displacement 0.300 m" in text
    assert "1 ids name different elements: b (30.0 m apart)" in text
    assert "by geometry: 1 replayed elements" in text
