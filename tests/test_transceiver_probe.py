"""``sectormap probe``: devices listed with serials and versions; incompatible API named."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.devices import parse_args, probe
from sectormap.firmware_iface.sim import testbed
from sectormap.tools.cli import main

SUBPROCESS_TIMEOUT_S = 60
TIME_BOUND_S = SUBPROCESS_TIMEOUT_S + 10  # tests/conftest.py time_bound

pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py


def test_probe_sim_json_lists_both_simulated_nodes_with_serials_versions_and_switches(capsys):
    assert main(["probe", "--sim", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    serials = sorted(d["serial"] for d in out["devices"])
    assert serials == ["SIM0001", "SIM0002"]
    for dev in out["devices"]:
        assert dev["api_version"] == "1.0" and dev["firmware_version"] == "1.0.0"
        assert dev["compatible"] and dev["switch"].startswith("sp8tsim://")
        assert dev["args"].startswith("sim:")
    assert out["host_api_version"] == "1.0"


def test_probe_lists_an_incompatible_firmware_naming_both_versions():
    testbed.create_node(serial="NEW9", name="new9", scenario="noise", api_version=0x0300)
    infos = {i.serial: i for i in probe(sim=True)}
    assert not infos["NEW9"].compatible
    assert "3.0" in infos["NEW9"].error and "1.0" in infos["NEW9"].error
    assert infos["NEW9"].firmware_version is None  # no vendor request sent to it


def test_probe_args_reopen_the_listed_device():
    from sectormap.firmware_iface.transceiver import Transceiver
    info = probe(sim=True)[0]
    with Transceiver.open(info.args) as trx:
        assert trx.serial == info.serial


def test_args_registry_knows_usb_and_sim_kinds():
    assert parse_args("usb:serial=ABC123").params == {"serial": "ABC123"}
    assert parse_args("sim:node=2").kind == "sim"
    assert str(parse_args("usb:bus=1,address=7")) == "usb:bus=1,address=7"


def test_probe_help_works(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["probe", "--help"])
    assert exit_info.value.code == 0 and "--sim" in capsys.readouterr().out


def test_probe_command_runs_as_a_program_with_text_output():
    run = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "probe", "--sim"],
                         capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    assert run.returncode == 0
    assert "serial=SIM0001" in run.stdout and f"api={p.api_version_str(p.API_VERSION)}" in run.stdout
