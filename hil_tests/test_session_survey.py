"""`sectormap survey` end to end on the simulated radio, as a separate process.

The README's main-job command, a session killed with SIGKILL and replayed to the same
estimates, and a session stopped with Ctrl-C (SIGINT) that finalises its recording.
"""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sigmf
from children import code_snapshot, stop_child

from sectormap.tools.record.derived import load_derived
from sectormap.tools.record.reader import RecordingReader

CLI = [sys.executable, "-m", "sectormap.tools.cli"]
SESSION_TIMEOUT_S = 120.0  # hard bound on any child session
FAST = ["--set", "radio.periods=8"]  # fewer averaged periods keep the sessions short


def _committed_sweeps(rec: Path) -> int:
    total = 0
    for meta in rec.glob("node*-*.sigmf-meta"):
        try:
            total += json.loads(meta.read_text())["global"]["sectormap:committed"]["sweeps"]
        except (OSError, ValueError, KeyError):
            pass  # not written yet
    return total


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, str]:
    """Every child of this module runs one frozen copy of the code, so a live session and
    its replay always run the same DSP and estimator (the tree may change meanwhile)."""
    return code_snapshot(tmp_path_factory.mktemp("code"))


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + args, capture_output=True, text=True,
                          timeout=SESSION_TIMEOUT_S, env=env)


def _start(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(CLI + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _wait_for(proc: subprocess.Popen, cond, what: str) -> None:
    deadline = time.monotonic() + SESSION_TIMEOUT_S
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"survey exited early ({proc.returncode}) waiting for {what}:"
                                 f" {proc.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            stop_child(proc)
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _replay(rec: Path, env: dict[str, str]) -> dict:
    """``sectormap replay --json`` of ``rec`` (same code as the live run); asserts every
    recorded entry reproduced."""
    out = _run(["replay", str(rec), "--json"], env)
    assert out.stdout, out.stderr[-2000:]
    result = json.loads(out.stdout)
    result.pop("map")
    assert not result["processing_code_changed"]  # the snapshot made sure of it
    assert out.returncode == 0, (result, out.stderr[-2000:])
    return result


def test_main_job_command_prints_the_map_with_its_error_against_truth(env):
    out = _run(["survey", "--sim", "paper-room", "--quiet"], env)
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout
    for wall in ("x_left", "x_right", "y_bottom", "y_top"):
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(wall))
        assert "truth" in line and "error" in line
    assert "room-size error" in text


def test_survey_for_a_duration_reports_walls_truth_and_error_as_json(env):
    out = _run(["survey", "--sim", "--duration", "0.5", "--json", "--no-stream"] + FAST, env)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert result["summary"]["stopped_by"] == "duration"
    assert result["summary"]["elapsed_s"] >= 0.5
    assert min(result["summary"]["sweeps"].values()) >= 1
    assert len(result["truth"]["walls_m"]) == 4
    errors = result["error"]["wall_error_m"]
    assert set(errors) == {"x_left", "x_right", "y_bottom", "y_top"}


def test_sigkilled_survey_recording_opens_and_replays_to_the_live_estimates(tmp_path, env):
    rec = tmp_path / "rec"
    proc = _start(["survey", "--sim", "--sweeps", "0", "--record", str(rec), "--quiet",
                   "--set", "recording.derived_flush_sweeps=3"] + FAST, env)
    try:
        # two derived chunks (6 processed sweeps) are on disk: kill in a later sweep
        _wait_for(proc, lambda: (rec / "derived" / "d-000001.npz").exists()
                  and _committed_sweeps(rec) >= 7, "6 processed sweeps")
    finally:
        stop_child(proc, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    committed = _committed_sweeps(rec)
    for meta_path in rec.glob("node*-*.sigmf-meta"):
        meta = sigmf.fromfile(str(meta_path))  # sigmf's own reader
        assert len(meta.get_annotations()) % 8 == 0
    reader = RecordingReader(rec)
    assert not reader.complete
    ids = {n: [s.sweep_id for s in reader.sweeps(node_id=n)] for n in reader.node_ids}
    # no sweep missing (ids start after the node's calibration sweeps)
    assert all(v == list(range(v[0], v[0] + len(v))) for v in ids.values())
    assert sum(len(v) for v in ids.values()) == committed
    live = load_derived(rec / "derived")
    assert len(live) >= 6
    result = _replay(rec, env)
    assert result["sweeps"] == committed
    assert result["compared"] == len(live)
    assert result["identical"] == result["compared"]


def test_ctrl_c_stops_after_the_current_sweep_and_finalises_the_recording(tmp_path, env):
    rec = tmp_path / "rec"
    proc = _start(["survey", "--sim", "--sweeps", "0", "--record", str(rec), "--quiet",
                   "--json"] + FAST, env)
    try:
        _wait_for(proc, lambda: _committed_sweeps(rec) >= 4, "4 committed sweeps")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=SESSION_TIMEOUT_S)
    finally:
        stop_child(proc)  # only still running when something above failed
    assert proc.returncode == 0, stderr[-2000:]
    result = json.loads(stdout)
    assert result["summary"]["stopped_by"] == "interrupt"
    reader = RecordingReader(rec)
    assert reader.complete
    reader.verify_checksums()
    n = sum(s.sweeps for s in reader.segments)
    assert n == sum(result["summary"]["sweeps"].values())
    assert len(load_derived(rec / "derived")) == n  # every processed sweep flushed
    coll = sigmf.fromfile(str(rec / "session.sigmf-collection"))  # verifies stream hashes
    assert sorted(coll.get_stream_names()) == ["node1-000", "node2-000"]
    data = (rec / "node1-000.sigmf-data").read_bytes()
    meta = json.loads((rec / "node1-000.sigmf-meta").read_text())
    assert meta["global"]["core:sha512"] == hashlib.sha512(data).hexdigest()


def test_survey_refuses_to_overwrite_an_existing_recording(tmp_path, env):
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "keep.txt").write_text("earlier")
    out = _run(["survey", "--sim", "--sweeps", "1", "--record", str(rec)] + FAST, env)
    assert out.returncode == 1
    assert "already exists" in out.stderr and str(rec) in out.stderr
    assert [p.name for p in rec.iterdir()] == ["keep.txt"]


def _explicit_node_session(tmp_path, radio: str, switch: str, extra: list[str],
                           env: dict[str, str]) -> None:
    rec = tmp_path / "rec"
    out = _run(["survey", "--node", f"1 radio={radio},switch={switch},pose=0,0,0",
                "--sweeps", "3", "--record", str(rec), "--no-stream", "--json"] + extra, env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert RecordingReader(rec).complete
    result = _replay(rec, env)
    assert result["identical"] == result["compared"] == 3


def test_explicitly_addressed_node_runs_the_real_node_path(tmp_path, env):
    # the path real radios take (args string + switch URL, pose given, calibration measured
    # because calibration.run is set), here addressed to a simulated device by its args
    _explicit_node_session(tmp_path, "sim:scenario=paper-room,pair=3,node=1,serial=EXPL01",
                           "sp8tsim://EXPL01", FAST + ["--set", "calibration.run=true"], env)
    ref = RecordingReader(tmp_path / "rec").global_info["sectormap:calibration"]
    assert ref["1"]["source"] == "measured at session start"
    assert ref["1"]["calibration"]["device"] == "EXPL01"


@pytest.mark.hardware
def test_real_node_session_records_and_replays_bit_for_bit(tmp_path, hardware, env):
    radio, switch = hardware
    _explicit_node_session(tmp_path, radio, switch, [], env)
