"""The SP8T switch driver over a real pty, the sp8tsim:// URL handler and socket://."""

from __future__ import annotations

import socket
import threading
import time

import pytest
import serial

from sectormap.firmware_iface.base import ConfigError
from sectormap.firmware_iface.errors import (
    DeviceNotFoundError,
    DeviceTimeoutError,
    ProtocolError,
    SwitchStateError,
)
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.sim.faults import FaultPlan
from sectormap.firmware_iface.sim.protocol_sp8tsim import register_url_handler
from sectormap.firmware_iface.sim.switch_device import PtySwitch, SwitchModel
from sectormap.firmware_iface.switch import RESYNC_QUIET_TIMEOUTS, SectorSwitch

TIME_BOUND_S = 10
REPLY_TIMEOUT_S = 0.1


pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py


@pytest.fixture
def pty_switch():
    model = SwitchModel("SW123", faults=FaultPlan())
    with PtySwitch(model) as pty:
        sw = SectorSwitch.open(pty.port, timeout_s=REPLY_TIMEOUT_S, retries=2)
        yield model, sw
        sw.close()


@pytest.fixture(params=["pty", "url"])
def any_switch(request):
    if request.param == "pty":
        model = SwitchModel("SW123", faults=FaultPlan())
        pty = PtySwitch(model)
        sw = SectorSwitch.open(pty.port, timeout_s=REPLY_TIMEOUT_S, retries=2)
        yield model, sw
        sw.close()
        pty.close()
    else:
        node = testbed.create_node(serial="SW123", name="bench1", scenario="noise")
        sw = SectorSwitch.open("sp8tsim://bench1", timeout_s=REPLY_TIMEOUT_S, retries=2)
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


def test_mute_switch_raises_timeout_within_its_attempts_and_resync_drains(any_switch):
    model, sw = any_switch
    model.faults.add("switch_no_reply", times=100)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeoutError) as err:
        sw.set_sector(1)
    assert isinstance(err.value, TimeoutError)
    # each attempt waits one reply timeout; each resync (before a retry and after the last
    # attempt) drains the line until it was quiet for RESYNC_QUIET_TIMEOUTS timeouts
    attempts = sw.retries + 1
    bound_s = attempts * (1 + RESYNC_QUIET_TIMEOUTS) * REPLY_TIMEOUT_S + 0.5
    assert time.monotonic() - t0 < bound_s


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


def test_url_handler_shares_state_with_the_simulated_transceiver_switch():
    node = testbed.create_node(serial="SHARE1", name="share", scenario="noise")
    sw = SectorSwitch.open(node.switch_url)
    sw.set_sector(2)
    assert node.firmware.switch.selected_sector() == 2
    sw.close()


def test_url_handler_models_the_serial_line_time():
    testbed.create_node(serial="LINE1", name="line", scenario="noise")
    sw = SectorSwitch.open("sp8tsim://line", baudrate=9600, timeout_s=0.5)
    t0 = time.monotonic()
    sw.set_sector(1, verify=False)  # ":SP8T:STATE:2\r\n" + "1\r\n" = 18 bytes at 9600 Bd
    assert time.monotonic() - t0 >= 18 * 10 / 9600 * 0.9
    sw.close()


def test_unknown_sim_switch_and_missing_device_path_are_not_found():
    with pytest.raises(DeviceNotFoundError, match="nosuch"):
        SectorSwitch.open("sp8tsim://nosuch")
    with pytest.raises(DeviceNotFoundError):
        SectorSwitch.open("/dev/ttyNOPE99")


def test_pyserial_finds_the_url_handler_once_registered():
    testbed.create_node(serial="RAW1", name="raw", scenario="noise")
    register_url_handler()
    port = serial.serial_for_url("sp8tsim://raw?line=0", timeout=0.2)
    port.write(b"SN?\r\n")
    assert port.read_until(b"\n") == b"SN=RAW1\r\n"
    port.close()


def test_socket_url_works_like_an_ethernet_units_telnet_port():
    model = SwitchModel("ETH1", baudrate=None)
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(2.0)
    host, port = server.getsockname()

    def serve():
        conn, _ = server.accept()
        conn.settimeout(2.0)
        pending = b""
        with conn:
            while True:
                try:
                    chunk = conn.recv(1024)
                except OSError:
                    return
                if not chunk:
                    return
                pending += chunk
                while b"\n" in pending:
                    line, pending = pending.split(b"\n", 1)
                    reply = model.handle_line(line.rstrip(b"\r"))
                    if reply:
                        conn.sendall(reply)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    sw = SectorSwitch.open(f"socket://{host}:{port}", timeout_s=0.5)
    sw.set_sector(5)
    assert model.port == 6 and sw.serial_number() == "ETH1"
    sw.close()
    thread.join(2.0)
    server.close()
    assert not thread.is_alive()


# --- late replies and the line model --------------------------------------------------------
def test_reply_arriving_after_its_timeout_is_drained_not_read_as_the_next_answer(any_switch):
    model, sw = any_switch
    sw.set_sector(3)
    model.faults.add("switch_late_reply", command="query", delay_s=2 * REPLY_TIMEOUT_S)
    assert sw.get_sector() == 3  # first query times out, its late "4" comes during resync
    assert sw.counters["timeouts"] == 1 and sw.counters["late_bytes"] >= len(b"4\r\n")
    # the next commands read their own replies: no garbage, no mismatch, no retry
    sw.set_sector(0)  # a stale "4" read as this set's ack would be garbage
    assert sw.get_sector() == 0
    assert model.port == 1
    assert (sw.counters["garbage"], sw.counters["mismatches"], sw.counters["retries"]) == \
        (0, 0, 1)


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
