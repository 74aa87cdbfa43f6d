"""The updater's configuration: every field of every part validated, the plain form, earlier recordings."""

from __future__ import annotations

import json
import re
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import pytest

from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.recording import read_metadata
from egcvmap_stream.replay.recorder import RecordedRun
from egcvmap_stream.updater import (
    EvidenceConfig,
    ExistenceConfig,
    IdentityConfig,
    PublicationConfig,
    ToleranceConfig,
    TriggerConfig,
    UpdaterConfig,
    WindowConfig,
)
from egcvmap_stream.updater.tile_updater import FIELDS_AFTER_LEGACY_DIFF, LEGACY_DIFF_FIELDS

GOLDEN = sorted((Path(__file__).resolve().parent.parent / "replay" / "golden").glob("*.mcap"))

#: Per field: a value its part refuses (the reason is in the message) and one it accepts,
#: each other field at its default.
CASES: dict[str, tuple[Any, Any]] = {
    "window.max_trips": (0, 1),
    "window.max_age_ns": (0, 1),
    "window.max_future_skew_ns": (-1, 0),
    "window.seen_capacity": (9, 10),  # below max_trips (10)
    "window.margin_m": (-0.1, 0.0),
    "triggers.debounce_ns": (-1, 0),
    "triggers.max_pending_trips": (0, 1),
    "triggers.max_staleness_ns": (-1, 0),
    "triggers.retry_backoff_ns": (-1, 0),
    "identity.match_distance_m": (0.0, 0.01),
    "identity.resample_points": (1, 2),
    "tolerance.measure_distance_m": (0.0, 0.01),
    "tolerance.tolerance_floor_m": (0.0, 0.7),  # up to the cap (0.7)
    "tolerance.tolerance_k": (-0.1, 0.0),
    "tolerance.tolerance_cap_m": (0.1, 0.15),  # not below the floor (0.15)
    "tolerance.refine_ratio": (1.0, 0.0),
    "tolerance.extent_tolerance_m": (-1.0, 0.0),
    "tolerance.ring_extent_tolerance_m": (-1.0, 0.0),
    "evidence.cover_share": (0.0, 1.0),
    "evidence.sight_length_m": (0.0, 0.01),
    "evidence.coverage_cell_m": (0.0, 0.5),
    "evidence.coverage_dilate_m": (-1.0, 0.0),
    "evidence.observe_share": (1.01, 1.0),
    "evidence.observe_distance_m": (0.0, 0.01),
    "evidence.align_radius_m": (0.0, 0.01),
    "evidence.align_min_points": (0, 1),
    "existence.existence_alpha": (0.5, 0.49),
    "existence.existence_beta": (0.0, 0.01),
    "existence.removal_rate": (0.2, 0.19),  # below min_detection_rate (0.2)
    "existence.prior_detection_lane_divider": (1.0, 0.99),
    "existence.prior_detection_stop_line": (0.0, 0.01),
    "existence.prior_detection_crosswalk": (1.5, 0.5),
    "existence.prior_weight": (0.0, 0.1),
    "existence.min_detection_rate": (1.0, 0.95),  # up to max_detection_rate (0.95)
    "existence.max_detection_rate": (0.1, 0.2),  # not below min_detection_rate (0.2)
    "publication.evidence_trips": (0, 3),  # not below shift_trips (3)
    "publication.move_distance_m": (0.0, 1.99),  # below shift_reach_m (2.0)
    "publication.shift_trips": (5, 4),  # up to evidence_trips (4)
    "publication.shift_distance_m": (0.0, 0.01),
    "publication.shift_reach_m": (0.5, 0.51),  # beyond move_distance_m (0.5)
    "publication.shift_share": (0.0, 1.0),
    "publication.shift_agree_m": (0.0, 0.01),
    "publication.explain_distance_m": (0.0, 0.01),
    "publication.explain_share": (-0.3, 0.01),
    "publication.merge_share": (0.0, 1.0),
}


def _every_field() -> list[str]:
    """``part.field`` for every field of every part of ``UpdaterConfig``, found by introspection."""
    defaults = UpdaterConfig()
    return [f"{part.name}.{f.name}" for part in fields(UpdaterConfig)
            for f in fields(type(getattr(defaults, part.name)))]


def _with(path: str, value: Any) -> UpdaterConfig:
    part, _, name = path.partition(".")
    return replace(UpdaterConfig(), **{part: type(getattr(UpdaterConfig(), part))(**{name: value})})


def test_every_field_has_a_case() -> None:
    assert sorted(_every_field()) == sorted(CASES)


@pytest.mark.parametrize("path", _every_field())
def test_each_field_refuses_an_invalid_value_by_name_and_takes_a_valid_one(path: str) -> None:
    invalid, valid = CASES[path]
    message = rf"^{re.escape(path)}: must .*, got {re.escape(repr(invalid))}$"
    with pytest.raises(ValueError, match=message) as exc:
        _with(path, invalid)
    assert isinstance(exc.value, InvalidMessage) and exc.value.reason == "invalid_config"
    assert "\n" not in str(exc.value)
    part, _, name = path.partition(".")
    assert getattr(getattr(_with(path, valid), part), name) == valid
    # the plain form (a recording's metadata) is refused and taken alike
    with pytest.raises(InvalidMessage, match=rf"^{re.escape(path)}: "):
        UpdaterConfig.from_dict({part: {name: invalid}})
    assert UpdaterConfig.from_dict({part: {name: valid}}) == _with(path, valid)


def test_nan_is_refused_by_every_real_field() -> None:
    # NaN fails every range: no field takes it
    for path in _every_field():
        if isinstance(CASES[path][1], float):
            with pytest.raises(InvalidMessage, match=rf"^{re.escape(path)}: "):
                _with(path, float("nan"))


def test_config_round_trips_through_plain_data() -> None:
    config = UpdaterConfig(WindowConfig(max_trips=7), TriggerConfig(debounce_ns=10),
                           tolerance=ToleranceConfig(tolerance_k=2.5))
    data = config.to_dict()
    assert data["window"]["max_trips"] == 7
    assert data["tolerance"]["tolerance_cap_m"] == ToleranceConfig().tolerance_cap_m
    assert sorted(data) == ["evidence", "existence", "identity", "publication", "tolerance", "triggers",
                            "window"]
    assert UpdaterConfig.from_dict(data) == config
    assert UpdaterConfig.from_dict({}) == UpdaterConfig()


@pytest.mark.parametrize("data", [
    {"window": {"max_trips": 0}},
    {"window": {"max_trips": "10"}},
    {"window": {"bogus": 1}},
    {"triggers": []},
    {"extra": {}},
    {"existence": {"removal_rate": 0.5, "min_detection_rate": 0.4}},
    {"tolerance": {"tolerance_floor_m": True}},
    {"diff": {"removal_rate": 0.5, "min_detection_rate": 0.4}},
    {"diff": {"bogus": 1.0}},
    {"diff": []},
    [],
])
def test_bad_config_is_an_invalid_message(data: object) -> None:
    with pytest.raises(InvalidMessage):
        UpdaterConfig.from_dict(data)


def test_every_field_of_the_earlier_diff_part_lands_on_todays_fields() -> None:
    rules = {"identity", "tolerance", "evidence", "existence", "publication"}
    targets = [t for names in LEGACY_DIFF_FIELDS.values() for t in names]
    assert sorted(targets) == sorted(p for p in _every_field()
                                     if p.partition(".")[0] in rules and p not in FIELDS_AFTER_LEGACY_DIFF)


def test_a_field_that_meant_several_things_sets_each_of_them() -> None:
    config = UpdaterConfig.from_dict({"diff": {"observe_share": 0.4, "match_distance_m": 2.0,
                                               "observe_distance_m": 0.9, "removal_rate": 0.05}})
    assert config == UpdaterConfig(
        identity=IdentityConfig(match_distance_m=2.0),
        tolerance=ToleranceConfig(measure_distance_m=2.0),
        evidence=EvidenceConfig(observe_share=0.4, observe_distance_m=0.9),
        existence=ExistenceConfig(removal_rate=0.05),
        publication=PublicationConfig(explain_share=0.4, shift_share=0.4, shift_agree_m=0.9),
    )


def _as_earlier_recording(metadata: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """``metadata`` with its updater part written as recordings made before the parts were split:
    one ``diff`` part holding today's defaults (each field under its earlier name)."""
    defaults = UpdaterConfig()
    updater = {k: v for k, v in metadata["egcvmap.updater"].items()
               if k.split(".")[0] in ("window", "triggers")}
    for name, targets in LEGACY_DIFF_FIELDS.items():
        part, _, field_name = targets[0].partition(".")
        updater[f"diff.{name}"] = json.dumps(getattr(getattr(defaults, part), field_name))
    return {**metadata, "egcvmap.updater": updater}


@pytest.mark.parametrize("path", GOLDEN, ids=lambda p: p.stem)
def test_an_earlier_recording_reads_as_todays_defaults(path: Path) -> None:
    """A recording made with one ``diff`` part holding today's defaults reads as them."""
    metadata = _as_earlier_recording(read_metadata([path]))
    run = RecordedRun.from_metadata(metadata)
    assert replace(run.updater, window=WindowConfig(), triggers=TriggerConfig()) == UpdaterConfig()
    legacy = RecordedRun.from_metadata(metadata, {"diff.observe_share": 0.4}).updater
    assert (legacy.evidence.observe_share, legacy.publication.explain_share,
            legacy.publication.shift_share) == (0.4, 0.4, 0.4)
    today = RecordedRun.from_metadata(metadata, {"evidence.observe_share": 0.4}).updater
    assert (today.evidence.observe_share, today.publication.explain_share) == (0.4, 0.3)
    with pytest.raises(InvalidMessage, match=r"override\.diff\.bogus"):
        RecordedRun.from_metadata(metadata, {"diff.bogus": 1.0})
    with pytest.raises(InvalidMessage, match=r"override\.evidence\.bogus"):
        RecordedRun.from_metadata(metadata, {"evidence.bogus": 1.0})
