"""The pyusb transceiver driver against the simulated firmware, through real pyusb calls."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
import usb.core

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import CaptureFlags, ConfigError, RadioConfig
from sectormap.firmware_iface.devices import find_devices
from sectormap.firmware_iface.errors import (
    CommandFailedError,
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    VersionMismatchError,
)
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.sim.usb_device import PATTERN_SECTOR_STEP, PatternSynthesiser
from sectormap.firmware_iface.transceiver import Transceiver

TIME_BOUND_S = 30  # a hang guard: no assertion below depends on how long anything takes
N = 256  # short sequence: fast tests
M = 8
D = 1


pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py


def sequence(n: int = N) -> np.ndarray:
    """A Zadoff-Chu period (root 1) as int16 I/Q codes ``[n, 2]``, uploaded exactly."""
    k = np.arange(n)
    zc = 8000 * np.exp(-1j * np.pi * k * (k + 1) / n)
    return np.rint(np.stack([zc.real, zc.imag], axis=-1)).astype(np.int16)


class Transfers:
    """What the driver handed to pyusb, in order: ``(kind, name, timeout_ms)``
    (``Transceiver.on_transfer``)."""

    def __init__(self, trx: Transceiver) -> None:
        self.log: list[tuple[str, str, int]] = []
        trx.on_transfer = lambda kind, name, ms: self.log.append((kind, name, ms))

    def timeouts_ms(self, kind: str, name: str | None = None) -> list[int]:
        return [ms for k, n, ms in self.log if k == kind and (name is None or n == name)]


class SteppedClock:
    """The host's monotonic clock plus an offset a test can jump (``Transceiver.clock``):
    "the host was busy past the deadline" as an event, not as a wait."""

    def __init__(self) -> None:
        self.offset_s = 0.0

    def __call__(self) -> float:
        return time.monotonic() + self.offset_s


def make(serial="T0001", frame_max_samples=512, radio=None, uptime_s=0.0, **kwargs):
    node = testbed.create_node(serial=serial, name=serial, synthesiser=PatternSynthesiser(),
                               frame_max_samples=frame_max_samples, switch_baudrate=None,
                               **kwargs)
    node.firmware.age_clock(uptime_s)
    trx = Transceiver.open(node.radio_args, control_timeout_s=0.2)
    trx.configure(radio or RadioConfig(sequence_length=N, periods=M, discard_periods=D))
    trx.upload_sequence(sequence())
    node.switch.handle_line(b":SP8T:STATE:4")  # RF port 4 = sector 3
    return node, trx


def test_open_by_sim_args_reads_serial_api_and_firmware_versions():
    node, trx = make()
    assert trx.serial == "T0001"
    assert trx.identity.api_version == p.API_VERSION
    assert trx.identity.firmware_version == "1.0.0"
    assert trx.identity.can_accumulate
    assert trx.identity.full_scale == 32767
    trx.close()


def test_sim_device_is_found_by_plain_pyusb_find_with_vid_pid_and_serial():
    testbed.create_node(serial="T0002", name="T0002", scenario="noise")
    dev = usb.core.find(backend=testbed.usb_backend(), idVendor=p.USB_VENDOR_ID,
                        idProduct=p.USB_PRODUCT_ID)
    assert dev is not None and dev.serial_number == "T0002"
    assert dev.bcdDevice == p.API_VERSION
    assert dev.product == "sectormap transceiver"


def test_missing_serial_on_the_real_usb_bus_is_device_not_found():
    with pytest.raises(DeviceNotFoundError, match="NOPE"):
        Transceiver.open("usb:serial=NOPE")


def test_malformed_args_are_config_errors_naming_the_bad_part():
    with pytest.raises(ConfigError, match="flavour"):
        Transceiver.open("usb:flavour=x")
    with pytest.raises(ConfigError, match="'pcie'"):
        Transceiver.open("pcie:serial=1")


def test_incompatible_api_version_is_refused_naming_both_versions():
    node = testbed.create_node(serial="OLD1", name="OLD1", scenario="noise", api_version=0x0200)
    with pytest.raises(VersionMismatchError) as err:
        Transceiver.open(node.radio_args)
    assert "2.0" in str(err.value) and "1.0" in str(err.value) and "OLD1" in str(err.value)


def test_second_open_of_a_claimed_device_is_busy():
    node, trx = make()
    with pytest.raises(DeviceBusyError):
        Transceiver.open(node.radio_args)
    trx.close()
    Transceiver.open(node.radio_args).close()  # free again after close


def test_settings_reach_the_device_and_are_read_back():
    radio = RadioConfig(carrier_hz=2.4e9, sample_rate_hz=50e6, bandwidth_hz=40e6,
                        tx_power_dbm=3.0, rx_gain_db=22.0, sequence_length=N)
    node, trx = make(radio=radio)
    fw = node.firmware.radio
    assert (fw.carrier_hz, fw.sample_rate_hz, fw.bandwidth_hz, fw.tx_power_dbm,
            fw.rx_gain_db, fw.sequence_length) == (2.4e9, 50e6, 40e6, 3.0, 22.0, N)


def test_out_of_range_setting_is_a_config_error_naming_field_value_and_device_range():
    node, trx = make()
    with pytest.raises(ConfigError) as err:
        trx.configure(RadioConfig(carrier_hz=9e9, sequence_length=N))
    assert err.value.key == "radio.carrier_hz" and err.value.value == 9e9
    message = str(err.value)
    assert "radio.carrier_hz" in message and "9e+09" in message
    assert "7e+07..6e+09 Hz" in message  # the simulated radio's carrier range (GET_LIMITS)
    stall = err.value.__cause__  # the device's refusal, with its errno, from pyusb's error
    assert isinstance(stall, CommandFailedError)
    assert stall.errno == p.ERRNO_BY_NAME["ERANGE"] and "SET_CARRIER" in str(stall)
    assert isinstance(stall.__cause__, usb.core.USBError)
    assert trx.counters["stalls"] == 1


def test_out_of_range_sample_rate_names_the_rate_limit():
    node, trx = make()
    with pytest.raises(ConfigError, match=r"radio.sample_rate_hz = 2e\+08 Hz .*"
                                          r"1e\+06\.\.1\.25e\+08 Hz"):
        trx.configure(RadioConfig(sample_rate_hz=200e6, bandwidth_hz=100e6, sequence_length=N))


def test_out_of_range_setting_without_get_limits_still_names_the_field():
    node, trx = make()
    node.faults.add("stall", request="GET_LIMITS", errno=p.ERRNO_BY_NAME["EOPNOTSUPP"])
    with pytest.raises(ConfigError, match="radio.rx_gain_db = 99 dB .*does not report it"):
        trx.configure(RadioConfig(rx_gain_db=99.0, sequence_length=N))


def test_raw_capture_carries_the_uploaded_sequence_and_the_switched_sector_in_order():
    node, trx = make()
    raw = trx.capture(3, periods=M, discard=D, fmt="ci16")
    assert raw.flags == CaptureFlags.NONE
    assert raw.samples.shape == ((M + D) * N, 2) and raw.samples.dtype == np.int16
    seq_i = sequence()[:, 0]
    np.testing.assert_array_equal(raw.samples[:, 0], np.tile(seq_i, M + D))
    period_tags = raw.samples[::N, 1] - PATTERN_SECTOR_STEP * (3 + 1)
    np.testing.assert_array_equal(period_tags, np.arange(M + D))
    assert trx.counters["frames"] == -(-(M + D) * N // 512)  # several frames, none lost


def test_accumulated_capture_is_the_sum_of_kept_periods_with_far_less_usb_traffic():
    node, trx = make()
    trx.capture(3, periods=M, discard=D, fmt="ci16")
    raw_bytes = trx.counters["bytes"]
    acc = trx.capture(3, periods=M, discard=D, fmt="ci32")
    acc_bytes = trx.counters["bytes"] - raw_bytes
    assert acc.flags == CaptureFlags.ACCUMULATED
    assert acc.samples.shape == (N, 2) and acc.samples.dtype == np.int32
    seq_i = sequence()[:, 0].astype(np.int64)
    np.testing.assert_array_equal(acc.samples[:, 0], M * seq_i)
    expected_q = sum(PATTERN_SECTOR_STEP * 4 + m for m in range(D, D + M))
    assert np.all(acc.samples[:, 1] == expected_q)
    # payload shrinks by (M + D) periods of 4 B -> one period of 8 B
    assert acc_bytes - (40 + 4) == N * 8
    assert raw_bytes > 4 * acc_bytes


def test_capture_without_sequence_is_refused_before_touching_the_device():
    node = testbed.create_node(serial="T0003", name="T0003", scenario="noise")
    trx = Transceiver.open(node.radio_args)
    with pytest.raises(ConfigError, match="upload_sequence"):
        trx.capture(0)


def test_sequence_too_loud_for_int16_is_a_config_error_naming_the_peak():
    node, trx = make()
    with pytest.raises(ConfigError, match="40000"):
        trx.upload_sequence(np.full((N, 2), 40000, dtype=np.int32))


def test_complex_sequence_of_any_scale_is_uploaded_6_db_below_full_scale():
    node, trx = make()
    k = np.arange(N)
    trx.upload_sequence(1e-3 * np.exp(-1j * np.pi * k * (k + 1) / N))
    peak = np.max(np.abs(np.stack([node.firmware.tx_period.real,
                                   node.firmware.tx_period.imag])))
    assert abs(20 * np.log10(peak / 32767) - (-6.02)) < 0.01  # dBFS


def test_control_timeout_is_a_timeout_error_after_one_request_with_its_bound():
    node, trx = make()
    fault = node.faults.add("control_timeout", request="CAPTURE_TRIGGER")
    trx.arm(3, periods=M, discard=D)
    transfers = Transfers(trx)
    with pytest.raises(DeviceTimeoutError) as err:
        trx.trigger()
    assert isinstance(err.value, TimeoutError)
    assert isinstance(err.value.__cause__, usb.core.USBTimeoutError)
    assert fault.fired == 1
    # one request, given control_timeout_s = 0.2 s as its libusb timeout (the simulated
    # device, like a real one, lets that expire), and not retried
    assert transfers.log == [("control", "CAPTURE_TRIGGER", 200)]
    assert trx.counters["control_timeouts"] == 1


def test_bulk_timeout_with_no_frame_raises_after_one_read_within_the_capture_timeout():
    node, trx = make(frame_max_samples=4096)  # one frame a capture
    fault = node.faults.add("bulk_timeout")
    transfers = Transfers(trx)
    with pytest.raises(DeviceTimeoutError, match="no frame"):
        trx.capture(3, periods=M, discard=D, timeout_s=0.1)
    assert fault.fired == 1
    reads = transfers.timeouts_ms("bulk")
    assert len(reads) == 1 and reads[0] <= 100  # the capture's 0.1 s, not more, not again
    assert "CAPTURE_ABORT" in [n for k, n, _ in transfers.log if k == "control"]
    assert trx.counters["bulk_timeouts"] == 1
    good = trx.capture(3, periods=M, discard=D)  # the device was told to abort: clean again
    assert good.flags == CaptureFlags.NONE


def _long_capture_node():
    """901 periods of 1024 samples at 1 Msps: 0.92 s on air."""
    long_n = 4 * N
    radio = RadioConfig(sample_rate_hz=1e6, bandwidth_hz=1e6, sequence_length=long_n,
                        periods=900)
    node, trx = make(radio=radio)
    trx.upload_sequence(sequence(long_n))
    return node, trx


def test_timeout_shorter_than_the_air_time_is_honoured():
    node, trx = _long_capture_node()
    transfers = Transfers(trx)
    with pytest.raises(DeviceTimeoutError):  # the accumulated frame comes after 0.92 s
        trx.capture(3, periods=900, discard=1, fmt="ci32", timeout_s=0.02)
    start_s, end_s, _, n_periods = node.firmware.capture_log[-1]
    assert n_periods == 901 and end_s - start_s == pytest.approx(901 * 4 * N / 1e6)
    # every read was bounded by the caller's 20 ms, not stretched to the air time
    reads = transfers.timeouts_ms("bulk")
    assert reads and all(ms <= 20 for ms in reads)
    assert trx.counters["frames"] == 0


def test_capture_whose_deadline_passes_mid_stream_returns_the_frames_so_far_flagged():
    node, trx = _long_capture_node()
    clock = SteppedClock()
    trx.clock = clock
    transfers = Transfers(trx)

    def busy_after_five_frames(kind, name, ms):
        transfers.log.append((kind, name, ms))
        if len(transfers.timeouts_ms("bulk")) == 6:
            clock.offset_s += 3600.0  # the host was busy: the capture's deadline has passed
    trx.on_transfer = busy_after_five_frames
    # 60 s only bounds the wait for the simulator's sample synthesis (a hang guard)
    raw = trx.capture(3, periods=900, discard=1, fmt="ci16", timeout_s=60.0)
    reads = transfers.timeouts_ms("bulk")
    assert len(reads) == 6  # five frames, the sixth read under way, then no more
    assert trx.counters["frames"] == 6
    assert raw.flags & CaptureFlags.SHORT_READ  # the frames captured so far, flagged
    assert trx.counters["incomplete_captures"] == 1
    got = 6 * 512  # frame_max_samples
    assert np.all(raw.samples[got:] == 0) and np.any(raw.samples[:got] != 0)
    seq_i = sequence(4 * N)[:, 0]
    np.testing.assert_array_equal(raw.samples[:got, 0], np.tile(seq_i, 3)[:got])
    assert transfers.log[-1][:2] == ("control", "CAPTURE_ABORT")  # the device was told


def test_stall_with_busy_errno_raises_command_failed_with_that_errno():
    node, trx = make()
    node.faults.add("stall", request="CAPTURE_ARM", errno=p.ERRNO_BY_NAME["EBUSY"])
    with pytest.raises(CommandFailedError) as err:
        trx.arm(3, periods=M, discard=D)
    assert err.value.errno == 16 and "CAPTURE_ARM" in str(err.value)


@pytest.mark.parametrize("kind, flag, counter", [
    ("short_read", CaptureFlags.SHORT_READ, "short_reads"),
    ("crc_error", CaptureFlags.CRC_ERROR, "crc_errors"),
    ("sequence_gap", CaptureFlags.SEQUENCE_GAP, "seq_gaps"),
])
def test_damaged_frame_is_flagged_and_counted_not_raised(kind, flag, counter):
    node, trx = make()
    fault = node.faults.add(kind, after=1)  # the second frame of the capture
    raw = trx.capture(3, periods=M, discard=D, timeout_s=5.0)  # 5 s: a hang guard
    assert fault.fired == 1
    assert raw.flags & flag
    assert trx.counters[counter] == 1
    if kind != "sequence_gap":
        assert raw.flags & (CaptureFlags.SHORT_READ | flag)
    # the samples of the damaged frame are missing (zero), never garbage
    assert np.all(raw.samples[512:1024] == 0)
    assert trx.capture(3, periods=M, discard=D).flags == CaptureFlags.NONE


def test_device_overflow_is_flagged_and_counted():
    node, trx = make()
    node.faults.add("overflow")
    raw = trx.capture(3, periods=M, discard=D)
    assert raw.flags & CaptureFlags.OVERFLOW
    assert trx.counters["overflows"] >= 1


def test_unplug_raises_disconnected_and_reconnect_restores_settings_and_sequence():
    radio = RadioConfig(carrier_hz=2.4e9, sequence_length=N)
    node, trx = make(radio=radio)
    node.faults.add("unplug", request="CAPTURE_TRIGGER", replug_after_s=0.05)
    old_address = node.firmware.address
    trx.arm(3, periods=M, discard=D)
    with pytest.raises(DeviceDisconnectedError):
        trx.trigger()
    trx.reconnect(timeout_s=20.0)  # it comes back after 0.05 s; 20 s is a hang guard
    assert node.firmware.address != old_address
    assert node.firmware.radio.carrier_hz == 2.4e9  # re-applied after the power cycle
    raw = trx.capture(3, periods=M, discard=D)
    seq_i = sequence()[:, 0]
    np.testing.assert_array_equal(raw.samples[:N, 0], seq_i)  # sequence re-uploaded
    assert trx.counters["reconnects"] == 1 and trx.counters["disconnects"] == 1


def test_reconnect_gives_up_with_disconnected_error_when_the_device_stays_away():
    node, trx = make()
    node.faults.add("unplug", request="CAPTURE_TRIGGER", replug_after_s=None)
    trx.arm(3, periods=M, discard=D)
    with pytest.raises(DeviceDisconnectedError):
        trx.trigger()
    clock = SteppedClock()

    def hour_later():  # the deadline is set on the first reading; then an hour goes by
        now = clock()
        clock.offset_s = 3600.0
        return now
    trx.clock = hour_later
    with pytest.raises(DeviceDisconnectedError, match="did not reappear within 5.00 s"):
        trx.reconnect(timeout_s=5.0)
    assert not node.firmware.plugged


def test_status_reports_device_counters():
    node, trx = make()
    trx.capture(3, periods=M, discard=D)
    status = trx.status()
    assert status["captures"] == 1
    assert status["frames_sent"] == trx.counters["frames"]
    assert status["last_errno"] == 0


# --- sim: args are never silently ignored ------------------------------------------------
def test_sim_args_conflicting_with_an_existing_node_are_a_config_error_naming_them():
    testbed.create_node(node=1, scenario="noise")  # node1: the "noise" scenario, pair 0
    with pytest.raises(ConfigError) as err:
        Transceiver.open("sim:node=1,scenario=office,pair=5")
    message = str(err.value)
    assert "scenario='office'" in message and "pair=5" in message and "node1" in message
    trx = Transceiver.open("sim:node=1,scenario=noise")  # agreeing args reuse the node
    trx.close()


@pytest.mark.parametrize("args, named", [
    ("sim:scenario=nosuch,serial=Q0001", "nosuch"),
    ("sim:scenario=paper-room,pair=9999,serial=Q0002", "pair 9999"),
])
def test_bad_sim_scenario_or_pair_fails_at_open_with_a_config_error(args, named, caplog):
    with caplog.at_level(logging.DEBUG), pytest.raises(ConfigError, match=named):
        Transceiver.open(args)
    assert not any(r.exc_info for r in caplog.records)  # no traceback logged


def test_calibrate_on_an_unknown_scenario_says_so_without_a_traceback(tmp_path, capsys):
    from sectormap.tools.cli import main
    assert main(["calibrate", "--out", str(tmp_path / "c.json"), "--radio",
                 "sim:scenario=nosuch,serial=Q0003", "--switch", "sp8tsim://Q0003"]) == 1
    err = capsys.readouterr().err
    assert "nosuch" in err and "Traceback" not in err and "errno" not in err.lower()


def test_synthesis_failure_is_a_device_error_without_a_logged_traceback(caplog):
    def broken(radio, tx, sector, n_periods, start_sample):
        raise ValueError("channel model exploded")
    sim = testbed.create_node(serial="BRK01", name="BRK01", synthesiser=broken,
                              switch_baudrate=None)
    sim.switch.handle_line(b":SP8T:STATE:1")  # an antenna connected: the model is used
    trx = Transceiver.open("sim:serial=BRK01", control_timeout_s=0.2)
    trx.configure(RadioConfig(sequence_length=N, periods=M, discard_periods=D))
    trx.upload_sequence(sequence())
    with caplog.at_level(logging.DEBUG), pytest.raises(DeviceError) as err:
        trx.capture(0, periods=M, discard=D)
    assert "channel model exploded" in str(err.value)
    assert not any(r.exc_info for r in caplog.records)
    trx.close()


def test_capture_whose_only_frame_fails_its_crc_keeps_the_header_offset():
    node, trx = make()
    node.faults.add("crc_error")
    bad = trx.capture(3, periods=M, discard=D, fmt="ci32")
    assert bad.flags & CaptureFlags.CRC_ERROR
    good = trx.capture(3, periods=M, discard=D, fmt="ci32")
    assert good.flags == CaptureFlags.ACCUMULATED
    assert 0 <= bad.sample_offset < good.sample_offset  # a real device counter value


def test_capture_without_any_frame_header_has_the_unknown_offset():
    node, trx = make()
    node.faults.add("short_read", keep_fraction=0.0001)  # 1 byte: no header at all
    bad = trx.capture(3, periods=M, discard=D, fmt="ci32")
    assert bad.flags & CaptureFlags.SHORT_READ and bad.sample_offset == -1


# --- no handle left behind ---------------------------------------------------------------
def test_probe_releases_every_device_handle_it_opened():
    from sectormap.firmware_iface.devices import describe, find_devices, probe
    testbed.create_node(serial="LK001", name="LK001", scenario="noise")
    testbed.create_node(serial="LK002", name="LK002", scenario="noise", api_version=0x0200)
    devices = find_devices(testbed.usb_backend())  # kept alive: no release by chance
    assert {describe(d, "sim").serial for d in devices} == {"LK001", "LK002"}
    assert [n.firmware.open_handles for n in testbed.nodes()] == [0, 0]
    assert {info.serial for info in probe(sim=True)} == {"LK001", "LK002"}


def test_refused_firmware_version_leaves_no_open_handle():
    sim = testbed.create_node(serial="LK003", name="LK003", scenario="noise",
                              api_version=0x0200)
    with pytest.raises(VersionMismatchError) as err:
        Transceiver.open("sim:serial=LK003")
    # checked while the exception (and its traceback's frames) is still alive
    assert err.value.__traceback__ is not None
    assert sim.firmware.open_handles == 0


def test_failed_claim_leaves_no_open_handle():
    sim = testbed.create_node(serial="LK004", name="LK004", scenario="noise")
    first = Transceiver.open("sim:serial=LK004")
    with pytest.raises(DeviceBusyError) as err:
        Transceiver.open("sim:serial=LK004")
    assert err.value.__traceback__ is not None  # frames alive: nothing freed by chance
    assert sim.firmware.open_handles == 1  # the first one's
    first.close()
    assert sim.firmware.open_handles == 0


def test_a_lost_only_frame_times_out_naming_the_gap_and_the_next_capture_is_clean():
    node, trx = make(frame_max_samples=4096)  # one frame a capture
    node.faults.add("sequence_gap")
    with pytest.raises(DeviceTimeoutError, match=r"dropped 1 frame\(s\) \(a sequence gap\)"):
        trx.capture(3, periods=M, discard=D, timeout_s=0.1)
    assert trx.counters["seq_gaps"] == 1
    # the frame sequence resynchronises: the next capture is not blamed for the lost one
    assert trx.capture(3, periods=M, discard=D).flags == CaptureFlags.NONE


def test_a_device_this_user_may_not_open_gives_the_udev_hint_not_a_crash():
    from sectormap.firmware_iface.errors import DevicePermissionError
    node = testbed.create_node(serial="T0009", name="T0009", synthesiser=PatternSynthesiser())
    node.firmware.access_denied = True  # opening it fails with LIBUSB_ERROR_ACCESS
    # by serial: the serial cannot be read, so the search says why nothing matched
    with pytest.raises(DevicePermissionError, match=r"permission denied.*udev rules"):
        Transceiver.open("sim:serial=T0009")
    # a device found without its serial (usb: or usb:bus=…,address=…): opening it names the
    # same remedy (pyusb's "no langid" ValueError is translated, not crashed on)
    backend = testbed.usb_backend()
    (dev,) = find_devices(backend)
    with pytest.raises(DevicePermissionError, match=r"permission denied.*udev rules"):
        Transceiver(dev, backend, f"usb:bus={dev.bus},address={dev.address}")
    node.firmware.access_denied = False
    with Transceiver.open("sim:serial=T0009") as trx:
        assert trx.serial == "T0009"


def test_simulated_devices_have_distinct_addresses_and_a_replug_takes_a_new_one():
    a = testbed.create_node(serial="T0011", name="T0011")
    b = testbed.create_node(serial="T0012", name="T0012")
    devs = list(usb.core.find(find_all=True, backend=testbed.usb_backend(),
                              idVendor=p.USB_VENDOR_ID))
    where = {(d.bus, d.address) for d in devs}
    assert len(where) == len(devs) == 2
    before = a.firmware.address
    a.firmware.unplug()
    a.firmware.replug()
    assert a.firmware.address not in (before, b.firmware.address)


def test_capture_times_come_from_the_device_sample_clock():
    node, trx = make()
    a = trx.capture(3, periods=M, discard=D)
    time.sleep(0.01)  # the host is busy between captures: the device clock runs on
    b = trx.capture(3, periods=M, discard=D)
    assert b.sample_offset > a.sample_offset >= 0
    # timestamps differ exactly as the device counter does (a host's time of reading would
    # add its own latencies, milliseconds); 1 µs: the resolution of an epoch float
    assert b.timestamp_s - a.timestamp_s == pytest.approx(
        (b.sample_offset - a.sample_offset) / a.sample_rate_hz, abs=1e-6)
    # tied to the wall clock: the capture ended before the host finished reading it
    assert b.timestamp_s <= time.time()


def test_a_sample_counter_restart_is_marked_and_the_sample_index_stays_monotonic():
    # an hour of uptime before the replug, as a device in the field would have: the restart
    # is seen from the counter however long the host takes to reconnect (below an hour)
    node, trx = make(uptime_s=3600.0)
    before = trx.capture(3, periods=M, discard=D)
    node.firmware.unplug()
    node.firmware.replug()  # power cycle: the device's sample counter starts again from 0
    trx.reconnect(timeout_s=20.0)  # 20 s: a hang guard
    assert node.firmware.sample_counter() < before.sample_offset
    after = trx.capture(3, periods=M, discard=D)
    assert after.flags & CaptureFlags.CLOCK_RESTART
    assert trx.counters["clock_restarts"] == 1
    assert after.sample_offset >= before.sample_offset + (M + D) * N  # no index reused
    assert after.timestamp_s > before.timestamp_s
    again = trx.capture(3, periods=M, discard=D)
    assert not again.flags & CaptureFlags.CLOCK_RESTART
    assert again.sample_offset > after.sample_offset


def test_settings_the_radio_coerces_are_accepted_within_tolerance_and_used():
    node = testbed.create_node(serial="T0021", name="T0021", synthesiser=PatternSynthesiser())
    node.firmware.lo_step_hz = 11.0  # 3.5 GHz lands 2 Hz low, as a synthesiser's step would
    node.firmware.gain_step_db = 3.0  # 10 dB lands on 9 dB
    trx = Transceiver.open(node.radio_args, control_timeout_s=0.2)
    asked = RadioConfig(sequence_length=N, periods=M, discard_periods=D)
    trx.configure(asked)
    assert trx.radio.carrier_hz == node.firmware.radio.carrier_hz != asked.carrier_hz
    assert abs(trx.radio.carrier_hz - asked.carrier_hz) < 11.0
    assert trx.radio.rx_gain_db == 9.0 and trx.radio.tx_power_dbm == 9.0
    node.firmware.gain_step_db = 4.0  # 10 dB lands on 8 dB: 2 dB off, past the 1 dB allowed
    with pytest.raises(ConfigError, match=r"tx_power_dbm 10\.0 was coerced to 8\.0"):
        trx.configure(asked)
