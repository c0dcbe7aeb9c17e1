"""Shared fixtures of the driver and session tests.

* ``sim_bench``: ``time_bound`` (from the repository's ``conftest.py``) plus an empty
  simulated bench (``testbed.reset()``) before and after the test.

Not autouse: a module opts in with ``pytestmark = pytest.mark.usefixtures(...)``.
"""

from __future__ import annotations

import pytest


@pytest.fixture
def sim_bench(time_bound):
    """A time-bounded test on an empty simulated bench (every simulated node removed)."""
    from sectormap.firmware_iface.sim import testbed
    testbed.reset()
    yield testbed
    testbed.reset()
