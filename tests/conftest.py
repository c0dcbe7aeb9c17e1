"""Shared fixtures of the driver and session tests.

* ``keys``: CURVE key pairs and an authorised directory (the stream's CURVE tests).
* ``sim_bench``: ``time_bound`` (from the repository's ``conftest.py``) plus an empty
  simulated bench (``testbed.reset()``) before and after the test.

Not autouse: a module opts in with ``pytestmark = pytest.mark.usefixtures(...)``.
"""

from __future__ import annotations

import shutil

import pytest


@pytest.fixture
def sim_bench(time_bound):
    """A time-bounded test on an empty simulated bench (every simulated node removed)."""
    from sectormap.firmware_iface.sim import testbed
    testbed.reset()
    yield testbed
    testbed.reset()


@pytest.fixture
def keys(tmp_path):
    """CURVE key pairs server, viewer and intruder (``sectormap keys``) in tmp/keys, and a
    directory that authorises the viewer only: ``(key_dir, authorized_dir)``."""
    from sectormap.tools.cli import main
    key_dir = tmp_path / "keys"
    assert main(["keys", str(key_dir), "server", "viewer", "intruder"]) == 0
    authorized = tmp_path / "authorized"
    authorized.mkdir()
    shutil.copy(key_dir / "viewer.key", authorized / "viewer.key")
    return key_dir, authorized
