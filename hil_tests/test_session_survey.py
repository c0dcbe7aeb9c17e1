"""`sectormap survey` end to end on the simulated radio, as a separate process.

The README's main-job command, a session killed with SIGKILL and replayed to the same
estimates, and a session stopped with Ctrl-C (SIGINT) that finalises its recording.
"""

from __future__ import annotations

import hashlib
import json
import re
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

# the survey children load the compiled detector from numba's cache, compiled first here
pytestmark = pytest.mark.usefixtures("compiled_detector")  # conftest.py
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


# The README's main job (paper-room pair 0, robust live estimator on the full ADC chain)
# must stay within the accuracy the project documents for that room: node-to-wall error
# p95 0.42 m on the full chain (docs/results.md), the paper's own p85 room-size error 15 %.
# Pair 0 has the metal bookcase flush against its left wall (0.34 m, its worst wall): a
# survey whose walls are off by more than half a metre, or whose room is more than 10 %
# off, has regressed. The error must also lie within 3 of the map's own σ.
MAIN_JOB_MAX_WALL_ERROR_M = 0.5
MAIN_JOB_MAX_REL_SIZE_ERROR = 0.10
WALL_ROW = re.compile(r"^\s*(x_left|x_right|y_bottom|y_top)\s+([+-]\d+\.\d+) ± (\d+\.\d+)"
                      r"\s+truth\s+([+-]\d+\.\d+)\s+error\s+([+-]\d+\.\d+)\s*$")
SIZE_ROW = re.compile(r"room-size error: width ([+-]\d+\.\d+) %, length ([+-]\d+\.\d+) %")


def _check_accuracy(walls: dict[str, tuple[float, float, float, float]],
                    rel_width: float, rel_length: float, rounding_m: float) -> None:
    """``walls``: name → (estimate, σ, truth, reported error), all m."""
    assert set(walls) == {"x_left", "x_right", "y_bottom", "y_top"}
    for name, (est, sigma, truth, err) in walls.items():
        assert err == pytest.approx(est - truth, abs=rounding_m), name  # says what it shows
        assert abs(err) <= MAIN_JOB_MAX_WALL_ERROR_M, (name, err)
        assert 0.0 < sigma and abs(err) <= 3.0 * sigma, (name, err, sigma)
    assert abs(rel_width) <= MAIN_JOB_MAX_REL_SIZE_ERROR
    assert abs(rel_length) <= MAIN_JOB_MAX_REL_SIZE_ERROR


def test_main_job_command_prints_the_map_within_the_documented_error_against_truth(env):
    out = _run(["survey", "--sim", "paper-room", "--quiet"], env)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = {m[1]: tuple(float(v) for v in m.groups()[1:])
            for m in map(WALL_ROW.match, out.stdout.splitlines()) if m}
    size = SIZE_ROW.search(out.stdout)
    assert size is not None, out.stdout
    # printed to 3 decimals: the printed error equals printed estimate − truth within 2 mm
    _check_accuracy(rows, float(size[1]) / 100, float(size[2]) / 100, rounding_m=0.002)


def test_main_job_json_reports_the_same_accuracy_and_its_error_is_map_minus_truth(env):
    out = _run(["survey", "--sim", "paper-room", "--quiet", "--json", "--no-stream"], env)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    names = ("x_left", "x_right", "y_bottom", "y_top")
    walls = {n: (r["map"]["walls_m"][i], r["map"]["sigma_m"][i], r["truth"]["walls_m"][i],
                 r["error"]["wall_error_m"][n]) for i, n in enumerate(names)}
    _check_accuracy(walls, r["error"]["rel_width_error"], r["error"]["rel_length_error"],
                    rounding_m=1e-12)
    true_w = r["truth"]["walls_m"][1] - r["truth"]["walls_m"][0]
    assert r["error"]["rel_width_error"] == pytest.approx(
        (r["map"]["width_m"] - true_w) / true_w, abs=1e-12)
    # a map of both nodes; the paper room's bookcase stands flush against x_left, where
    # one node sees the wall only through it: that wall may be flagged AMBIGUOUS (its σ
    # then covers its error, checked above), nothing else
    assert set(r["map"]["quality_flags"]) <= {"AMBIGUOUS"}, r["map"]["quality_flags"]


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
    # fewer periods (9 dB less processing gain) and fewer sweeps: the same bound holds
    assert all(abs(e) <= MAIN_JOB_MAX_WALL_ERROR_M for e in errors.values()), errors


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
