"""Offline, deterministic replay of a worker recording against the tile updater core.

The rule that makes a replay exact: the worker's decisions are a function of its inputs,
the times it took them, its configuration and its fuser, and the recording holds all of
them. The virtual clock is the recorded ``log_time``; messages are taken in log-time order
(equal times: file order, then write order), and for each:

* a trip payload (``trip_batch``) goes through the worker's own admission step at its log
  time (``admission.step.admit``: key, served region, decoding, tile, the cut to the tile, rate
  limit), then ``TileUpdater.on_batch``; a refusal must match the next recorded error
  report of that key (same reason);
* a ``poll`` event calls ``TileUpdater.poll`` at its time; the request it returns (or
  None) must match the recorded one: request id, trigger, base version, trips;
* a ``fused`` event runs the fuser on that request and calls ``on_fused`` at the event's
  time (so ``created_at_ns`` is the recorded completion time); the version it publishes
  (or None) must match; a ``failed`` event calls ``on_fusion_failed``;
* a recorded update or diff must be byte-identical to the next one the replay produced for
  that tile (when not, the decoded fields say how they differ);
* a recorded state reply must be byte-identical to a version or diff the replay produced.

Polls happen only where recorded: how long the live loop took to notice a deadline, and
how long fusion took, are inputs here, not something replay guesses.
"""

from __future__ import annotations

import logging
from collections import defaultdict, deque
from collections.abc import Iterable
from dataclasses import dataclass

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Refused, admit, into_window
from egcvmap_stream.decision_records import FUSION_KIND, QUERY_KIND, CompletionEvent, PollEvent, decode_event
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.limits import wire_model_id
from egcvmap_stream.protocol import MessageKind, Reason
from egcvmap_stream.recording import RecordedMessage
from egcvmap_stream.replay.compare import Divergence, diff_differences, update_differences
from egcvmap_stream.replay.recorder import RecordedRun
from egcvmap_stream.tiles import is_tile_key
from egcvmap_stream.updater.state import UpdaterState
from egcvmap_stream.updater.tile_updater import FusionRequest, TileUpdater

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CheckResult:
    """Counts of what was replayed and compared; ``divergence`` None when identical."""

    messages: int
    inputs: int
    polls: int
    fusions: int
    updates: int
    diffs: int
    error_reports: int
    state_replies: int
    first_ns: int | None
    last_ns: int | None
    divergence: Divergence | None
    cut_off: int = 0

    @property
    def identical(self) -> bool:
        return self.divergence is None

    @property
    def span_s(self) -> float:
        return 0.0 if self.first_ns is None or self.last_ns is None else (self.last_ns - self.first_ns) / 1e9


class ModelMismatch(InvalidMessage):
    """The fuser available here is not the one the recording was made with."""


class _Stop(Exception):
    def __init__(self, divergence: Divergence) -> None:
        super().__init__(divergence.what)
        self.divergence = divergence


class Replayer:
    """Feeds recorded messages (``feed``) into fresh tile updaters; ``finish`` for the result."""

    def __init__(self, run: RecordedRun, fuser: Fuser) -> None:
        if run.resumed_tiles:
            raise InvalidMessage("metadata.egcvmap.resumed", f"the worker resumed {len(run.resumed_tiles)} "
                                 "tile(s) from stored state the recording does not hold; "
                                 "it cannot be replayed")
        self.model_id = wire_model_id(fuser.model_id)
        if self.model_id != run.model_id:
            raise ModelMismatch("metadata.egcvmap.fuser.model_id",
                                f"recorded with {run.model_id!r}, the fuser here is {self.model_id!r}"
                                f"{_parameter_changes(run.fuser_model_id, fuser.model_id)}; re-record, or "
                                "replay with the software that made the recording")
        self.run = run
        self.fuser = fuser
        self._limiter = run.rate_limit.build() if run.rate_limit is not None else None
        self._rules = AdmissionRules(run.regions, run.updater.window.margin_m)
        self._updaters: dict[str, TileUpdater] = {}
        self._in_flight: dict[str, FusionRequest] = {}
        self._produced: dict[tuple[str, str], deque[tuple[int, bytes]]] = defaultdict(deque)
        self._payloads: dict[str, set[bytes]] = defaultdict(set)
        self._refusals: dict[str, deque[tuple[int, str]]] = defaultdict(deque)
        self._counts: dict[str, int] = defaultdict(int)
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._divergence: Divergence | None = None

    # -- driving ---------------------------------------------------------------------

    def feed_all(self, messages: Iterable[RecordedMessage]) -> CheckResult:
        for message in messages:
            if not self.feed(message):
                break
        return self.finish()

    def feed(self, message: RecordedMessage) -> bool:
        """Replay one message; False once a divergence was found (stop feeding)."""
        if self._divergence is not None:
            return False
        self._counts["messages"] += 1
        t = message.log_time_ns
        self._first_ns = t if self._first_ns is None else self._first_ns
        self._last_ns = t
        try:
            self._dispatch(message)
        except _Stop as stop:
            self._divergence = stop.divergence
            return False
        return True

    def finish(self) -> CheckResult:
        """The result. Outputs of the last matched fusions that the recording lacks, and error
        reports of its last moment, count as cut off (a recording stopped or cut there, or
        ``end_ns``), not as divergences: a changed decision shows at the decision itself."""
        if self._divergence is None and self._last_ns is not None:
            try:
                self._check_refusals_reported(self._last_ns)
            except _Stop as stop:
                self._divergence = stop.divergence
        self._counts["cut_off"] = sum(len(left) for left in self._produced.values())
        c = self._counts
        return CheckResult(c["messages"], c["inputs"], c["polls"], c["fusions"], c["updates"], c["diffs"],
                           c["error_reports"], c["state_replies"], self._first_ns, self._last_ns,
                           self._divergence, c["cut_off"])

    def updater_state(self, tile: str) -> UpdaterState | None:
        """The replayed updater's state of ``tile`` so far: its versions with their existence
        tests and held elements (None before the replay admitted a trip for it)."""
        updater = self._updaters.get(tile)
        return None if updater is None else updater.snapshot()

    def _dispatch(self, message: RecordedMessage) -> None:
        kind, topic = message.kind, message.topic
        if kind == MessageKind.TRIP_BATCH:  # the loop records only its inputs with this kind (any key)
            self._on_input(message)
        elif kind == FUSION_KIND:
            event = decode_event(message.payload)
            if isinstance(event, PollEvent):
                self._on_poll(event, message.log_time_ns)
            elif isinstance(event, CompletionEvent):
                self._on_completion(event, message.log_time_ns)
        elif kind in (MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF):
            if topic.endswith("/state"):
                self._on_state_reply(message)
            else:
                self._on_output(message)
        elif kind == MessageKind.ERROR_REPORT:
            self._on_error_report(message)
        elif kind == QUERY_KIND:
            self._counts["state_queries"] += 1

    # -- inputs ----------------------------------------------------------------------

    def _on_input(self, message: RecordedMessage) -> None:
        self._counts["inputs"] += 1
        t = message.log_time_ns
        try:
            admitted = admit(message.topic, message.payload, t, self._rules, self._limiter)
            outcome = admitted if isinstance(admitted, Refused) else into_window(
                self._updater(admitted.tile), admitted, t, self._limiter)
        except Exception as exc:  # the live loop reports these as internal errors too
            log.debug("internal error replaying %s: %s", message.topic, exc)
            outcome = Refused(Reason.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}")
        if isinstance(outcome, Refused):
            self._refusals[message.topic].append((t, outcome.reason))

    def _updater(self, tile: str) -> TileUpdater:
        updater = self._updaters.get(tile)
        if updater is None:
            updater = self._updaters[tile] = self.run.updater.build(tile)
        return updater

    def _on_error_report(self, message: RecordedMessage) -> None:
        report = codec.decode_error_report(message.payload)
        if report.reason is Reason.OVERLOADED:  # the payload never reached the loop: not an input
            return
        self._counts["error_reports"] += 1
        expected = self._refusals.get(report.key)
        tile = _tile_of_key(report.key)
        if not expected:
            raise _Stop(Divergence(message.log_time_ns, tile, None,
                                   f"recorded error report ({report.reason}) on {report.key}, but the "
                                   "replay accepted that payload", (f"detail: {report.detail}",)))
        t, reason = expected.popleft()
        if not expected:
            del self._refusals[report.key]
        if reason != report.reason:
            raise _Stop(Divergence(t, tile, None, f"payload on {report.key} refused as '{report.reason}' "
                                   f"live, as '{reason}' in the replay", (f"detail: {report.detail}",)))

    # -- decisions -------------------------------------------------------------------

    def _on_poll(self, event: PollEvent, t: int) -> None:
        self._counts["polls"] += 1
        self._check_refusals_reported(t)
        updater = self._updaters.get(event.tile)
        if updater is None:
            raise _Stop(Divergence(t, event.tile, None, "recorded poll of a tile the replay never admitted "
                                   "a trip for"))
        deadline = updater.next_deadline_ns()
        request = updater.poll(t)
        if request is None and event.request_id is None:
            return
        if request is None:
            raise _Stop(Divergence(t, event.tile, event.base_version, f"the worker started fusion "
                                   f"#{event.request_id} ({event.trigger}, {len(event.trip_keys)} trips) but "
                                   f"the replayed updater had none due (next deadline "
                                   f"{_relative(deadline, t)})"))
        if event.request_id is None:
            raise _Stop(Divergence(t, event.tile, request.base_version, f"the replayed updater started a "
                                   f"fusion ({request.trigger}, {len(request.trips)} trips) where the "
                                   "worker had none due"))
        details = []
        if request.request_id != event.request_id:
            details.append(f"request id: recorded {event.request_id}, replayed {request.request_id}")
        if request.trigger != event.trigger:
            details.append(f"trigger: recorded {event.trigger}, replayed {request.trigger}")
        if request.base_version != event.base_version:
            details.append(f"base version: recorded {event.base_version}, replayed {request.base_version}")
        replayed_keys = tuple((k.vehicle_id, k.trip_id) for k in request.trip_keys)
        if replayed_keys != event.trip_keys:
            extra = [f"{v}/{t}" for v, t in replayed_keys if (v, t) not in event.trip_keys]
            missing = [f"{v}/{t}" for v, t in event.trip_keys if (v, t) not in replayed_keys]
            details.append(f"window: replay adds {extra or 'none'}, lacks {missing or 'none'}"
                           if extra or missing else "window: same trips in another order")
        if details:
            raise _Stop(Divergence(t, event.tile, event.base_version, "the fusion request differs",
                                   tuple(details)))
        self._in_flight[event.tile] = request

    def _on_completion(self, event: CompletionEvent, t: int) -> None:
        request = self._in_flight.pop(event.tile, None)
        if request is None or request.request_id != event.request_id:
            raise _Stop(Divergence(t, event.tile, event.version, f"recorded completion of fusion "
                                   f"#{event.request_id}, which the replay has not in flight"))
        updater = self._updaters[event.tile]
        if event.failed:
            updater.on_fusion_failed(request, t)
            return
        self._counts["fusions"] += 1
        elements = self.fuser.fuse(request.trips, request.extent)
        publication = updater.on_fused(request, elements, t, self.fuser.name, self.model_id)
        version = None if publication is None else publication.update.version
        if version != event.version:
            what = (f"the worker published version {event.version}, the replay nothing (no change)"
                    if version is None else
                    f"the replay published version {version}, the worker "
                    + ("nothing (no change)" if event.version is None else f"version {event.version}"))
            details: tuple[str, ...] = ()
            if publication is not None:
                diff = publication.diff
                details = (f"replayed: {len(publication.update.elements)} elements, diff +{len(diff.added)}"
                           f" -{len(diff.removed)} ~{len(diff.modified)}",)
            raise _Stop(Divergence(t, event.tile, event.version or version, what, details))
        if publication is not None:
            update_payload = codec.encode_tile_update(publication.update)
            diff_payload = codec.encode_tile_diff(publication.diff)
            self._produced[(event.tile, MessageKind.TILE_UPDATE)].append((t, update_payload))
            self._produced[(event.tile, MessageKind.TILE_DIFF)].append((t, diff_payload))
            self._payloads[event.tile].update((update_payload, diff_payload))

    def _check_refusals_reported(self, t: int) -> None:
        """Every refusal the replay made before ``t`` must have had its error report by now."""
        for key, refusals in self._refusals.items():
            if refusals and refusals[0][0] < t:
                when, reason = refusals[0]
                raise _Stop(Divergence(when, _tile_of_key(key), None, f"the replay refused a payload on "
                                       f"{key} ({reason}) that the worker accepted"))

    # -- outputs ---------------------------------------------------------------------

    def _on_output(self, message: RecordedMessage) -> None:
        kind = message.kind
        tile = _tile_of_key(message.topic) or ""
        self._counts["updates" if kind == MessageKind.TILE_UPDATE else "diffs"] += 1
        queue = self._produced.get((tile, kind))
        if not queue:
            version = _version_of(message.payload, kind)
            raise _Stop(Divergence(message.log_time_ns, tile, version, f"recorded {kind} that the replay "
                                   "did not produce"))
        _, payload = queue.popleft()
        if payload == message.payload:
            return
        if kind == MessageKind.TILE_UPDATE:
            recorded, replayed = codec.decode_tile_update(message.payload), codec.decode_tile_update(payload)
            lines = update_differences(recorded, replayed)
            version = recorded.version
        else:
            rec_diff, rep_diff = codec.decode_tile_diff(message.payload), codec.decode_tile_diff(payload)
            lines = diff_differences(rec_diff, rep_diff)
            version = rec_diff.to_version
        raise _Stop(Divergence(message.log_time_ns, tile, version, f"{kind} differs",
                               tuple(lines or ["payload bytes differ (same decoded fields)"])))

    def _on_state_reply(self, message: RecordedMessage) -> None:
        self._counts["state_replies"] += 1
        tile = _tile_of_key(message.topic) or ""
        if message.payload not in self._payloads.get(tile, set()):
            raise _Stop(Divergence(message.log_time_ns, tile, _version_of(message.payload, message.kind),
                                   f"state reply ({message.kind}) is no version the replay published"))


def _parameter_changes(recorded: str, current: str) -> str:
    """`` (changed: a=1 -> 2, ...)`` for model ids of the form ``name(a=1,b=2)``."""

    def params(model_id: str) -> dict[str, str]:
        inside = model_id.partition("(")[2].rstrip(")")
        return dict(p.split("=", 1) for p in inside.split(",") if "=" in p)

    old, new = params(recorded), params(current)
    changed = [f"{k}={old.get(k, '(none)')} -> {new.get(k, '(none)')}"
               for k in sorted(old.keys() | new.keys()) if old.get(k) != new.get(k)]
    return f" (changed: {', '.join(changed)})" if changed else ""


def _tile_of_key(key: str) -> str | None:
    for chunk in reversed(key.split("/")):
        if is_tile_key(chunk):
            return chunk
    return None


def _version_of(payload: bytes, kind: str) -> int | None:
    try:
        if kind == MessageKind.TILE_UPDATE:
            return codec.decode_tile_update(payload).version
        return codec.decode_tile_diff(payload).to_version
    except InvalidMessage:
        return None


def _relative(deadline: int | None, t: int) -> str:
    if deadline is None:
        return "none: idle"
    return f"{(deadline - t) / 1e9:+.3f} s from the poll"
