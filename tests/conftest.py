"""Shared pytest configuration."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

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
