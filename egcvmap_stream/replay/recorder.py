"""A worker's own recording: its wire traffic, its decisions, and the metadata replay needs.

``WorkerRecording`` is the worker loop's ``WireRecorder`` over a ``RecordingWriter``: wire
payloads go to their channels unchanged; decision events (``decision_records``) are JSON
channels with their own JSON Schema. ``run_metadata`` describes the run (configuration,
fuser, model id, weights hash, software, determinism settings) as MCAP metadata records, and
``RecordedRun.from_metadata`` reads it back for replay.
"""

from __future__ import annotations

import json
import platform
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Final

from egcvmap_stream import __version__
from egcvmap_stream.admission.step import served_regions
from egcvmap_stream.decision_records import DECISIONS_FORMAT, EVENT_KINDS
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.limits import wire_model_id
from egcvmap_stream.ratelimit import RateLimitConfig
from egcvmap_stream.recording import RecordingWriter, SchemaRecord
from egcvmap_stream.updater.tile_updater import LEGACY_DIFF_FIELDS, UpdaterConfig

WORKER: Final = "egcvmap.worker"
UPDATER: Final = "egcvmap.updater"
FUSER: Final = "egcvmap.fuser"
RATE_LIMIT: Final = "egcvmap.rate_limit"
SOFTWARE: Final = "egcvmap.software"
DETERMINISM: Final = "egcvmap.determinism"
RESUMED: Final = "egcvmap.resumed"

_EVENT_SCHEMA: Final = SchemaRecord(
    name="egcvmap.worker_decision/1",
    encoding="jsonschema",
    data=json.dumps({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "egcvmap.worker_decision/1",
        "description": "A tile worker's poll, fusion completion or answered state query "
                       "(egcvmap_stream.decision_records).",
        "type": "object",
        "required": ["event", "now_ns"],
        "properties": {"event": {"enum": ["poll", "fused", "failed", "state_query"]},
                       "now_ns": {"type": "integer", "minimum": 0}},
    }, indent=2, sort_keys=True).encode(),
)


class WorkerRecording:
    """``WireRecorder`` writing wire kinds as msgpack channels and decision events as JSON."""

    def __init__(self, writer: RecordingWriter) -> None:
        self.writer = writer

    def record(self, key: str, kind: str, payload: bytes, log_time_ns: int,
               publish_time_ns: int | None = None) -> None:
        if kind in EVENT_KINDS:
            self.writer.write_json(key, _EVENT_SCHEMA, payload, log_time_ns,
                                   log_time_ns if publish_time_ns is None else publish_time_ns, kind=kind)
        else:
            self.writer.record(key, kind, payload, log_time_ns, publish_time_ns)

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> WorkerRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _flat(section: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    return {f"{part}.{name}": json.dumps(value) for part, values in section.items()
            for name, value in values.items()}


def fuser_weights_hash(fuser: Fuser) -> str:
    """SHA-256 of a learned fuser's weights; ``none`` for fusers without weights."""
    model = getattr(fuser, "model", None)
    if model is None:
        return "none"
    from egcvmap_stream.model.checkpoint import weights_hash

    return str(weights_hash(model))


def run_metadata(worker: Mapping[str, str], updater_config: UpdaterConfig, fuser_name: str,
                 fuser_options: Mapping[str, Any], fuser: Fuser,
                 rate_limit: RateLimitConfig | None) -> dict[str, dict[str, str]]:
    """Every metadata record a worker's recording starts with; ``worker``: its configuration's
    record (``WorkerConfig.to_metadata()``: ``worker_id``, ``regions`` as JSON, and settings)."""
    torch_threads = "not loaded"
    torch_version = "not loaded"
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        torch_threads, torch_version = str(torch.get_num_threads()), str(torch.__version__)
    import numpy

    return {
        WORKER: {**worker, "decisions_format": DECISIONS_FORMAT},
        UPDATER: _flat(updater_config.to_dict()),
        FUSER: {"name": fuser_name, "options": json.dumps(dict(fuser_options), sort_keys=True),
                "model_id": wire_model_id(fuser.model_id), "fuser_model_id": fuser.model_id,
                "weights_sha256": fuser_weights_hash(fuser)},
        RATE_LIMIT: ({"enabled": "false"} if rate_limit is None else
                     {"enabled": "true", **{k: str(v) for k, v in asdict(rate_limit).items()}}),
        SOFTWARE: {"egcvmap_stream": __version__, "python": platform.python_version(),
                   "numpy": numpy.__version__, "torch": torch_version, "platform": platform.platform()},
        DETERMINISM: {"clock": "system (wall clock, int ns)", "torch_num_threads": torch_threads,
                      "quantisation": "fused points to 1 mm, scores to 1e-4 before hysteresis",
                      "input_time": "log_time of a trip payload = when the loop handed it to the updater",
                      "ordering": "log_time, then file order, then write order"},
    }


def _tuples(value: Any) -> Any:
    """JSON arrays back to the tuples configuration values are."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


@dataclass(frozen=True, slots=True)
class RecordedRun:
    """What a worker recording says about its run: enough to build the same core again.

    ``regions``: the shards the worker served (empty: every region)."""

    regions: tuple[str, ...]
    updater: UpdaterConfig
    fuser_name: str
    fuser_options: dict[str, Any]
    model_id: str
    fuser_model_id: str
    weights_sha256: str
    rate_limit: RateLimitConfig | None
    software_version: str
    resumed_tiles: tuple[str, ...]

    @classmethod
    def combined(cls, runs: Sequence[RecordedRun]) -> RecordedRun:
        """One run from the recordings of several workers (or parts of one): they must share
        the configuration, fuser and rate limit; their regions are joined (tiles replay
        independently, so workers on disjoint regions replay as one serving them all)."""
        first = runs[0]
        for other in runs[1:]:
            for name in ("updater", "fuser_name", "fuser_options", "model_id", "rate_limit"):
                if getattr(other, name) != getattr(first, name):
                    raise InvalidMessage(f"metadata.{name}", "the recordings come from workers with "
                                         "different configurations; check them one by one")
        regions: tuple[str, ...] = ()
        if all(run.regions for run in runs):  # no regions: that worker served every one
            regions = served_regions(tuple(sorted({r for run in runs for r in run.regions})))
        resumed = tuple(sorted({t for run in runs for t in run.resumed_tiles}))
        return replace(first, regions=regions, resumed_tiles=resumed)

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, Mapping[str, str]],
                      overrides: Mapping[str, Any] | None = None) -> RecordedRun:
        """Parse the records ``run_metadata`` wrote; ``overrides``: ``{"identity.match_distance_m": 2.0}``
        (a field of an earlier recording's ``diff`` part sets every field it became)."""
        missing = [name for name in (WORKER, UPDATER, FUSER) if name not in metadata]
        if missing:
            raise InvalidMessage(f"metadata.{missing[0]}", "missing: not a recording made by "
                                 "egcvmap worker --record")
        worker = metadata[WORKER]
        if worker.get("decisions_format") != DECISIONS_FORMAT:
            raise InvalidMessage("metadata.egcvmap.worker.decisions_format",
                                 f"{worker.get('decisions_format')!r}; this replay reads "
                                 f"{DECISIONS_FORMAT!r}")
        try:
            regions = served_regions(tuple(json.loads(worker["regions"])))
            recorded: dict[str, dict[str, Any]] = {}
            for flat, text in metadata[UPDATER].items():
                part, _, name = flat.partition(".")
                recorded.setdefault(part, {})[name] = _tuples(json.loads(text))
            # in today's parts (a recording made before they were split has one "diff" part)
            nested = UpdaterConfig.from_dict(recorded).to_dict()
            for flat, value in (overrides or {}).items():
                section, _, name = flat.partition(".")
                targets = LEGACY_DIFF_FIELDS.get(name, (flat,)) if section == "diff" else (flat,)
                for target in targets:
                    part, _, field_name = target.partition(".")
                    if part not in nested or field_name not in nested[part]:
                        raise InvalidMessage(f"override.{flat}", "no such configuration field")
                    nested[part][field_name] = _tuples(value)
            updater = UpdaterConfig.from_dict(nested)
            fuser = metadata[FUSER]
            limit = metadata.get(RATE_LIMIT, {"enabled": "false"})
            rate_limit = None
            if limit.get("enabled") == "true":
                rate_limit = RateLimitConfig(int(limit["max_trips_per_tile_per_hour_per_vehicle"]),
                                             int(limit["burst"]), int(limit["max_keys"]))
            resumed = tuple(json.loads(metadata.get(RESUMED, {}).get("tiles", "[]")))
            return cls(regions, updater, fuser["name"], dict(json.loads(fuser["options"])),
                       fuser["model_id"], fuser.get("fuser_model_id", fuser["model_id"]),
                       fuser.get("weights_sha256", "none"), rate_limit,
                       metadata.get(SOFTWARE, {}).get("egcvmap_stream", "unknown"), resumed)
        except (KeyError, ValueError, TypeError) as exc:
            if isinstance(exc, InvalidMessage):
                raise
            raise InvalidMessage("metadata", f"unreadable worker configuration: {exc!r}") from None
