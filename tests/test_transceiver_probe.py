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


def test_probe_exits_1_when_no_transceiver_is_found_and_0_when_one_is(capsys):
    # the simulated bench with every node removed: nothing to find (like hackrf_info)
    from sectormap.firmware_iface.devices import find_devices
    testbed.reset()
    assert find_devices(testbed.usb_backend()) == []
    assert main(["probe", "--sim", "--json"]) == 0  # --sim creates the default pair first
    out = json.loads(capsys.readouterr().out)
    assert [s["url"] for s in out["switches"]] == ["sp8tsim://node1", "sp8tsim://node2"]
    run = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "probe", "--json"],
                         capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    # this machine's real USB bus has no sectormap transceiver
    assert json.loads(run.stdout)["devices"] == []
    assert run.returncode == 1


def test_probe_lists_a_device_this_user_may_not_open_with_the_udev_hint():
    node = testbed.create_node(serial="DENY1", name="deny1", scenario="noise")
    node.firmware.access_denied = True
    infos = [i for i in probe(sim=True) if i.serial is None]
    assert len(infos) == 1 and "udev rules" in infos[0].error


def test_the_udev_rules_take_effect_before_systemds_seat_rules_and_cover_the_switch():
    from importlib.resources import files
    rules = [f for f in files("sectormap.firmware_iface").joinpath("udev").iterdir()
             if f.name.endswith(".rules")]
    assert len(rules) == 1
    # udev reads rules files in lexical order; 73-seat-late.rules turns uaccess into an ACL
    assert rules[0].name < "73-seat-late.rules"
    lines = [ln for ln in rules[0].read_text().splitlines() if ln and not ln.startswith("#")]
    assert all('TAG+="uaccess"' in ln for ln in lines)
    assert not any("GROUP=" in ln for ln in lines)  # no group that a distribution may lack
    vendors = {ln.split('idVendor}=="')[1][:4] for ln in lines}
    assert vendors == {f"{p.USB_VENDOR_ID:04x}", f"{p.MCL_VENDOR_ID:04x}"}
