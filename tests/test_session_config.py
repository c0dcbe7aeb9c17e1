"""The TOML session file: defaults, validation naming key and value, overrides, CLI."""

from __future__ import annotations

import tomllib

import pytest

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.session import config as sc


def test_written_default_loads_to_the_documented_defaults(tmp_path):
    path = sc.write_default(tmp_path / "session.toml")
    cfg = sc.load(path)
    assert cfg.radio.carrier_hz == k.DEFAULT_CARRIER_HZ
    assert cfg.radio.sample_rate_hz == k.DEFAULT_SAMPLE_RATE_HZ
    assert cfg.radio.sequence_length == k.DEFAULT_SEQUENCE_LENGTH
    assert cfg.radio.periods == k.DEFAULT_PERIODS
    assert cfg.radio.discard_periods == k.DEFAULT_DISCARD_PERIODS
    assert cfg.sequence == {"kind": "zc", "root": k.DEFAULT_ZC_ROOT}
    assert cfg.nodes == ()  # as written, the file runs on the simulated pair
    assert cfg == sc.SessionConfig()
    assert "#" in path.read_text()  # commented


def test_the_default_files_real_node_example_is_a_valid_session_when_uncommented(tmp_path):
    text = sc.DEFAULT_TOML
    example = text[text.index("# [[nodes]]"):]
    uncommented = "\n".join(line[2:] if line.startswith("# ") else line.lstrip("#")
                             for line in example.splitlines())
    cfg = sc.from_dict(tomllib.loads(text[:text.index("# [[nodes]]")] + uncommented))
    assert [(n.id, n.pose) for n in cfg.nodes] == [(1, (0.0, 0.0, 0.0)), (2, (1.5, -3.0, 0.0))]
    assert all(n.radio.startswith("usb:serial=") and n.switch for n in cfg.nodes)


def test_write_default_refuses_to_overwrite(tmp_path):
    p = tmp_path / "session.toml"
    p.write_text("# mine\n")
    with pytest.raises(ConfigError, match="already exists"):
        sc.write_default(p)
    assert p.read_text() == "# mine\n"


def test_config_round_trips_through_its_dict(tmp_path):
    cfg = sc.with_overrides(sc.SessionConfig(), {
        "radio.periods": 16, "sequence.kind": "mls", "sequence.length": 1023,
        "radio.sequence_length": 1023, "nodes": [{"id": 1, "radio": "usb:serial=A",
                                                  "pose": [0, 0, 0]}]})
    assert sc.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("toml_text, key, value", [
    ("[radio]\nperiods = 0\n", "radio.periods", 0),
    ("[radio]\nperiods = 2.5\n", "radio.periods", 2.5),
    ("[radio]\ncarrier_hz = -3.5e9\n", "radio.carrier_hz", -3.5e9),
    ("[radio]\nbandwidth_hz = 2e8\n", "radio.bandwidth_hz", 2e8),
    ("[radio]\nperoids = 16\n", "radio.peroids", 16),
    ("[session]\nmethod = 'magic'\n", "session.method", "magic"),
    ("[session]\nduration_s = -1\n", "session.duration_s", -1),
    ("[recording]\ndurable = 'yes'\n", "recording.durable", "yes"),
    ("[sequence]\nkind = 'chirp'\n", "sequence.kind", "chirp"),
    ("[sequence]\nkind = 'mls'\nroot = 3\n", "sequence.root", 3),
    ("[stream]\nmap_endpoint = '127.0.0.1:5556'\n", "stream.map_endpoint", "127.0.0.1:5556"),
    ("[[nodes]]\nid = 1\npose = [0, 'x']\n", "nodes[0].pose", [0, "x"]),
    ("[[nodes]]\nid = 1\n[[nodes]]\nid = 1\n", "nodes[1].id", 1),
    ("colour = 'red'\n", "colour", "red"),
])
def test_bad_values_raise_config_error_naming_key_and_value(tmp_path, toml_text, key, value):
    p = tmp_path / "s.toml"
    p.write_text(toml_text)
    with pytest.raises(ConfigError) as err:
        sc.load(p)
    assert err.value.key == key
    assert err.value.value == value
    assert key in str(err.value) and str(p) in str(err.value)


def test_toml_syntax_error_names_the_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[radio\nperiods = 3\n")
    with pytest.raises(ConfigError, match="broken.toml is not valid TOML"):
        sc.load(p)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        sc.load(tmp_path / "nope.toml")


def test_overrides_win_over_the_file_and_unset_flags_keep_it(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[radio]\nperiods = 32\nrx_gain_db = 20.0\n[session]\nsweeps = 7\n")
    cfg = sc.with_overrides(sc.load(p), {"radio.periods": 8, "session.sweeps": None})
    assert cfg.radio.periods == 8  # flag wins
    assert cfg.radio.rx_gain_db == 20.0  # file kept
    assert cfg.sweeps == 7  # unset flag leaves the file's value


def test_override_values_are_validated_like_the_file():
    with pytest.raises(ConfigError) as err:
        sc.with_overrides(sc.SessionConfig(), {"radio.discard_periods": -1})
    assert err.value.key == "radio.discard_periods" and err.value.value == -1
    with pytest.raises(ConfigError, match="unknown setting"):
        sc.with_overrides(sc.SessionConfig(), {"radiosettings": 3})


@pytest.mark.parametrize("text, key, value", [
    ("radio.periods=16", "radio.periods", 16),
    ("radio.carrier_hz=2.4e9", "radio.carrier_hz", 2.4e9),
    ("session.accumulate=true", "session.accumulate", True),
    ("recording.path=/tmp/x", "recording.path", "/tmp/x"),
    ("stream.map_endpoint='tcp://127.0.0.1:7000'", "stream.map_endpoint",
     "tcp://127.0.0.1:7000"),
])
def test_parse_override_reads_toml_values(text, key, value):
    assert sc.parse_override(text) == (key, value)


def test_default_file_is_valid_toml_with_every_section():
    data = tomllib.loads(sc.DEFAULT_TOML)
    assert set(data) == set(sc.TOP_KEYS) - {"nodes"}  # [[nodes]]: the commented example


def test_survey_write_config_and_bad_config_through_the_cli(tmp_path, capsys):
    from sectormap.tools.cli import main
    out = tmp_path / "session.toml"
    assert main(["survey", "--write-config", str(out)]) == 0
    assert sc.load(out).radio.periods == k.DEFAULT_PERIODS
    assert main(["survey", "--write-config", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[radio]\nperiods = -4\n")
    assert main(["survey", "--config", str(bad), "--sim"]) == 1
    err = capsys.readouterr().err
    assert "radio.periods" in err and "-4" in err
    assert main(["survey", "--sim", "--set", "radio.periods=0"]) == 1
    assert "radio.periods" in capsys.readouterr().err


def test_node_flag_parses_radio_switch_and_pose_with_commas():
    from sectormap.tools.commands.survey import _parse_node_arg
    d = _parse_node_arg("2 radio=usb:serial=AB12,switch=socket://10.0.0.5:23,pose=1.5,-3,90")
    assert d == {"id": 2, "radio": "usb:serial=AB12", "switch": "socket://10.0.0.5:23",
                 "pose": [1.5, -3.0, 90.0]}
    cfg = sc.with_overrides(sc.SessionConfig(), {"nodes": [d]})
    assert cfg.nodes[0].pose == (1.5, -3.0, 90.0)
    with pytest.raises(ConfigError, match="pose must be x,y"):
        _parse_node_arg("1 radio=usb:,pose=a,b")
    with pytest.raises(ConfigError, match="node id"):
        _parse_node_arg("one radio=usb:")


def test_node_flag_accepts_the_id_and_spec_as_one_or_two_words():
    from sectormap.tools.cli import build_parser
    from sectormap.tools.commands.survey import _config_from_args
    args = build_parser().parse_args([
        "survey", "--node", "1", "radio=usb:serial=A1,switch=/dev/ttyUSB0,pose=0,0,0",
        "--node", "2 radio=usb:serial=B2,switch=/dev/ttyUSB1,pose=1.5,-3,90"])
    nodes = _config_from_args(args).nodes
    assert [(n.id, n.radio, n.switch, n.pose) for n in nodes] == [
        (1, "usb:serial=A1", "/dev/ttyUSB0", (0.0, 0.0, 0.0)),
        (2, "usb:serial=B2", "/dev/ttyUSB1", (1.5, -3.0, 90.0))]
