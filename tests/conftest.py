"""Suite-wide settings."""

from __future__ import annotations

import pytest

# The default run's tests each finish in seconds to a minute (pyproject's timeout of 300 s catches a hang). The slow
# marker's runs are long by design: 100,000 hypothesis cases of one decoder took 3-9 min on a loaded two-core machine,
# the soak (an hour of simulated flight) about 3 min; a timeout mid-run also leaves hypothesis reporting a misleading
# FlakyStrategyDefinition instead of the timeout.
SLOW_TIMEOUT_S = 4 * 3600


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("slow") is not None and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
