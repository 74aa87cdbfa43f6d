"""The compiled code a worker needs, loaded (or compiled into numba's on-disk cache) at once.

A first compilation takes about a minute of one core on a loaded machine; loading from the
cache, about a second. A worker (and a warm standby) loads everything before it serves, so
no trip batch waits for a compiler; ``make install`` runs this module once so that the first
worker on a fresh machine starts in seconds:

    python -m egcvmap_stream.worker.compiled
"""

from __future__ import annotations

import time

from egcvmap_stream import trip_scan
from egcvmap_stream.geometry.kernels import warm_up


def load_compiled_code() -> None:
    """Every compiled kernel: geometry, fusion, the updater's passes and trip batch decoding."""
    warm_up()
    trip_scan.warm_up()


if __name__ == "__main__":
    started = time.perf_counter()
    load_compiled_code()
    print(f"compiled kernels ready in {time.perf_counter() - started:.1f} s")
