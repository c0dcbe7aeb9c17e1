"""Node.sweep through the simulated transceiver (pyusb) and switch (sp8tsim://), with faults."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
import sigmf

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import BAD_CAPTURE_FLAGS, CaptureFlags, ConfigError, RadioConfig
from sectormap.firmware_iface.errors import CommandFailedError, DeviceTimeoutError, SwitchStateError
from sectormap.firmware_iface.node import Node
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.sim.switch_device import PtySwitch
from sectormap.firmware_iface.sim.usb_device import PATTERN_SECTOR_STEP, PatternSynthesiser

TIME_BOUND_S = 30  # a hang guard: no assertion below depends on how long anything takes
N = 256
M = 4
D = 1
RADIO = RadioConfig(sequence_length=N, periods=M, discard_periods=D)


pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py


def sequence() -> np.ndarray:
    k = np.arange(N)
    return 8000 * np.exp(-1j * np.pi * k * (k + 1) / N)


def open_node(fmt="ci16", verify="during", baud=None, radio=RADIO, **node_kwargs):
    sim = testbed.create_node(serial="N0001", name="n1", synthesiser=PatternSynthesiser(),
                              frame_max_samples=512, switch_baudrate=baud)
    node = Node.open(1, sim.radio_args, sim.switch_url, fmt=fmt, verify=verify,
                     capture_timeout_s=0.2, control_timeout_s=0.1, switch_timeout_s=0.05,
                     reconnect_timeout_s=2.0, **node_kwargs)
    node.configure(radio, sequence())
    return sim, node


def data_sector(capture) -> int:
    """The sector the samples really came from (the test pattern's Q code)."""
    q0 = int(capture.samples[0, 1])
    if capture.format == "ci32":
        q0 = (q0 - sum(range(D, D + M))) // M
    return q0 // PATTERN_SECTOR_STEP - 1


def assert_sweep_truthful(captures, sweep_id):
    assert [c.sector for c in captures] == list(range(8))
    for c in captures:
        assert c.node_id == 1 and c.sweep_id == sweep_id
        assert c.good, f"sector {c.sector} flags {c.flags!r}"
        assert data_sector(c) == c.sector  # the tag says where the samples came from


def test_sweep_returns_eight_tagged_good_captures_and_counts_sweeps():
    sim, node = open_node()
    first = node.sweep()
    second = node.sweep()
    assert_sweep_truthful(first, 0)
    assert_sweep_truthful(second, 1)
    assert all(c.samples.shape == ((M + D) * N, 2) for c in first)
    assert first[0].capture_id != second[0].capture_id
    assert second[0].sample_offset > first[7].sample_offset  # device sample clock runs on
    assert node.counters["sweeps"] == 2 and node.counters["retries"] == 0


def test_accumulated_sweep_delivers_ci32_sums():
    sim, node = open_node(fmt="ci32")
    caps = node.sweep()
    assert_sweep_truthful(caps, 0)
    assert all(c.format == "ci32" and c.flags & CaptureFlags.ACCUMULATED for c in caps)
    assert caps[0].samples.shape == (N, 2)


def test_sweep_before_configure_is_a_config_error():
    sim = testbed.create_node(serial="N0002", name="n2", scenario="noise")
    node = Node.open(1, sim.radio_args, sim.switch_url)
    with pytest.raises(ConfigError, match="configure"):
        node.sweep()


@pytest.mark.parametrize("kind, kwargs, counter", [
    ("control_timeout", dict(request="CAPTURE_TRIGGER", after=2), "timeouts"),
    ("stall", dict(request="CAPTURE_ARM", after=3, errno=p.ERRNO_BY_NAME["EBUSY"]),
     "device_errors"),
    ("bulk_timeout", dict(after=4), "bad_captures"),  # mid-capture: SHORT_READ
    ("short_read", dict(after=5), "bad_captures"),
    ("crc_error", dict(after=6), "bad_captures"),
    ("sequence_gap", dict(after=7), "bad_captures"),
    ("overflow", dict(after=2), "bad_captures"),
    ("unplug", dict(request="CAPTURE_TRIGGER", after=3, replug_after_s=0.05), "reconnects"),
    ("bulk_unplug", dict(after=8, replug_after_s=0.05), "reconnects"),
])
def test_transceiver_fault_ends_in_a_recovered_sweep_with_the_fault_counted(kind, kwargs,
                                                                           counter):
    sim, node = open_node()
    fault = sim.faults.add(kind, **kwargs)
    caps = node.sweep()
    assert fault.fired == 1
    assert_sweep_truthful(caps, 0)
    assert node.counters[counter] >= 1 and node.counters["retries"] == 1
    assert sum(bool(c.flags & CaptureFlags.RETRIED) for c in caps) == 1


@pytest.mark.parametrize("kind, command, counter", [
    ("switch_no_reply", "set", "timeouts"),
    ("switch_garbage", "set", "garbage"),
])
def test_switch_line_fault_is_resynced_and_the_sweep_recovers(kind, command, counter):
    sim, node = open_node()
    sim.faults.add(kind, command=command, after=3)
    caps = node.sweep()
    assert_sweep_truthful(caps, 0)
    assert node.switch.counters[counter] == 1


def test_lost_readback_reply_redoes_the_capture():
    sim, node = open_node()
    sim.faults.add("switch_no_reply", command="query", after=2)
    caps = node.sweep()
    assert_sweep_truthful(caps, 0)
    assert node.counters["bad_captures"] == 1 and caps[2].flags & CaptureFlags.RETRIED


@pytest.mark.parametrize("verify", ["during", "before"])
def test_switch_ending_in_the_wrong_state_never_yields_a_wrongly_tagged_capture(verify):
    sim, node = open_node(verify=verify)
    fault = sim.faults.add("switch_wrong_state", command="set", after=4, port=1)
    caps = node.sweep()
    assert fault.fired == 1
    assert_sweep_truthful(caps, 0)


def test_switch_stuck_on_the_wrong_port_raises_switch_state_error():
    sim, node = open_node()
    sim.faults.add("switch_wrong_state", command="set", after=2, port=1, times=100)
    with pytest.raises(SwitchStateError, match="sector 2"):
        node.sweep()


def test_capture_still_bad_after_the_last_retry_is_delivered_flagged_not_dropped():
    sim, node = open_node(retries=1)
    sim.faults.add("crc_error", after=5, times=2)  # sector 1: both attempts hit
    caps = node.sweep()
    assert len(caps) == 8 and [c.sector for c in caps] == list(range(8))
    assert caps[1].flags & CaptureFlags.CRC_ERROR and not caps[1].good
    assert all(c.good for i, c in enumerate(caps) if i != 1)
    assert node.counters["delivered_bad"] == 1


def test_unverified_switch_mode_never_yields_good_captures():
    sim, node = open_node(verify="none")
    caps = node.sweep()
    assert all(c.flags & CaptureFlags.SECTOR_UNVERIFIED and not c.good for c in caps)
    assert not any(c.flags & BAD_CAPTURE_FLAGS for c in caps)


def test_persistent_control_timeouts_end_in_a_timeout_error_after_the_last_retry():
    sim, node = open_node(retries=2)
    fault = sim.faults.add("control_timeout", request="CAPTURE_TRIGGER", times=100)
    triggers = []
    node.transceiver.on_transfer = lambda kind, name, ms: (
        triggers.append(ms) if name == "CAPTURE_TRIGGER" else None)
    with pytest.raises(DeviceTimeoutError):
        node.sweep()
    # the first sector's trigger, tried 1 + retries times, each bounded by the node's
    # control_timeout_s (0.1 s) as its libusb timeout: then the error, not another try
    assert triggers == [100, 100, 100] and fault.fired == 3
    assert node.counters["timeouts"] == 3 and node.counters["retries"] == 2


def test_permanent_device_errno_is_raised_at_once():
    sim, node = open_node()
    sim.faults.add("stall", request="CAPTURE_ARM", errno=p.ERRNO_BY_NAME["EINVAL"])
    with pytest.raises(CommandFailedError) as err:
        node.sweep()
    assert err.value.errno == 22 and node.counters["retries"] == 0


def test_realistic_serial_line_still_sweeps_with_read_back():
    sim, node = open_node(baud=115200)
    t0 = time.perf_counter()
    caps = node.sweep()
    assert_sweep_truthful(caps, 0)
    # set + read-back of 8 sectors at 115200 Bd: at least 8 * 18 bytes on the line
    assert time.perf_counter() - t0 >= 8 * 18 * 10 / 115200


def test_counters_cover_node_transceiver_and_switch():
    sim, node = open_node()
    node.sweep()
    counters = node.all_counters()
    assert counters["node.captures"] == 8
    assert counters["usb.captures"] == 8
    assert counters["switch.sets"] == 8


def test_node_sweeps_through_a_real_pty_switch():
    sim = testbed.create_node(serial="PTY01", name="pty1", synthesiser=PatternSynthesiser(),
                              switch_baudrate=None)
    with PtySwitch(sim.switch) as pty:
        node = Node.open(1, sim.radio_args, pty.port, switch_timeout_s=0.1)
        node.configure(RADIO, sequence())
        caps = node.sweep()
        node.close()
    assert_sweep_truthful(caps, 0)


@pytest.mark.parametrize("pipeline, line_model", [(True, True), (True, False),
                                                  (False, True)])
def test_switch_never_moves_during_a_captures_air_time(pipeline, line_model):
    # The simulated capture starts up to one period after the trigger (like the device),
    # and without a line model a set takes effect the moment it is written: a pipelined set
    # sent before air time + one period would land inside a capture window.
    # periods of 16 ms (N = 16384 at 1 Msps), two a dwell: the start latency (up to one
    # period) is well above the host's own scheduling delay after a trigger (a few ms)
    slow = replace(RADIO, sample_rate_hz=1e6, bandwidth_hz=1e6, sequence_length=64 * N,
                   periods=2, discard_periods=0)
    sim = testbed.create_node(serial="N0001", name="n1", synthesiser=PatternSynthesiser(),
                              frame_max_samples=512, switch_baudrate=None)
    node = Node.open(1, sim.radio_args, sim.switch_url + ("" if line_model else "?line=0"),
                     pipeline=pipeline, capture_timeout_s=0.2, control_timeout_s=0.1,
                     switch_timeout_s=0.05)
    k = np.arange(slow.sequence_length)
    node.configure(slow, 8000 * np.exp(-1j * np.pi * k * (k + 1) / slow.sequence_length))
    node.sweep()
    node.sweep()
    windows = [(start, end) for start, end, _, _ in sim.firmware.capture_log]
    switch_times = [t for t, _ in sim.switch.history]
    assert len(windows) == 16 and len(switch_times) == 16
    for t in switch_times:
        assert not any(start < t < end for start, end in windows), \
            "the antenna changed while a capture was on air"


def test_pipelined_set_that_is_never_acknowledged_falls_back_to_a_plain_set():
    sim, node = open_node()
    sim.faults.add("switch_no_reply", command="set", after=2)  # the set of sector 2 (pipelined)
    caps = node.sweep()
    assert_sweep_truthful(caps, 0)
    assert node.counters["pipeline_fallbacks"] == 1
    assert node.switch.pending_set is None  # the sweep left no acknowledgement unread


@pytest.mark.parametrize("kind, params, unknown_offset", [
    ("crc_error", {}, False),  # the header parsed: its offset is kept
    ("short_read", {"keep_fraction": 0.0001}, True),  # no header at all: offset unknown
])
def test_sector_bad_on_every_attempt_is_recorded_and_the_recording_reads_back(
        tmp_path, kind, params, unknown_offset):
    from sectormap.tools.record.reader import RecordingReader
    from sectormap.tools.record.writer import SessionRecorder
    sim, node = open_node(fmt="ci32")
    sim.faults.add(kind, after=2, times=node.retries + 1, **params)  # sector 2, every attempt
    caps = node.sweep()
    bad = caps[2]
    assert not bad.good and node.counters["delivered_bad"] == 1
    assert (bad.sample_offset == -1) == unknown_offset
    assert all(c.good and c.sample_offset >= 0 for i, c in enumerate(caps) if i != 2)
    with SessionRecorder(tmp_path / "rec", radio=RADIO) as rec:
        rec.write_sweep(caps)
    reader = RecordingReader(tmp_path / "rec")
    (sweep,) = reader.sweeps()
    assert [(c.sector, c.sample_offset, int(c.flags)) for c in sweep.captures] == \
        [(c.sector, c.sample_offset, int(c.flags)) for c in caps]
    meta = json.loads((tmp_path / "rec" / "node1-000.sigmf-meta").read_text())
    assert ("core:global_index" in meta["captures"][2]) != unknown_offset
    sigmf.fromfile(str(tmp_path / "rec" / "node1-000.sigmf-meta"))  # valid SigMF


def test_node_open_with_a_bad_option_releases_transceiver_and_switch():
    sim = testbed.create_node(serial="N0002", name="n2", synthesiser=PatternSynthesiser(),
                              switch_baudrate=None)
    with pytest.raises(ConfigError, match="format") as err:
        Node.open(1, sim.radio_args, sim.switch_url, fmt="cf32")
    assert err.value.__traceback__ is not None  # frames alive: nothing freed by chance
    assert sim.firmware.open_handles == 0
    node = Node.open(1, sim.radio_args, sim.switch_url)  # claimable again: not leaked
    node.close()


@pytest.mark.parametrize("frame", [0, 1, 2])  # a capture is 3 frames: first, middle, last
def test_one_lost_frame_costs_one_retry_wherever_it_falls_in_the_capture(frame):
    sim, node = open_node()
    assert -(-(M + D) * N // 512) == 3
    fault = sim.faults.add("sequence_gap", after=frame)
    caps = node.sweep()
    assert fault.fired == 1
    assert_sweep_truthful(caps, 0)
    assert node.counters["retries"] == 1  # the retry is not blamed for the lost frame
    assert node.transceiver.counters["seq_gaps"] == 1  # counted once, where it happened
    assert [c.flags for c in caps if c.flags] == [CaptureFlags.RETRIED]


def test_a_recording_keeps_the_settings_the_radio_applied(tmp_path):
    from sectormap.tools.record.reader import RecordingReader
    from sectormap.tools.record.writer import SessionRecorder
    sim = testbed.create_node(serial="N0001", name="n1", synthesiser=PatternSynthesiser(),
                              frame_max_samples=512)
    sim.firmware.lo_step_hz = 11.0  # the carrier is coerced 2 Hz low
    node = Node.open(1, sim.radio_args, sim.switch_url, capture_timeout_s=0.2,
                     control_timeout_s=0.1, switch_timeout_s=0.05)
    node.configure(RADIO, sequence())
    assert node.radio.carrier_hz == sim.firmware.radio.carrier_hz != RADIO.carrier_hz
    with SessionRecorder(tmp_path / "rec", radio=RADIO, node_radios={1: node.radio}) as rec:
        rec.write_sweep(node.sweep())
    reader = RecordingReader(tmp_path / "rec")
    assert reader.global_info["sectormap:radio"]["carrier_hz"] == node.radio.carrier_hz
    node.close()
