"""A calibration records the radio's RX gain and TX power, and a session at other settings
is refused (its leakage templates and system gain are amplitudes at those settings)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import numpy as np
import pytest
from sim_scenes import lone_wall_scene

from sectormap.dsp import (
    EchoFlags,
    SequenceSpec,
    load_calibration,
    measure_calibration,
    process_sweep,
)
from sectormap.dsp.errors import CalibrationError
from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator

pytestmark = pytest.mark.usefixtures("compiled_detector")

SPEC = SequenceSpec("zc", RadioConfig().sequence_length, 1)
TX = SPEC.generate()
CLI = [sys.executable, "-m", "sectormap.tools.cli"]
FAST = ["--set", "radio.periods=8", "--no-stream"]


def _sim(**radio):
    return ChannelSimulator(lone_wall_scene(2.0), radio=RadioConfig(periods=16, **radio),
                            seed=5)


def _calibrate(**radio):
    """A calibration measured on the free-space twin of a radio at ``radio`` settings,
    recording them as the session does."""
    sim = _sim(**radio)
    twin = sim.without_room()
    r = sim.radio
    return measure_calibration([twin.sweep_captures(TX, 0, 0)], SPEC, device="sim:node=1",
                               system_gain=sim.adc_scale / 32767.0,
                               rx_gain_db=r.rx_gain_db, tx_power_dbm=r.tx_power_dbm)


@pytest.fixture(scope="module")
def cal_10_10():
    return _calibrate(rx_gain_db=10.0, tx_power_dbm=10.0)


def test_premise_a_calibration_at_another_rx_gain_flags_every_leakage_sector(cal_10_10):
    sweep = _sim(rx_gain_db=30.0, tx_power_dbm=10.0).sweep_captures(TX, 3, 10**8)
    _, echoes = process_sweep(sweep, SPEC, cal_10_10)
    flagged = [se for se in echoes if se.echoes]
    assert flagged and all(e.flags & EchoFlags.LEAKAGE_MISFIT
                           for se in flagged for e in se.echoes)


def test_the_calibration_records_the_radio_settings_it_was_measured_at(cal_10_10):
    assert (cal_10_10.rx_gain_db, cal_10_10.tx_power_dbm) == (10.0, 10.0)
    other = _calibrate(rx_gain_db=25.5, tx_power_dbm=-3.0)
    assert (other.rx_gain_db, other.tx_power_dbm) == (25.5, -3.0)


def test_a_calibration_at_another_rx_gain_is_refused_naming_both(cal_10_10):
    with pytest.raises(CalibrationError, match=r"RX gain 10 dB.*session uses 30 dB"):
        cal_10_10.check(rx_gain_db=30.0, tx_power_dbm=10.0)


def test_a_calibration_at_another_tx_power_is_refused_naming_both(cal_10_10):
    with pytest.raises(CalibrationError, match=r"TX power 10 dBm.*session uses -5 dBm"):
        cal_10_10.check(rx_gain_db=10.0, tx_power_dbm=-5.0)


def test_a_calibration_at_the_same_settings_is_accepted_silently(cal_10_10, caplog):
    with caplog.at_level(logging.WARNING):
        cal_10_10.check(sample_rate_hz=1e8, sequence=SPEC, rx_gain_db=10.0,
                        tx_power_dbm=10.0)
    assert not caplog.records


def test_the_radio_settings_round_trip_through_the_file(tmp_path):
    cal = _calibrate(rx_gain_db=37.25, tx_power_dbm=-12.5)
    path = tmp_path / "cal.json"
    cal.save(path)
    doc = json.loads(path.read_text())
    assert doc["version"] == 2
    assert (doc["rx_gain_db"], doc["tx_power_dbm"]) == (37.25, -12.5)
    loaded = load_calibration(path)
    assert (loaded.rx_gain_db, loaded.tx_power_dbm) == (37.25, -12.5)
    assert loaded.to_dict() == cal.to_dict()
    with pytest.raises(CalibrationError, match=r"RX gain 37.25 dB.*session uses 10 dB"):
        loaded.check(rx_gain_db=10.0)


def test_a_version_2_file_without_the_radio_settings_is_refused(cal_10_10, tmp_path):
    d = cal_10_10.to_dict()
    d.pop("rx_gain_db")
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="rx_gain_db"):
        load_calibration(path)


def test_a_version_1_file_is_read_with_unknown_settings_and_accepted_with_a_warning(
        cal_10_10, tmp_path, caplog):
    d = cal_10_10.to_dict()
    d["version"] = 1
    del d["rx_gain_db"], d["tx_power_dbm"]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(d))
    old = load_calibration(path)
    assert old.rx_gain_db is None and old.tx_power_dbm is None
    assert np.allclose([c.real for t in old.leakage for c in t.gains],
                       [c.real for t in cal_10_10.leakage for c in t.gains])
    with caplog.at_level(logging.WARNING, logger="sectormap.dsp.calibration"):
        old.check(rx_gain_db=30.0, tx_power_dbm=-5.0)
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "RX gain" in text and "TX power" in text and "version 1" in text


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + list(argv), capture_output=True, text=True, timeout=180)


@pytest.fixture(scope="module")
def cal_file(tmp_path_factory):
    """``sectormap calibrate`` of simulated node 1 at the default radio settings."""
    folder = tmp_path_factory.mktemp("cal")
    path = folder / "node1.json"
    config = folder / "session.toml"  # the survey's short dwells (FAST): a light process
    config.write_text("[radio]\nperiods = 8\n", encoding="utf-8")
    run = _run("calibrate", "--out", str(path), "--node", "1", "--sweeps", "1",
               "--config", str(config))
    assert run.returncode == 0, run.stderr[-2000:]
    doc = json.loads(path.read_text())
    assert (doc["rx_gain_db"], doc["tx_power_dbm"]) == (10.0, 10.0)
    return path


@pytest.mark.usefixtures("time_bound")
@pytest.mark.parametrize(("setting", "named"), [
    ("radio.rx_gain_db=20", "calibration was made at RX gain 10 dB, the session uses 20 dB"),
    ("radio.tx_power_dbm=0", "calibration was made at TX power 10 dBm, the session uses 0 dBm"),
])
def test_survey_refuses_a_calibration_file_made_at_other_radio_settings(cal_file, setting,
                                                                         named):
    run = _run("survey", "--sim", "--sweeps", "1", "--calibration", f"1={cal_file}",
               "--set", setting, *FAST)
    assert run.returncode == 1, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    assert named in run.stderr.strip().splitlines()[-1]


@pytest.mark.usefixtures("time_bound")
def test_survey_accepts_a_calibration_file_made_at_its_radio_settings(cal_file):
    run = _run("survey", "--sim", "--sweeps", "1", "--calibration", f"1={cal_file}",
               "--json", "--quiet", *FAST)
    assert run.returncode == 0, run.stderr[-2000:]
