"""Worker recordings and their replay (edge: reads MCAP, may open zenoh to republish).

Replay re-runs the core a worker ran (the admission step, the tile updater, the fuser), never
the worker service itself: it imports nothing of ``egcvmap_stream.worker``.

* ``recorder``: ``WorkerRecording(writer)`` (the worker's ``WireRecorder``: wire payloads and
  decision events), ``run_metadata(...)`` (what a recording says about its run) and
  ``RecordedRun.from_metadata(...)`` (reading it back, with ``--override`` fields).
* ``check``: ``Replayer(run, fuser)``, the exact offline replay, and its ``CheckResult``.
* ``runner``: ``check_recording(paths, ...)`` and ``republish(paths, connect, ...)``.
* ``report``: per-tile timelines (versions, trips, fusion latency, changes, mAP).
* ``compare``: ``Divergence`` and the readable differences of updates and diffs.

The golden recordings and the command that makes them live in the top-level ``replay/``.
"""
