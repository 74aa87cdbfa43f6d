"""Shared pytest configuration."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

from egcvmap_stream.cli import ZENOH_RUNTIME
from egcvmap_stream.worker.compiled import load_compiled_code

# The tests embed workers, vehicles and planners in this process, so it takes the receive
# pool every egcvmap command takes (docs/zenoh/README.md says why); read at the first session.
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)

# The scratch PostgreSQL server and the store-parametrised fixtures, for every test module.
pytest_plugins = ("postgres_cluster",)

# The test command runs the same property examples every time, so a run's verdict is
# reproducible; HYPOTHESIS_PROFILE=explore draws fresh, more numerous examples.
settings.register_profile(
    "ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile(
    "explore", max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session", autouse=True)
def compiled_code_in_the_cache() -> None:
    """Compile every kernel into numba's on-disk cache before any test starts a worker process,
    so that no process's start (timed by the tests that wait for it) includes a compilation
    after a kernel was edited or in a fresh checkout."""
    load_compiled_code()
