"""Session commands refuse bad input with a message naming it (no traceback, no silent
fallback): node specs, simulated serials, radio settings the device refuses, bench counts,
damaged recordings given to ``info`` and ``replay``."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.tools.cli import main
from sectormap.tools.commands.survey import _parse_node_arg
from sectormap.tools.session import config as sc
from sectormap.tools.session.pipeline import sequence_spec
from sectormap.tools.session.setup import open_sim_nodes
from sectormap.tools.session.sources import sim_serial

TIME_BOUND_S = 60  # tests/conftest.py time_bound
FAST = ["--set", "radio.periods=4"]

pytestmark = pytest.mark.usefixtures("compiled_detector", "sim_bench")  # conftest.py files


def _error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


# --- simulated serials (USB limit of 16 characters) -------------------------------------
@pytest.mark.parametrize("scenario, pair, seed", [("paper-room", 239, 12345),
                                                  ("paper-room", 0, 10),
                                                  ("a-scenario-with-a-long-name", 99999, 2**40)])
def test_sim_serials_fit_the_usb_limit_and_differ_per_node_and_parameter(scenario, pair, seed):
    serials = {sim_serial(scenario, pair, node, seed) for node in (1, 2)}
    assert len(serials) == 2
    assert all(1 <= len(s) <= p.SERIAL_MAX_CHARS and s.isascii() for s in serials)
    others = {sim_serial(scenario, pair + 1, 1, seed), sim_serial(scenario, pair, 1, seed + 1),
              sim_serial(scenario + "x", pair, 1, seed)}
    assert len(others) == 3 and not others & serials


def test_sim_nodes_open_for_seed_12345_and_pair_239():
    cfg = sc.with_overrides(sc.SessionConfig(), {"sim.seed": 12345, "sim.pair": 239,
                                                 "radio.periods": 4})
    setup = open_sim_nodes(cfg, sequence_spec(cfg.sequence, cfg.radio))
    try:
        assert [n.node_id for n in setup.sources] == [1, 2]
        assert {n.serial for n in setup.sources} == {
            sim_serial("paper-room", 239, node, 12345) for node in (1, 2)}
    finally:
        setup.close()


def test_survey_with_seed_10_runs(capsys):
    assert main(["survey", "--sim", "--seed", "10", "--sweeps", "1", "--no-stream",
                 "--json"] + FAST) == 0
    out = json.loads(capsys.readouterr().out)
    assert sorted(out["summary"]["sweeps"].values()) == [1, 1]


# --- --node specs ------------------------------------------------------------------------
@pytest.mark.parametrize("spec, named", [
    ("3 garbage", "node id"),
    ("1 garbage", "garbage"),
    ("1", "radio=ARGS"),
    ("1 colour=red,radio=usb:,switch=/dev/ttyUSB0,pose=0,0", "colour=red"),
    ("2 radio=usb:,radio=usb:serial=B,switch=/dev/ttyUSB0,pose=0,0", "radio= given twice"),
    ("1 radio=,switch=/dev/ttyUSB0,pose=0,0", "radio= is empty"),
])
def test_node_spec_garbage_is_refused_naming_the_bad_part(spec, named):
    with pytest.raises(ConfigError, match=named):
        _parse_node_arg(spec)


def test_survey_with_a_garbage_node_spec_fails_before_opening_anything(capsys):
    assert main(["survey", "--node", "3", "garbage", "--sweeps", "1"]) == 1
    assert "node id (1 or 2)" in _error(capsys)
    assert main(["survey", "--node", "1", "garbage", "--sweeps", "1"]) == 1
    assert "'garbage'" in _error(capsys)


def test_sim_together_with_node_is_refused(capsys):
    assert main(["survey", "--sim", "--node", "1", "radio=usb:,switch=/dev/ttyUSB0,pose=0,0",
                 "--sweeps", "1"]) == 1
    assert "--sim" in _error(capsys)


def test_sim_with_session_file_nodes_it_would_ignore_is_refused(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[[nodes]]\nid = 1\npose = [0.5, 0.5, 0]\n')
    assert main(["survey", "--sim", "--config", str(cfg), "--sweeps", "1"]) == 1
    err = _error(capsys)
    assert "node 1" in err and "pose" in err


def test_session_file_node_with_a_sim_radio_but_no_switch_is_not_silently_simulated(
        tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[[nodes]]\nid = 1\nradio = "sim:scenario=office"\npose = [0, 0, 0]\n')
    assert main(["survey", "--config", str(cfg), "--sweeps", "1"]) == 1
    assert "needs a switch URL" in _error(capsys)


# --- radio settings ---------------------------------------------------------------------
def test_sample_rate_the_device_refuses_names_the_key_and_the_device_limit(capsys):
    assert main(["survey", "--sim", "--sweeps", "1", "--no-stream",
                 "--set", "radio.sample_rate_hz=200e6"] + FAST) == 1
    err = _error(capsys)
    assert "radio.sample_rate_hz = 2e+08 Hz" in err and "1.25e+08 Hz" in err


def test_integer_radio_fields_state_their_real_minimum():
    with pytest.raises(ConfigError, match=r"radio.periods must be an integer >= 1, got 'abc'"):
        sc.with_overrides(sc.SessionConfig(), {"radio.periods": "abc"})
    with pytest.raises(ConfigError, match=r"radio.sequence_length must be an integer >= 1"):
        sc.with_overrides(sc.SessionConfig(), {"radio.sequence_length": 0})
    assert sc.with_overrides(sc.SessionConfig(),
                             {"radio.discard_periods": 0}).radio.discard_periods == 0


# --- bench counts -------------------------------------------------------------------------
@pytest.mark.parametrize("target", ["sweep", "record"])
def test_bench_with_zero_sweeps_is_an_argument_error_naming_the_value(target, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["bench", target, "--sweeps", "0"])
    assert exit_.value.code == 2
    assert "--sweeps: must be an integer >= 1, got 0" in capsys.readouterr().err


# --- damaged recordings given to info and replay -----------------------------------------
def _record(tmp_path: Path) -> Path:
    """A two-node recording of one synthetic sweep each (the recorder's own layout)."""
    import numpy as np

    from sectormap.estimator.types import NodePose
    from sectormap.firmware_iface.base import Capture
    from sectormap.tools.record.writer import SessionRecorder
    radio = RadioConfig(sequence_length=64, periods=2, discard_periods=1)
    rng = np.random.default_rng(0)
    with SessionRecorder(tmp_path / "rec", radio=radio,
                         sequence={"kind": "zc", "length": 64, "root": 1},
                         poses={1: NodePose(1, 0.0, 0.0, 0.0), 2: NodePose(2, 1.0, 1.0, 0.0)},
                         session_config={"session": {"method": "robust"}}) as rec:
        for node in (1, 2):
            rec.write_sweep([Capture(
                node_id=node, sector=s, sweep_id=0, capture_id=s, sample_offset=1000 + s * 192,
                timestamp_s=1.7e9 + s * 1e-3, sample_rate_hz=radio.sample_rate_hz,
                format="ci16", period_length=64, periods=2, discard_periods=1,
                full_scale=32767.0, samples=rng.integers(-99, 99, (192, 2)).astype(np.int16))
                for s in range(8)])
    return tmp_path / "rec"


def _edit_global(rec: Path, key: str, value) -> None:
    for meta_path in rec.glob("node*-*.sigmf-meta"):
        meta = json.loads(meta_path.read_text())
        if "." in key:
            outer, inner = key.split(".", 1)
            meta["global"][outer][inner] = value
        else:
            meta["global"][key] = value
        meta_path.write_text(json.dumps(meta))


def test_info_on_a_recording_with_a_mistyped_radio_rate_names_the_field(tmp_path, capsys):
    rec = _record(tmp_path)
    assert main(["info", str(rec)]) == 0
    capsys.readouterr()
    _edit_global(rec, "sectormap:radio.sample_rate_hz", "fast")
    assert main(["info", str(rec)]) == 1
    err = _error(capsys)
    assert "sectormap:radio" in err and "sample_rate_hz" in err and "'fast'" in err


def test_replay_of_a_recording_whose_sequence_is_not_an_object_names_the_field(
        tmp_path, capsys, caplog):
    rec = _record(tmp_path)
    _edit_global(rec, "sectormap:sequence", 5)
    with caplog.at_level(logging.WARNING):
        assert main(["replay", str(rec), "--json"]) == 1
    err = _error(capsys)
    assert "sectormap:sequence must be an object, got 5" in err


def test_simulated_session_reports_the_scenes_antenna_override(tmp_path):
    from sectormap.firmware_iface.sim import testbed
    base = Path(testbed.__file__).parent / "scenarios" / "paper-room.toml"
    scene = tmp_path / "wide-antennas.toml"
    scene.write_text(base.read_text() + "\n[antenna]\nsector_peak_gain_dbi = 6.0\n"
                     "sector_beamwidth_deg = 70.0\nsector_elevation_beamwidth_deg = 50.0\n")
    cfg = sc.with_overrides(sc.SessionConfig(), {"sim.scenario": str(scene),
                                                 "radio.periods": 4})
    setup = open_sim_nodes(cfg, sequence_spec(cfg.sequence, cfg.radio))
    setup.close()
    assert setup.antenna == {"gain_dbi": 6.0, "beamwidth_deg": 70.0,
                             "elevation_beamwidth_deg": 50.0}
