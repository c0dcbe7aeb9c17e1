"""Fixtures shared by ``tests/`` and ``hil_tests/``.

* ``time_bound``: a hard per-test time bound with SIGALRM, so a test that drives simulated
  devices, sockets, ptys or threads fails instead of hanging. The bound is the test
  module's ``TIME_BOUND_S``, else the ``default_time_bound_s`` fixture of the test's
  directory (:data:`DEFAULT_TIME_BOUND_S` here; ``hil_tests/`` overrides it).

* ``compiled_detector``: the compiled echo detector and period sums compiled (or loaded
  from numba's on-disk cache) once per session, before the first test that uses them and
  outside every time bound: a fresh install compiles them for 20–30 s. A module whose
  tests run the DSP — in process, or in a ``sectormap`` subprocess, which then loads the
  cache — asks for it; a run of modules that do not (``pytest tests/test_protocol.py``)
  compiles nothing.

Neither is autouse: a module opts in with
``pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")``.
"""

from __future__ import annotations

import signal

import pytest

DEFAULT_TIME_BOUND_S = 30


class TimeBoundExceeded(BaseException):
    """Raised by SIGALRM when a test runs past its bound (not caught by except Exception)."""


@pytest.fixture(scope="session")
def compiled_detector() -> None:
    """Compile the echo detector (or load it from numba's cache) once, outside time bounds."""
    from sectormap.dsp.detect import warm_up  # numba: paid only by the tests that ask
    warm_up()


@pytest.fixture
def default_time_bound_s() -> int:
    """Bound in seconds of a test whose module sets no ``TIME_BOUND_S``."""
    return DEFAULT_TIME_BOUND_S


@pytest.fixture
def time_bound(request, default_time_bound_s):
    """Fail the test when it runs longer than its module's ``TIME_BOUND_S`` seconds."""
    bound_s = int(getattr(request.module, "TIME_BOUND_S", default_time_bound_s))

    def expire(signum, frame):
        raise TimeBoundExceeded(f"test exceeded {bound_s} s")
    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(bound_s)
    yield bound_s
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)
