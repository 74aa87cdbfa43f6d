"""``egcvmap replay``: check, republish, report on, recover or convert MCAP recordings.

* ``--check``: replay a worker's recording offline through the updater core with a
  virtual clock and the recorded fuser. Exit status: 0 ``identical`` (the recording is
  complete, and every update, diff, error report and state reply was reproduced
  exactly), 1 a divergence (the first one printed), 3 ``incomplete`` (cut, not closed,
  messages missing against the file's counts, a rotated part missing, no messages, or
  recorded before files were counted: ``--allow-uncounted``), 4 ``corrupt`` (a damaged
  record; not replayed), 2 bad usage or an unreadable file.
* ``--publish --connect EP``: put the recorded trip payloads again with their timing.
* ``--report``: per-tile timeline (with ``--ground-truth``: mAP per version).
* ``--recover``: write a finished copy of a cut recording (exit 3 when nothing was recovered).
* ``--rerun OUT.rrd``: write the tile updates, diffs and trip batches into a Rerun
  recording at their log times (``--frame region|tile``; needs the ``rerun`` extra).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from egcvmap_stream.commands.options import endpoint

#: ``--check`` exit status of an incomplete and of a corrupt recording (1: a divergence).
INCOMPLETE_EXIT = 3
CORRUPT_EXIT = 4


def _override(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or "." not in name:
        raise argparse.ArgumentTypeError("expected SECTION.FIELD=VALUE "
                                         f"(e.g. tolerance.tolerance_floor_m=0.3), got {text!r}")
    try:
        return name, json.loads(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: value {value!r} is not a number") from None


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="check, republish, report on, recover or convert MCAP recordings",
        description="Read recordings (files, rotated parts or directories) in log-time order.",
        epilog="--check exit status: 0 identical (a complete recording, every recorded output "
        "reproduced), 1 diverged, 3 incomplete (cut, unclosed, messages or parts missing against the "
        "files' counts, empty, or made before recordings were counted: see --allow-uncounted), "
        "4 corrupt (a damaged record), 2 bad usage or unreadable. --recover: 3 when nothing was "
        "recovered.",
    )
    parser.add_argument("files", nargs="+", metavar="FILE.mcap")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true",
                      help="replay offline and compare every output with the recorded one "
                      "(exit 1 on a difference)")
    mode.add_argument("--publish", action="store_true", help="republish the recorded trip payloads")
    mode.add_argument("--report", action="store_true", help="per-tile timeline summary")
    mode.add_argument("--recover", action="store_true",
                      help="write a finished copy of a cut recording (--out)")
    mode.add_argument("--rerun", default=None, metavar="OUT.rrd",
                      help="write updates, diffs and trip batches into a Rerun recording")
    parser.add_argument("--topics", nargs="+", default=None, metavar="EXPR",
                        help="key expressions to keep (with --check: select whole tiles)")
    parser.add_argument("--start", type=int, default=None, metavar="NS", help="first log time kept (ns)")
    parser.add_argument("--end", type=int, default=None, metavar="NS", help="log times kept are < NS")
    parser.add_argument("--override", type=_override, action="append", default=[], metavar="SECTION.FIELD=V",
                        help="with --check: replay with this configuration field changed (diverges)")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="torch intra-op threads for a learned fuser")
    parser.add_argument("--connect", action="append", type=endpoint, default=[], metavar="EP",
                        help="router (--publish)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, metavar="X", help="recorded seconds per second")
    pace.add_argument("--fast", action="store_true", help="publish as fast as possible")
    parser.add_argument("--match-timeout", type=float, default=5.0, metavar="S",
                        help="wait this long for a subscriber on each new key (--publish)")
    parser.add_argument("--ground-truth", default=None, metavar="PATH",
                        help="WGS84 element file or directory of them (--report)")
    parser.add_argument("--frame", choices=("region", "tile"), default="region",
                        help="with --rerun: metres from each region's south-west corner (neighbouring "
                        "tiles line up) or each tile's own metres")
    parser.add_argument("--out", default=None, metavar="FILE.mcap", help="where --recover writes")
    parser.add_argument("--no-progress", action="store_true", help="no progress counter on stderr")
    parser.add_argument("--json", action="store_true", help="with --check: print the result as JSON")
    parser.add_argument("--allow-uncounted", action="store_true",
                        help="with --check: judge files without a counts record (recorded by an older "
                        "version or another tool) by what they hold instead of calling them incomplete")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from egcvmap_stream.errors import EgcvmapError

    try:
        if args.check:
            return _check(args)
        if args.publish:
            return _publish(args)
        if args.report:
            return _report(args)
        if args.rerun is not None:
            return _rerun(args)
        return _recover(args)
    except (EgcvmapError, OSError, ValueError) as exc:
        print(f"egcvmap replay: {exc}", file=sys.stderr)
        return 2


def _check(args: argparse.Namespace) -> int:
    from egcvmap_stream.replay.recorder import RecordedRun
    from egcvmap_stream.replay.runner import NotReplayable, build_fuser, check_recording

    if args.start is not None:
        print("egcvmap replay: --check replays from the start of the recording (no --start)", file=sys.stderr)
        return 2

    def make(run: RecordedRun) -> Any:
        fuser = build_fuser(run)
        if args.threads is not None and "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(args.threads)
        return fuser

    try:
        checked = check_recording(args.files, topics=args.topics, end_ns=args.end,
                                  overrides=dict(args.override),
                                  progress=None if args.no_progress else sys.stderr,
                                  make_fuser=make, allow_uncounted=args.allow_uncounted)
    except NotReplayable as exc:
        status, problems = exc.completeness.status, exc.completeness.problems
        if args.json:
            print(json.dumps({"status": status, "identical": False, "problems": list(problems)}))
        else:
            print(f"{status}: " + "\n  ".join(problems))
        return CORRUPT_EXIT if status == "corrupt" else INCOMPLETE_EXIT
    result, completeness = checked.result, checked.completeness
    status = ("diverged" if result.divergence is not None
              else "identical" if completeness.complete else "incomplete")
    if args.json:
        body = {"status": status, "identical": status == "identical", "problems": list(completeness.problems),
                "messages": result.messages, "inputs": result.inputs,
                "polls": result.polls, "fusions": result.fusions, "updates": result.updates,
                "diffs": result.diffs, "error_reports": result.error_reports,
                "state_replies": result.state_replies, "cut_off": result.cut_off, "recorded_s": result.span_s,
                "wall_s": checked.wall_s,
                "divergence": (None if result.divergence is None
                               else result.divergence.describe(result.first_ns))}
        print(json.dumps(body))
    else:
        speed = result.span_s / checked.wall_s if checked.wall_s > 0 else float("inf")
        print(f"replayed {result.messages} messages ({result.span_s:.1f} s recorded) in "
              f"{checked.wall_s:.2f} s ({speed:.1f}x): {result.inputs} trip payloads, {result.polls} polls, "
              f"{result.fusions} fusions with {checked.run.fuser_name}; compared {result.updates} updates, "
              f"{result.diffs} diffs, "
              f"{result.error_reports} error reports, {result.state_replies} state replies"
              + (f"; {result.cut_off} outputs cut off at the end" if result.cut_off else ""))
        if result.divergence is not None:
            print(result.divergence.describe(result.first_ns))
        elif not completeness.complete:
            print("incomplete: " + "\n  ".join(completeness.problems))
        else:
            print("identical" + (" (files without counts judged by what they hold)"
                                 if completeness.uncounted else ""))
    return {"identical": 0, "diverged": 1, "incomplete": INCOMPLETE_EXIT}[status]


def _publish(args: argparse.Namespace) -> int:
    from egcvmap_stream.replay.runner import republish

    if not args.connect:
        print("egcvmap replay: --publish needs --connect ENDPOINT", file=sys.stderr)
        return 2
    if not args.fast and args.speed <= 0:
        print("egcvmap replay: --speed must be > 0", file=sys.stderr)
        return 2
    sent = republish(args.files, args.connect, topics=args.topics, start_ns=args.start, end_ns=args.end,
                     speed=None if args.fast else args.speed, match_timeout_s=args.match_timeout,
                     progress=None if args.no_progress else sys.stderr)
    if sent == 0:
        print(f"egcvmap replay: --publish: no trip batches in {' '.join(args.files)} (within --topics, "
              "--start, --end): nothing to republish", file=sys.stderr)
        return 1
    print(f"republished {sent} trip payloads", flush=True)
    return 0


def _report(args: argparse.Namespace) -> int:
    from egcvmap_stream.recording import read_messages
    from egcvmap_stream.replay.report import build_timelines, format_timelines, read_ground_truth

    truth = read_ground_truth(args.ground_truth) if args.ground_truth else None
    messages = list(read_messages(args.files, topics=args.topics, start_ns=args.start, end_ns=args.end))
    timelines = build_timelines(messages, truth)
    print(format_timelines(timelines, messages[0].log_time_ns if messages else None))
    return 0


def _rerun(args: argparse.Namespace) -> int:
    try:
        from egcvmap_stream.replay.to_rerun import convert_to_rerun
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] not in ("rerun", "pyarrow"):
            raise
        print("egcvmap replay: --rerun needs rerun-sdk: pip install 'egcvmap-stream[rerun]'", file=sys.stderr)
        return 2

    done = convert_to_rerun(args.files, args.rerun, frame=args.frame, topics=args.topics, start_ns=args.start,
                            end_ns=args.end, progress=None if args.no_progress else sys.stderr)
    print(f"wrote {done.out}: {done.updates} updates, {done.diffs} diffs, {done.trip_batches} trip batches "
          f"({done.recorded_s:.1f} s recorded, frame {args.frame}) in {done.wall_s:.2f} s, "
          f"{done.messages_per_s:.0f} messages/s"
          + (f"; {done.undecodable} undecodable payloads left out" if done.undecodable else ""))
    return 0


def _recover(args: argparse.Namespace) -> int:
    from pathlib import Path

    from egcvmap_stream.recording import recover_file

    if len(args.files) != 1:
        print("egcvmap replay: --recover takes one file", file=sys.stderr)
        return 2
    source = Path(args.files[0])
    out = Path(args.out) if args.out else source.with_name(f"{source.stem}.recovered.mcap")
    report = recover_file(source, out)
    state = ("it was finished" if report.source_finished and report.error is None
             else f"reading stopped at {report.error}" if report.error else "it had no footer (cut)")
    print(f"recovered {report.messages} messages on {report.channels} channels and {report.metadata} "
          f"metadata records from {source} into {out} ({state})")
    if report.messages == 0:
        print(f"egcvmap replay: nothing recovered from {source}", file=sys.stderr)
        return INCOMPLETE_EXIT
    return 0
