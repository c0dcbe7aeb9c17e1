"""`sectormap calibrate` on the simulated radio, and a survey that applies the files."""

from __future__ import annotations

import json

import pytest

from sectormap.dsp.calibration import load_calibration
from sectormap.firmware_iface import base as k
from sectormap.tools.cli import main
from sectormap.tools.record.reader import RecordingReader

TIME_BOUND_S = 120  # per test (hil_tests/conftest.py time_bound)
FAST = ["--set", "radio.periods=16"]


pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")  # conftest.py


def test_calibrate_measures_the_simulated_boards_system_delay_and_refuses_overwrite(
        tmp_path, capsys):
    out = tmp_path / "node2.json"
    assert main(["calibrate", "--out", str(out), "--node", "2", "--sweeps", "2",
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    cal = load_calibration(out)
    # the simulated radio's fixed pipeline delay, recovered by loopback to within 0.3 ns
    # (4.5 cm of range)
    assert abs(cal.system_delay_s - k.DEFAULT_SYSTEM_DELAY_S) < 0.3e-9
    assert summary["leakage_sectors"] == list(range(k.N_SECTORS))
    assert summary["device"] == cal.device != ""
    before = out.read_bytes()
    assert main(["calibrate", "--out", str(out), "--node", "2"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert out.read_bytes() == before


def test_survey_applies_per_node_calibration_files_and_records_them(tmp_path, capsys):
    cal1, cal2 = tmp_path / "c1.json", tmp_path / "c2.json"
    for node, path in ((1, cal1), (2, cal2)):
        assert main(["calibrate", "--out", str(path), "--node", str(node), "--sweeps", "2",
                     "--config", str(_config(tmp_path))]) == 0
    rec = tmp_path / "rec"
    assert main(["survey", "--config", str(_config(tmp_path)), "--sweeps", "2", "--quiet",
                 "--no-stream", "--record", str(rec), "--calibration", f"1={cal1}",
                 "--calibration", f"2={cal2}"]) == 0
    ref = RecordingReader(rec).global_info["sectormap:calibration"]
    for node, path in (("1", cal1), ("2", cal2)):
        assert ref[node]["source"] == "file"
        assert ref[node]["path"] == str(path.resolve())
        assert ref[node]["calibration"] == json.loads(path.read_text())


def test_survey_refuses_a_calibration_made_for_the_other_node(tmp_path, capsys):
    cal1 = tmp_path / "c1.json"
    assert main(["calibrate", "--out", str(cal1), "--node", "1", "--sweeps", "2",
                 "--config", str(_config(tmp_path))]) == 0
    capsys.readouterr()
    assert main(["survey", "--config", str(_config(tmp_path)), "--sweeps", "1", "--quiet",
                 "--no-stream", "--calibration", f"2={cal1}"]) == 1
    err = capsys.readouterr().err
    assert "calibration was made for device" in err


def _config(tmp_path):
    p = tmp_path / "fast.toml"
    if not p.exists():
        p.write_text("[radio]\nperiods = 16\n")
    return p
