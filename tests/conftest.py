"""Shared fixtures of the driver and session tests.

* ``time_bound``: a hard per-test time bound with SIGALRM, so a test that drives simulated
  devices, sockets, ptys or threads fails instead of hanging. The bound is the test
  module's ``TIME_BOUND_S`` (default :data:`DEFAULT_TIME_BOUND_S`).
* ``sim_bench``: ``time_bound`` plus an empty simulated bench (``testbed.reset()``) before
  and after the test.

Neither is autouse: a module opts in with ``pytestmark = pytest.mark.usefixtures(...)``.
"""

from __future__ import annotations

import signal

import pytest

DEFAULT_TIME_BOUND_S = 30


class TimeBoundExceeded(BaseException):
    """Raised by SIGALRM when a test runs past its bound (not caught by except Exception)."""


@pytest.fixture
def time_bound(request):
    """Fail the test when it runs longer than its module's ``TIME_BOUND_S`` seconds."""
    bound_s = int(getattr(request.module, "TIME_BOUND_S", DEFAULT_TIME_BOUND_S))

    def expire(signum, frame):
        raise TimeBoundExceeded(f"test exceeded {bound_s} s")
    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(bound_s)
    yield bound_s
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.fixture
def sim_bench(time_bound):
    """A time-bounded test on an empty simulated bench (every simulated node removed)."""
    from sectormap.firmware_iface.sim import testbed
    testbed.reset()
    yield testbed
    testbed.reset()
