"""The SP8T switch driver over every transport: a real pty, the sp8tsim:// URL handler,
socket:// and telnet:// (real TCP to the simulated Telnet server), http:// (real HTTP to the
simulated web server) and mcl-sim: (real pyusb on the simulated HID bus)."""

from __future__ import annotations

import time

import pytest
import serial

from sectormap.firmware_iface.base import ConfigError
from sectormap.firmware_iface.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    ProtocolError,
    SwitchStateError,
)
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.sim.protocol_sp8tsim import register_url_handler
from sectormap.firmware_iface.switch import RESYNC_TIMEOUTS, SectorSwitch, worst_case_wait_s

TIME_BOUND_S = 20
REPLY_TIMEOUT_S = 0.1
RETRIES = 2
TRANSPORTS = ("pty", "sp8tsim", "socket", "telnet", "http", "hid")


pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py


def switch_address(node, transport: str) -> str:
    """Where ``node``'s switch answers on ``transport`` (socket://: raw TCP to the Telnet
    server, whose replies are Telnet-framed)."""
    if transport == "socket":
        return node.switch_address("telnet").replace("telnet://", "socket://")
    return node.switch_address(transport)


@pytest.fixture(params=TRANSPORTS)
def any_switch(request):
    node = testbed.create_node(serial="SW123", name="bench1", scenario="noise")
    sw = SectorSwitch.open(switch_address(node, request.param), timeout_s=REPLY_TIMEOUT_S,
                           retries=RETRIES)
    waits: list[str] = []
    sw.on_wait = lambda kind, window_s: waits.append(kind)
    sw.waits = waits  # type: ignore[attr-defined]
    yield node.switch, sw
    sw.close()


def test_set_sector_is_acknowledged_read_back_and_moves_the_model(any_switch):
    model, sw = any_switch
    for sector in (0, 5, 7):
        sw.set_sector(sector)
        assert model.port == sector + 1
        assert sw.get_sector() == sector
    assert sw.counters["sets"] == 3 and sw.counters["retries"] == 0


def test_model_and_serial_queries(any_switch):
    model, sw = any_switch
    assert sw.model() == "RC-1SP8T-A18"
    assert sw.serial_number() == "SW123"


def test_bad_sector_is_a_config_error_naming_it(any_switch):
    model, sw = any_switch
    with pytest.raises(ConfigError, match="8"):
        sw.set_sector(8)


def test_lost_reply_is_resynced_retried_and_counted(any_switch):
    model, sw = any_switch
    model.faults.add("switch_no_reply", command="set")
    sw.set_sector(2)
    assert model.port == 3
    assert sw.counters["timeouts"] == 1 and sw.counters["retries"] == 1


def test_garbage_reply_is_resynced_retried_and_counted(any_switch):
    model, sw = any_switch
    model.faults.add("switch_garbage", command="query")
    sw.set_sector(6)
    assert sw.get_sector() == 6
    assert sw.counters["garbage"] == 1 and sw.counters["retries"] == 1


def test_switch_landing_on_the_wrong_port_is_caught_by_read_back_and_retried(any_switch):
    model, sw = any_switch
    model.faults.add("switch_wrong_state", command="set", port=1)
    sw.set_sector(4)
    assert model.port == 5
    assert sw.counters["mismatches"] == 1


def test_persistently_wrong_switch_raises_switch_state_error_naming_both_ports(any_switch):
    model, sw = any_switch
    model.faults.add("switch_wrong_state", command="set", port=2, times=10)
    with pytest.raises(SwitchStateError) as err:
        sw.set_sector(6)
    assert "port 7" in str(err.value) and "port 2" in str(err.value)
    assert sw.sector is None  # never reported as selected


def test_mute_switch_raises_timeout_after_one_failed_window_per_attempt(any_switch):
    model, sw = any_switch
    sw.get_sector()  # synchronised, so the first attempt sends its command
    sw.waits.clear()
    model.faults.add("switch_no_reply", times=100)
    with pytest.raises(DeviceTimeoutError) as err:
        sw.set_sector(1)
    assert isinstance(err.value, TimeoutError) and "3 attempt(s)" in str(err.value)
    # one window an attempt: the set's reply, then the resynchronisation of each retry
    # (HTTP: each reply is bound to its request, nothing to resynchronise)
    retry_wait = "reply" if sw.link.bound_replies else "resync"
    assert sw.waits == ["reply"] + [retry_wait] * RETRIES
    windows = {"reply": REPLY_TIMEOUT_S, "resync": RESYNC_TIMEOUTS * REPLY_TIMEOUT_S}
    assert sum(windows[w] for w in sw.waits) <= sw.worst_case_wait_s()


def test_persistent_late_replies_end_in_a_timeout_error_within_the_stated_worst_case(
        any_switch):
    model, sw = any_switch
    sw.get_sector()
    sw.waits.clear()
    # later than the reply window: every command times out; a resynchronisation succeeds
    # when the late replies ahead of the marker's are in before its window ends (a switch
    # that queues its answers, like the pty's, may push the marker's reply past it)
    model.faults.add("switch_late_reply", delay_s=1.5 * REPLY_TIMEOUT_S, times=1000)
    with pytest.raises(DeviceTimeoutError):
        sw.set_sector(1)
    failed = sw.counters["timeouts"] + sw.counters["resync_failures"]
    assert failed == RETRIES + 1  # exactly one failed window per attempt, then the error
    assert sw.counters["timeouts"] >= 1
    assert sw.counters["garbage"] == sw.counters["mismatches"] == 0
    # at most a resynchronisation and a command window an attempt (none before the first)
    assert len(sw.waits) <= 2 * (RETRIES + 1) - 1
    assert sw.sector is None
    assert worst_case_wait_s(REPLY_TIMEOUT_S, RETRIES) == pytest.approx(
        (RETRIES + 1) * (RESYNC_TIMEOUTS + 2) * REPLY_TIMEOUT_S)


def test_endless_garbage_raises_protocol_error(any_switch):
    model, sw = any_switch
    model.faults.add("switch_garbage", times=100)
    with pytest.raises(ProtocolError):
        sw.set_sector(1)


def test_readback_during_capture_returns_the_selected_sector(any_switch):
    model, sw = any_switch
    sw.set_sector(3, verify=False)
    sw.begin_readback()
    assert sw.end_readback() == 3


def test_reply_arriving_after_its_timeout_is_never_read_as_the_next_answer(any_switch):
    model, sw = any_switch
    sw.set_sector(0)  # port 1: a late "1" would pass for a set's acknowledgement
    model.faults.add("switch_late_reply", command="query", delay_s=1.5 * REPLY_TIMEOUT_S)
    assert sw.get_sector() == 0  # first query times out, its late "1" is dropped
    assert sw.counters["timeouts"] == 1
    if not sw.link.bound_replies:
        assert sw.counters["late_bytes"] > 0 and sw.counters["resyncs"] >= 1
    # the next commands read their own replies: no garbage, no mismatch, no retry
    sw.set_sector(5)
    assert sw.get_sector() == 5 and model.port == 6
    assert (sw.counters["garbage"], sw.counters["mismatches"], sw.counters["retries"]) == \
        (0, 0, 1)


def test_pipelined_set_after_a_lost_readback_is_abandoned_not_misread(any_switch):
    model, sw = any_switch
    sw.set_sector(0, verify=False)
    model.faults.add("switch_late_reply", command="query", delay_s=1.5 * REPLY_TIMEOUT_S)
    sw.begin_readback()
    sw.begin_set(4)
    with pytest.raises(DeviceTimeoutError):
        sw.end_readback()
    if sw.link.bound_replies:
        assert sw.end_set() == 4  # its own connection: its own answer
    else:
        with pytest.raises(DeviceTimeoutError, match="abandoned"):
            sw.end_set()  # its "1" may be behind the late "1": never read as either
    sw.set_sector(4)
    assert model.port == 5 and sw.get_sector() == 4


def test_vanished_switch_is_reopened_by_reconnect(any_switch):
    model, sw = any_switch
    sw.set_sector(2)
    model.faults.add("switch_unplug", command="set", replug_after_s=0.3)
    with pytest.raises(DeviceDisconnectedError):
        sw.set_sector(3)
    assert not model.plugged and sw.sector is None
    sw.reconnect(5.0)
    sw.set_sector(3)
    assert model.port == 4 and sw.get_sector() == 3
    assert sw.counters["reconnects"] == 1 and sw.counters["disconnects"] >= 1


def test_reconnect_gives_up_with_disconnected_error_when_the_switch_stays_away(any_switch):
    model, sw = any_switch
    model.unplug(None)
    with pytest.raises(DeviceDisconnectedError, match="did not come back"):
        sw.reconnect(0.3)


# --- addresses ------------------------------------------------------------------------------
def test_url_handler_shares_state_with_the_simulated_transceiver_switch():
    node = testbed.create_node(serial="SHARE1", name="share", scenario="noise")
    sw = SectorSwitch.open(node.switch_url)
    sw.set_sector(2)
    assert node.firmware.switch.selected_sector() == 2
    sw.close()


def test_url_handler_models_the_serial_line_time():
    testbed.create_node(serial="LINE1", name="line", scenario="noise")
    sw = SectorSwitch.open("sp8tsim://line", baudrate=9600, timeout_s=0.5)
    sw.get_sector()
    t0 = time.monotonic()
    sw.set_sector(1, verify=False)  # ":SP8T:STATE:2\r\n" + "1\r\n" = 18 bytes at 9600 Bd
    assert time.monotonic() - t0 >= 18 * 10 / 9600 * 0.9
    sw.close()


def test_unknown_switches_and_malformed_addresses_are_refused():
    with pytest.raises(DeviceNotFoundError, match="nosuch"):
        SectorSwitch.open("sp8tsim://nosuch")
    with pytest.raises(DeviceNotFoundError):
        SectorSwitch.open("/dev/ttyNOPE99")
    with pytest.raises(DeviceNotFoundError, match="Mini-Circuits"):
        SectorSwitch.open("mcl-sim:serial=NOPE")
    with pytest.raises(ConfigError, match="colour"):
        SectorSwitch.open("mcl-usb:colour=red")
    with pytest.raises(ConfigError, match="HOST"):
        SectorSwitch.open("telnet://")
    with pytest.raises(ConfigError, match="HOST"):
        SectorSwitch.open("http://127.0.0.1/path")


def test_pyserial_finds_the_url_handler_once_registered():
    testbed.create_node(serial="RAW1", name="raw", scenario="noise")
    register_url_handler()
    port = serial.serial_for_url("sp8tsim://raw?line=0", timeout=0.2)
    port.write(b"SN?\r\n")
    assert port.read_until(b"\n") == b"SN=RAW1\r\n"
    port.close()


def test_hid_switch_is_found_by_serial_and_the_kernel_driver_is_given_back():
    a = testbed.create_node(serial="HIDA", name="hida", scenario="noise")
    b = testbed.create_node(serial="HIDB", name="hidb", scenario="noise")
    hid = testbed.hid_backend()
    dev_b = hid.find(b.switch)
    with SectorSwitch.open("mcl-sim:serial=HIDB") as sw:
        assert not dev_b.kernel_driver_bound  # detached to claim the interface
        assert hid.find(a.switch).kernel_driver_bound  # the other unit was probed, given back
        sw.set_sector(6)
    assert b.switch.port == 7 and a.switch.port == 0
    assert dev_b.kernel_driver_bound and dev_b.open_handles == 0


def test_simulated_line_sends_pipelined_commands_one_after_the_other():
    baud = 9600  # slow line: the wire times dominate any scheduling delay
    node = testbed.create_node(serial="SWL01", name="line1", scenario="noise")
    port = serial.serial_for_url("sp8tsim://line1", baudrate=baud, timeout=1.0)
    set_cmd = b":SP8T:STATE:3\r\n"
    query = b":SP8T:STATE?\r\n"
    t0 = time.monotonic()
    port.write(set_cmd)
    port.write(query)  # written while the set is still on the wire
    ack, state = port.readline(), port.readline()
    elapsed_s = time.monotonic() - t0
    port.close()
    assert (ack, state) == (b"1\r\n", b"3\r\n")
    wire_s = 10.0 / baud  # one byte, 8N1
    # the set takes effect when its last byte has arrived, not when it was written
    set_at = node.switch.history[-1][0]
    assert set_at - t0 >= len(set_cmd.rstrip(b"\n")) * wire_s * 0.99
    # the query is sent after the set (one TX line) and is complete at its CR; its answer
    # then takes its own bytes on the RX line (the set's ack travelled meanwhile)
    query_sent_bytes = len(set_cmd) + len(query) - 1
    assert elapsed_s >= (query_sent_bytes + len(state)) * wire_s * 0.99


def test_lost_readback_reply_is_never_taken_from_the_pipelined_sets_acknowledgement(
        any_switch):
    model, sw = any_switch
    sw.set_sector(0, verify=False)  # port 1: the set's "1" would read as port 1 = sector 0
    model.faults.add("switch_no_reply", command="query")
    sw.begin_readback()
    sw.begin_set(3)
    with pytest.raises(DeviceTimeoutError):
        sw.end_readback()  # one reply, "1": the query's or the set's, so neither counts
    if sw.link.bound_replies:
        assert sw.end_set() == 3
    else:
        with pytest.raises(DeviceTimeoutError, match="abandoned"):
            sw.end_set()
    assert model.port == 4  # the set itself did happen
    sw.set_sector(3)
    assert sw.get_sector() == 3 and sw.counters["mismatches"] == 0
