"""The hardware options: half a device pair is a usage error, not a silent skip."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

HIL = Path(__file__).parent


@pytest.mark.parametrize(("given", "missing"), [(["--radio", "usb:serial=ABC123"], "--switch"),
                                                (["--switch", "/dev/ttyUSB0"], "--radio")])
def test_one_of_radio_and_switch_alone_is_a_usage_error_naming_the_other(given, missing):
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          str(HIL / "test_hil_driver.py"), *given],
                         capture_output=True, text=True, timeout=120, cwd=HIL.parent)
    assert run.returncode == pytest.ExitCode.USAGE_ERROR, run.stdout + run.stderr
    assert f"needs {missing}" in run.stderr
