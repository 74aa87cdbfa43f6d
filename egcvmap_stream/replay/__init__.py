"""Worker recordings and their replay (edge: reads MCAP, may open zenoh to republish).

* ``recorder``: ``WorkerRecording(writer)`` (the worker's ``WireRecorder``: wire payloads and
  decision events), ``run_metadata(...)`` (what a recording says about its run) and
  ``RecordedRun.from_metadata(...)`` (reading it back, with ``--override`` fields).
* ``check``: ``Replayer(run, fuser)``, the exact offline replay, and its ``CheckResult``.
* ``runner``: ``check_recording(paths, ...)`` and ``republish(paths, connect, ...)``.
* ``report``: per-tile timelines (versions, trips, fusion latency, changes, mAP).
* ``compare``: ``Divergence`` and the readable differences of updates and diffs.
* ``virtual``: ``record_virtual_run(...)``, a worker loop on a virtual clock that records.

The golden recordings and the command that makes them live in the top-level ``replay/``.
"""
