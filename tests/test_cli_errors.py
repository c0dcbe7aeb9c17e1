"""Bad configuration and flags, and Ctrl-C at any moment of start-up: a one-line message
naming the problem and a clear exit status, never a traceback. Real processes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.paths import parse_paths

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 180  # hang guard: a few short simulated sessions
CLI = [sys.executable, "-m", "sectormap.tools.cli"]
FAST = ["--set", "radio.periods=8", "--no-stream"]


def _run(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + list(argv), capture_output=True, text=True, timeout=timeout)


def _one_line_error(run: subprocess.CompletedProcess, *fragments: str) -> None:
    assert run.returncode == 1, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    line = run.stderr.strip().splitlines()[-1]
    for f in fragments:
        assert f in line, line


def test_the_written_default_session_file_runs_as_written(tmp_path):
    cfg = tmp_path / "session.toml"
    assert _run("survey", "--write-config", str(cfg)).returncode == 0
    run = _run("survey", "--config", str(cfg), "--sweeps", "1", "--json", *FAST)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout)
    assert out["summary"]["sweeps"] == {"1": 1, "2": 1}  # the simulated pair, as documented
    assert out["truth"]["scenario"] == "paper-room"


def test_a_session_file_that_is_not_utf8_is_named(tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("[radio]\n# caf\xe9 au lait\ncarrier_hz = 3.5e9\n".encode("latin-1"))
    _one_line_error(_run("survey", "--config", str(bad), "--sim"), str(bad), "not UTF-8")


@pytest.mark.parametrize(("setting", "named"), [
    ("radio.tx_power_dbm=1e6", "radio.tx_power_dbm must be a number in [-100, 60]"),
    ("radio.rx_gain_db=-1e9", "radio.rx_gain_db must be a number in [-50, 120]"),
    ("radio.carrier_hz=1e300", "radio.carrier_hz must be at most 1e+12 Hz"),
])
def test_an_absurd_radio_setting_is_refused_by_name(setting, named):
    _one_line_error(_run("survey", "--sim", "--set", setting), named)


def test_a_calibration_for_a_node_the_session_does_not_have_is_refused():
    _one_line_error(_run("survey", "--sim", "--calibration", "9=/nonexistent.json"),
                    "there is no node 9")


def test_a_calibration_file_that_does_not_exist_is_named():
    _one_line_error(_run("survey", "--sim", "--sweeps", "1", "--calibration",
                         "1=/nonexistent/node1.json", *FAST), "/nonexistent/node1.json")


def test_sweeps_0_on_the_simulated_radio_runs_until_ctrl_c(tmp_path):
    rec = tmp_path / "rec"
    proc = subprocess.Popen(CLI + ["survey", "--sim", "--sweeps", "0", "--quiet", "--json",
                                   "--record", str(rec), *FAST],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # past the 10 sweeps a node that a session without a limit would stop at
        while _committed(rec) <= 2 * 12:
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out)["summary"]
    assert summary["stopped_by"] == "interrupt"
    assert min(summary["sweeps"].values()) > 10


def _committed(rec: Path) -> int:
    total = 0
    for meta in rec.glob("node*-*.sigmf-meta"):
        try:
            total += json.loads(meta.read_text())["global"]["sectormap:committed"]["sweeps"]
        except (OSError, ValueError, KeyError):
            pass  # being replaced at this moment
    return total


@pytest.mark.parametrize("moment", ["loading the commands", "opening the nodes",
                                    "sweeping"])
def test_ctrl_c_at_any_moment_of_start_up_ends_with_a_message(tmp_path, moment):
    rec = tmp_path / "rec"
    proc = subprocess.Popen(CLI + ["-v", "survey", "--sim", "--sweeps", "0", "--record",
                                   str(rec), *FAST],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if moment == "loading the commands":
            _wait_for_numpy(proc)  # main() is importing the stack (numpy, scipy, …)
        elif moment == "opening the nodes":
            _wait_for_line(proc, "recording session")  # the recorder exists, no sweep yet
        else:
            while _committed(rec) < 2:
                assert proc.poll() is None
                time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in err, err[-3000:]
    assert proc.returncode in (0, 130), (proc.returncode, err[-2000:])
    if proc.returncode == 130:
        assert "interrupted" in err.strip().splitlines()[-1]


def _wait_for_numpy(proc: subprocess.Popen) -> None:
    """Until numpy's library is mapped into the child: it is past the interpreter's own
    start-up and inside ``main``, importing the commands (Linux: /proc/PID/maps)."""
    maps = Path(f"/proc/{proc.pid}/maps")
    while "numpy" not in maps.read_text():
        assert proc.poll() is None
        time.sleep(0.005)


def _wait_for_line(proc: subprocess.Popen, text: str) -> None:
    for line in proc.stderr:  # -v logs at INFO on stderr
        if text in line:
            return
    raise AssertionError(f"the survey ended before logging {text!r}")


@pytest.mark.parametrize(("edit", "named"), [
    ({"delay_s": 1.0}, "delay_s 1.0 s is a round trip of"),
    ({"gain_re": 1e6}, "exceeds 1: a passive path"),
    ({"azimuth_deg": 999.0}, "azimuth_deg must be in [-360, 360] degrees, got 999.0"),
    ({"departure_elevation_deg": -120.0}, "departure_elevation_deg must be in [-90, 90]"),
])
def test_a_paths_file_with_an_impossible_path_is_refused_by_name(edit, named):
    path = {"delay_s": 2.0e-8, "gain_re": 1e-3, "gain_im": 0.0, "azimuth_deg": 0.0,
            "elevation_deg": 0.0, "order": 1, "kind": "wall"}
    node = {"x_m": 1.0, "y_m": 1.0, "heading_deg": 0.0, "paths": [{**path, **edit}]}
    doc = {"schema": "sectormap.paths/1", "name": "t", "carrier_hz": 3.5e9,
           "room": {"width_m": 4.0, "length_m": 5.0, "height_m": 3.0},
           "pairs": [{"nodes": [node, {**node, "x_m": 2.0, "paths": [path]}]}]}
    with pytest.raises(SceneError, match=named.replace("[", r"\[").replace("]", r"\]")):
        parse_paths(doc)
