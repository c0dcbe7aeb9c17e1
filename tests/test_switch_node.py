"""Node sweeps with the switch on every transport (pty, sp8tsim://, socket://, telnet://,
http://, mcl-sim:), its faults, its sweep-level fault limit and its reconnect."""

from __future__ import annotations

import numpy as np
import pytest

from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.errors import DeviceTimeoutError, ProtocolError
from sectormap.firmware_iface.node import DEFAULT_SWITCH_FAULT_LIMIT, Node
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.sim.usb_device import PATTERN_SECTOR_STEP, PatternSynthesiser
from sectormap.firmware_iface.switch import RESYNC_TIMEOUTS

TIME_BOUND_S = 30  # a hang guard: no assertion below depends on how long anything takes
N = 256
M = 4
D = 1
RADIO = RadioConfig(sequence_length=N, periods=M, discard_periods=D)
SWITCH_TIMEOUT_S = 0.05
TRANSPORTS = ("pty", "sp8tsim", "socket", "telnet", "http", "hid")

pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py


def switch_address(sim, transport: str) -> str:
    if transport == "socket":
        return sim.switch_address("telnet").replace("telnet://", "socket://")
    return sim.switch_address(transport)


@pytest.fixture(params=TRANSPORTS)
def transport(request) -> str:
    return request.param


def open_node(transport: str, **node_kwargs):
    sim = testbed.create_node(serial="T0001", name="t1", synthesiser=PatternSynthesiser(),
                              frame_max_samples=512, switch_baudrate=None)
    node = Node.open(1, sim.radio_args, switch_address(sim, transport), capture_timeout_s=0.2,
                     control_timeout_s=0.1, switch_timeout_s=SWITCH_TIMEOUT_S,
                     reconnect_timeout_s=5.0, **node_kwargs)
    k = np.arange(N)
    node.configure(RADIO, 8000 * np.exp(-1j * np.pi * k * (k + 1) / N))
    waits: list[str] = []
    node.switch.on_wait = lambda kind, window_s: waits.append(kind)
    return sim, node, waits


def assert_sweep_truthful(captures):
    assert [c.sector for c in captures] == list(range(8))
    for c in captures:
        assert c.good, f"sector {c.sector} flags {c.flags!r}"
        # the tag says where the samples came from (the test pattern's Q code)
        assert int(c.samples[0, 1]) // PATTERN_SECTOR_STEP - 1 == c.sector


def test_sweep_is_truthful_over_every_transport(transport):
    sim, node, _ = open_node(transport)
    assert_sweep_truthful(node.sweep())
    assert_sweep_truthful(node.sweep())
    assert node.all_counters()["switch.sets"] == 16
    node.close()


@pytest.mark.parametrize("kind, command, counter", [
    ("switch_no_reply", "set", "timeouts"),
    ("switch_garbage", "set", "garbage"),
    ("switch_no_reply", "query", "timeouts"),
])
def test_switch_fault_is_survived_over_every_transport(transport, kind, command, counter):
    sim, node, _ = open_node(transport)
    fault = sim.faults.add(kind, command=command, after=3)
    assert_sweep_truthful(node.sweep())
    assert fault.fired == 1 and node.switch.counters[counter] == 1
    node.close()


def test_persistent_late_replies_end_the_sweep_with_a_timeout_error_at_the_fault_limit(
        transport):
    sim, node, waits = open_node(transport)
    node.sweep()
    waits.clear()
    sim.faults.add("switch_late_reply", delay_s=3 * SWITCH_TIMEOUT_S, times=10_000)
    with pytest.raises(DeviceTimeoutError):
        node.sweep()
    counters = node.switch.counters
    failed = counters["timeouts"] + counters["resync_failures"]
    # the sweep's failed windows stop at the limit; every wait is one window at most
    # (reply: the timeout, resync: RESYNC_TIMEOUTS timeouts) and at most one successful
    # resynchronisation comes between two failed windows
    assert failed == DEFAULT_SWITCH_FAULT_LIMIT
    assert len(waits) <= 2 * DEFAULT_SWITCH_FAULT_LIMIT - 1
    windows = {"reply": SWITCH_TIMEOUT_S, "resync": RESYNC_TIMEOUTS * SWITCH_TIMEOUT_S}
    stated_s = (2 * DEFAULT_SWITCH_FAULT_LIMIT - 1) * RESYNC_TIMEOUTS * SWITCH_TIMEOUT_S
    assert sum(windows[w] for w in waits) <= stated_s
    node.close()


def test_a_switch_whose_readback_never_answers_ends_the_sweep_at_the_fault_limit(transport):
    sim, node, _ = open_node(transport)
    sim.faults.add("switch_no_reply", command="query", times=10_000)
    with pytest.raises(DeviceTimeoutError, match="limit of 4"):
        node.sweep()  # before: 8 sectors x 3 unverified captures, delivered, no error
    counters = node.switch.counters
    assert counters["timeouts"] + counters["resync_failures"] == DEFAULT_SWITCH_FAULT_LIMIT
    node.close()


def test_endless_garbage_ends_the_sweep_with_a_protocol_error(transport):
    sim, node, _ = open_node(transport)
    node.sweep()
    sim.faults.add("switch_garbage", times=10_000)
    with pytest.raises(ProtocolError):
        node.sweep()
    node.close()


def test_pipelined_set_that_is_never_acknowledged_falls_back_over_every_transport(transport):
    sim, node, _ = open_node(transport)
    sim.faults.add("switch_no_reply", command="set", after=2)  # the set of sector 2
    assert_sweep_truthful(node.sweep())
    assert node.counters["pipeline_fallbacks"] == 1
    assert node.switch.pending_set is None


def test_vanished_switch_is_reconnected_and_the_sweep_recovers(transport):
    sim, node, _ = open_node(transport)
    fault = sim.faults.add("switch_unplug", command="set", after=3, replug_after_s=0.2)
    caps = node.sweep()
    assert fault.fired == 1
    assert_sweep_truthful(caps)
    assert node.counters["switch_reconnects"] == 1
    assert node.switch.counters["reconnects"] == 1
    assert_sweep_truthful(node.sweep())
    node.close()
