"""Host driver of the sectormap transceiver over USB (pyusb), docs/protocol.md section 1.

:class:`Transceiver` opens a device by args string (``usb:serial=…`` or ``sim:…``), checks
its API version (``bcdDevice``) before anything else, applies radio settings, uploads the
sounding sequence and runs captures: arm with a sector tag and period count, trigger, then
read bulk frames until the capture is complete or its timeout expires. Every pyusb error is
re-raised as a sectormap error ``from`` it; every timeout is honoured; bad frames (short,
CRC, sequence gaps, overflow) become :class:`CaptureFlags` and counters, never exceptions.
The driver does not know whether the device is real or simulated.
"""

from __future__ import annotations

import array
import errno as errno_mod
import logging
import math
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import usb.core
import usb.util

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import CaptureFlags, ConfigError, RadioConfig
from sectormap.firmware_iface.devices import find_devices, find_one
from sectormap.firmware_iface.errors import (
    UDEV_HINT,
    CommandFailedError,
    DeviceBusyError,
    DeviceDisconnectedError,
    DeviceError,
    DevicePermissionError,
    DeviceTimeoutError,
    ProtocolError,
)
from sectormap.firmware_iface.radio import Radio, RawCapture

log = logging.getLogger(__name__)

# Host-side timing defaults of the driver (seconds).
DEFAULT_CONTROL_TIMEOUT_S = 0.5  # one vendor control request
CAPTURE_TIMEOUT_MARGIN_S = 0.25  # added to a capture's air time and bus time
MIN_BUS_RATE_BYTES_S = 40e6  # slowest bus the default capture timeout allows for
DEFAULT_RECONNECT_TIMEOUT_S = 5.0  # wait for an unplugged device to come back
RECONNECT_POLL_S = 0.02
# How far a radio may coerce a setting (GET_SETTINGS after SET) before the request counts as
# refused: (absolute, relative) per field, the larger applies. Within it the actual value
# is what the session uses and records (as SoapySDR and UHD users expect); beyond it
# configure() raises a ConfigError naming requested and actual values.
COERCION_TOLERANCES = {
    "carrier_hz": (1e3, 1e-6),  # a synthesiser's step: 1 kHz (≪ the 100 MHz band)
    "sample_rate_hz": (0.0, 1e-3),  # a clock divider; the actual rate is used for ranging
    "bandwidth_hz": (0.0, 0.25),  # analog filters come in steps
    "tx_power_dbm": (1.0, 0.0),  # gain steps, dB
    "rx_gain_db": (1.0, 0.0),
}
SEQUENCE_PEAK_CODE = 16384  # complex sequences are uploaded 6 dB below DAC full scale


COUNTER_NAMES = ("captures", "frames", "bytes", "control_timeouts", "bulk_timeouts", "stalls",
                 "short_reads", "crc_errors", "bad_frames", "seq_gaps", "stale_frames",
                 "overflows", "clipped", "incomplete_captures", "disconnects", "reconnects",
                 "clock_restarts")


@dataclass(frozen=True)
class DeviceIdentity:
    """GET_INFO of an opened transceiver."""

    serial: str
    api_version: int
    firmware_version: str
    capabilities: int
    full_scale: int
    max_sequence_length: int
    frame_max_samples: int
    max_periods: int

    @property
    def can_accumulate(self) -> bool:
        return bool(self.capabilities & p.CAPABILITY_ACCUMULATE)


TransferHook = Callable[[str, str, int], None]


class Transceiver(Radio):
    """An opened sectormap transceiver. Use :meth:`open`; close with :meth:`close`.

    Two attributes let a caller (a test) follow the driver by its events rather than by
    time: ``on_transfer(kind, name, timeout_ms)``, when set, is called before every pyusb
    transfer (``kind`` ``"control"`` with the request name, or ``"bulk"`` with
    ``"capture"``) with the timeout handed to libusb; ``clock`` is the monotonic clock
    (s) the capture and reconnect deadlines are kept on (:func:`time.monotonic`).
    """

    def __init__(self, device: usb.core.Device, backend: object, args: str, *,
                 control_timeout_s: float = DEFAULT_CONTROL_TIMEOUT_S) -> None:
        if not control_timeout_s > 0:
            raise ConfigError(f"control_timeout_s must be > 0, got {control_timeout_s!r}",
                              key="control_timeout_s", value=control_timeout_s)
        self.args = args
        self.control_timeout_s = control_timeout_s
        self.counters: Counter[str] = Counter({name: 0 for name in COUNTER_NAMES})
        self._backend = backend
        self._dev: usb.core.Device | None = None
        self._name = args
        self._radio: RadioConfig | None = None
        self._sequence: np.ndarray | None = None
        self._next_seq: int | None = None
        self._next_capture_id = 1
        self._armed: tuple[int, int, str, int, int] | None = None
        self.on_transfer: TransferHook | None = None
        # time base: (wall time, device counter) anchor; restarts of the counter continued
        self._clock_anchor: tuple[float, int] | None = None
        self._frames_dropped_seen: int | None = None
        self._last_counter_end: int | None = None  # device counter after the last capture
        self._last_index_end = 0  # sample index after the last capture (monotonic)
        self._index_base = 0  # index - device counter since the last restart
        self._restart_pending = False  # a restart seen by configure(): mark the next capture
        self.clock: Callable[[], float] = time.monotonic
        self.identity: DeviceIdentity
        self._attach(device)

    # --- open / close -------------------------------------------------------------------
    @classmethod
    def open(cls, args: str, **kwargs: float) -> Transceiver:
        """Find and open the device ``args`` names (see :mod:`.devices`)."""
        device, backend, _ = find_one(args)
        return cls(device, backend, args, **kwargs)

    def __enter__(self) -> Transceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the interface and the handle (never raises for a vanished device)."""
        if self._dev is not None:
            try:
                usb.util.release_interface(self._dev, p.INTERFACE_NUMBER)
            except (usb.core.USBError, ValueError):
                pass
            try:
                usb.util.dispose_resources(self._dev)
            except usb.core.USBError:
                pass
            self._dev = None

    @property
    def serial(self) -> str:
        return self.identity.serial

    @property
    def radio(self) -> RadioConfig | None:
        """The radio settings last applied (``None`` before :meth:`configure`)."""
        return self._radio

    def _attach(self, device: usb.core.Device) -> None:
        try:
            self._attach_checked(device)
        except BaseException:
            if self._dev is None:  # not yet ours to close(): release what pyusb opened
                _dispose_quietly(device)
            raise

    def _attach_checked(self, device: usb.core.Device) -> None:
        bcd = int(device.bcdDevice)
        try:
            serial = device.serial_number
        except (usb.core.USBError, ValueError) as exc:
            raise self._translate(exc, "reading the serial number") from exc
        self._name = serial or self.args
        p.check_api_version(bcd, self._name)  # before any vendor request (libhackrf habit)
        self._dev = device
        try:
            try:
                cfg = device.get_active_configuration()
            except usb.core.USBError:
                cfg = None
            if cfg is None:
                device.set_configuration()
            try:
                if device.is_kernel_driver_active(p.INTERFACE_NUMBER):
                    device.detach_kernel_driver(p.INTERFACE_NUMBER)
            except NotImplementedError:
                pass  # backends without kernel drivers (Windows, macOS, the simulator)
            usb.util.claim_interface(device, p.INTERFACE_NUMBER)
        except usb.core.USBError as exc:
            self._dev = None
            raise self._translate(exc, "claiming the interface") from exc
        try:
            self._identify(bcd, serial)
        except BaseException:
            self.close()
            raise

    def _identify(self, bcd: int, serial: str) -> None:
        """GET_INFO, cross-checked against the descriptors; then RESET."""
        info = self._control("GET_INFO")
        if info["api_version"] != bcd:
            raise ProtocolError(f"{self._name}: GET_INFO reports API "
                                f"{p.api_version_str(info['api_version'])} but bcdDevice is "
                                f"{p.api_version_str(bcd)}", device=self._name)
        reported = info["serial"].rstrip(b"\0").decode("ascii", errors="replace")
        if reported != serial:
            raise ProtocolError(f"{self._name}: GET_INFO serial {reported!r} differs from the "
                                f"string descriptor {serial!r}", device=self._name)
        self.identity = DeviceIdentity(
            serial=serial, api_version=bcd,
            firmware_version=f"{info['fw_major']}.{info['fw_minor']}.{info['fw_patch']}",
            capabilities=info["capabilities"], full_scale=info["full_scale"],
            max_sequence_length=info["max_sequence_length"],
            frame_max_samples=info["frame_max_samples"], max_periods=info["max_periods"])
        self._buf = array.array("B", bytes(p.read_buffer_bytes(info["frame_max_samples"])))
        self.reset()
        self._anchor_clock()

    # --- the device's time base -----------------------------------------------------------
    def _anchor_clock(self) -> None:
        """Tie the device's sample counter to the host's wall clock: one GET_STATUS, its
        counter taken at the middle of the request's round trip. Also reads the device's
        count of dropped frames, so a loss is attributed to the capture it happened in
        (:meth:`_frames_lost`)."""
        t0 = time.time()
        st = self.status()
        t1 = time.time()
        self._clock_anchor = (0.5 * (t0 + t1), int(st["sample_counter"]))
        self._frames_dropped_seen = int(st["frames_dropped"])

    def _device_time(self, sample: int, rate_hz: float) -> float | None:
        """Wall-clock time (s since epoch) of device sample ``sample`` (None: no anchor)."""
        if self._clock_anchor is None or sample < 0:
            return None
        wall, counter = self._clock_anchor
        return wall + (sample - counter) / rate_hz

    def _continue_index(self, offset: int, n_samples: int) -> tuple[int, bool]:
        """The device counter ``offset`` of a capture as a sample index that never goes
        backwards (``sample_offset`` of the capture), and whether the counter restarted
        before it (power cycle, replug, firmware reset: it started again from 0).

        After a restart the index continues from the end of the last capture before it, so
        a recording's ``core:global_index`` stays monotonic per stream; the clock anchor is
        taken again (the counter's epoch changed)."""
        if offset < 0:
            return offset, False
        restarted = self._restart_pending
        self._restart_pending = False
        if self._last_counter_end is not None and offset < self._last_counter_end:
            restarted = True
            self.counters["clock_restarts"] += 1
            self._index_base = self._last_index_end - offset
            try:
                self._anchor_clock()
            except DeviceError as exc:
                log.debug("%s: re-anchoring the clock after a restart failed: %s",
                          self._name, exc)
                self._clock_anchor = None
        self._last_counter_end = offset + n_samples
        index = offset + self._index_base
        self._last_index_end = index + n_samples
        return index, restarted

    # --- error translation ----------------------------------------------------------------
    def _translate(self, exc: usb.core.USBError | ValueError, what: str) -> DeviceError:
        """The typed error of a pyusb failure. pyusb reports a device whose string
        descriptors it cannot read, which is what LIBUSB_ERROR_ACCESS on opening it becomes,
        as a ``ValueError`` ("no langid"): that is a permission problem too."""
        name = self._name
        if isinstance(exc, ValueError):
            return DevicePermissionError(
                f"{name}: permission denied while {what} (pyusb: {exc}); {UDEV_HINT}",
                device=name)
        code = getattr(exc, "backend_error_code", None)
        err = exc.errno
        if isinstance(exc, usb.core.USBTimeoutError) or code == p.LIBUSB_ERROR_TIMEOUT \
                or err == errno_mod.ETIMEDOUT:
            return DeviceTimeoutError(f"{name}: {what} timed out", device=name)
        if code == p.LIBUSB_ERROR_NO_DEVICE or err == errno_mod.ENODEV:
            self.counters["disconnects"] += 1
            return DeviceDisconnectedError(f"{name}: device disconnected while {what}; "
                                           f"call reconnect() or replug it", device=name)
        if code == p.LIBUSB_ERROR_BUSY or err == errno_mod.EBUSY:
            return DeviceBusyError(f"{name}: busy while {what}: claimed by another process?",
                                   device=name)
        if code == p.LIBUSB_ERROR_ACCESS or err == errno_mod.EACCES:
            return DevicePermissionError(f"{name}: permission denied while {what}; {UDEV_HINT}",
                                         device=name)
        return DeviceError(f"{name}: USB error while {what}: {exc}", device=name)

    # --- control requests ------------------------------------------------------------------
    def _timeout_ms(self, timeout_s: float | None) -> int:
        t = self.control_timeout_s if timeout_s is None else timeout_s
        return max(1, math.ceil(t * 1000))  # 0 would mean "forever" to libusb

    def _control(self, name: str, *values: object, w_value: int = 0, data: bytes | None = None,
                 timeout_s: float | None = None):
        """Issue vendor request ``name``; IN requests return their decoded fields."""
        if self._dev is None:
            raise DeviceDisconnectedError(f"{self._name}: not open", device=self._name)
        req = p.REQUESTS[name]
        timeout = self._timeout_ms(timeout_s)
        if self.on_transfer is not None:
            self.on_transfer("control", name, timeout)
        try:
            if req.direction is p.Direction.IN:
                ret = self._dev.ctrl_transfer(req.request_type, req.code, w_value, 0, req.size,
                                              timeout=timeout)
                raw = bytes(ret)
                if len(raw) != req.size:
                    raise ProtocolError(f"{self._name}: {name} returned {len(raw)} bytes, "
                                        f"expected {req.size}", device=self._name)
                return req.unpack(raw)
            payload = data if data is not None else req.pack(*values)
            self._dev.ctrl_transfer(req.request_type, req.code, w_value, 0, payload or None,
                                    timeout=timeout)
            return None
        except usb.core.USBError as exc:
            if isinstance(exc, usb.core.USBTimeoutError) or \
                    getattr(exc, "backend_error_code", None) == p.LIBUSB_ERROR_TIMEOUT:
                self.counters["control_timeouts"] += 1
            if getattr(exc, "backend_error_code", None) == p.LIBUSB_ERROR_PIPE or \
                    exc.errno == errno_mod.EPIPE:
                self.counters["stalls"] += 1
                raise self._stall_error(name, exc) from exc
            raise self._translate(exc, name) from exc

    def _stall_error(self, name: str, exc: usb.core.USBError) -> DeviceError:
        """The device stalled ``name``: fetch its errno (libgreat habit) and map it."""
        try:
            last = self._control("GET_LAST_ERROR")
        except DeviceError as inner:
            return DeviceError(f"{self._name}: {name} stalled and GET_LAST_ERROR failed: "
                               f"{inner}", device=self._name)
        return p.command_error(int(last["errno"]), name, self._name)

    # --- device state ---------------------------------------------------------------------
    def reset(self) -> None:
        """RESET: abort captures, flush frames, restart the frame sequence numbers."""
        self._control("RESET")
        self._next_seq = 0

    def abort(self) -> None:
        """CAPTURE_ABORT; frames of the aborted capture still in flight count as stale."""
        self._control("CAPTURE_ABORT")

    def status(self) -> dict[str, int]:
        """GET_STATUS: the device's own counters and state."""
        return dict(self._control("GET_STATUS"))

    def configure(self, radio: RadioConfig) -> None:
        """Apply carrier, rate, bandwidth, TX power and RX gain; verify by read-back."""
        for field_name, req_name in p.SETTING_REQUESTS.items():
            value = float(getattr(radio, field_name))
            try:
                self._control(req_name, value)
            except CommandFailedError as exc:
                if exc.errno != p.ERRNO_BY_NAME["ERANGE"]:
                    raise
                raise self._out_of_range(field_name, value) from exc
        applied = self._control("GET_SETTINGS")
        actual: dict[str, float] = {}
        for field_name, value in applied.items():
            want = float(getattr(radio, field_name))
            absolute, relative = COERCION_TOLERANCES[field_name]
            allowed = max(absolute, relative * abs(want))
            if not abs(value - want) <= allowed:
                raise ConfigError(f"{self._name}: {field_name} {want!r} was coerced to "
                                  f"{value!r} by the device, more than the {allowed:g} "
                                  f"allowed (transceiver.COERCION_TOLERANCES)",
                                  key=field_name, value=want)
            if value != want:
                log.info("%s: %s %r coerced to %r by the device", self._name, field_name,
                         want, value)
            actual[field_name] = float(value)
        # what the radio really does is what the session uses and records
        same_rate = self._radio is not None and \
            self._radio.sample_rate_hz == actual["sample_rate_hz"]
        self._radio = replace(radio, **actual)
        # anchor the sample counter again (it may count at another rate now). At the same
        # rate a counter below the last capture's end restarted (a reconnect re-applies the
        # settings after a power cycle): the next capture is marked. The sample index stays
        # monotonic either way.
        self._anchor_clock()
        counter = self._clock_anchor[1] if self._clock_anchor is not None else 0
        if same_rate and self._last_counter_end is not None and \
                counter < self._last_counter_end:
            self.counters["clock_restarts"] += 1
            self._restart_pending = True
        self._last_counter_end = None
        self._index_base = max(self._index_base, self._last_index_end - counter)

    def limits(self) -> dict[str, float] | None:
        """GET_LIMITS: the device's setting ranges, or ``None`` when the firmware does not
        report them (EOPNOTSUPP)."""
        try:
            return dict(self._control("GET_LIMITS"))
        except CommandFailedError as exc:
            if exc.errno != p.ERRNO_BY_NAME["EOPNOTSUPP"]:
                raise
            return None

    def _out_of_range(self, field_name: str, value: float) -> ConfigError:
        """The ConfigError for a setting the device refused with ERANGE, naming the field,
        the value and (when the firmware reports it) the device's range."""
        lo_key, hi_key, unit = p.SETTING_LIMITS[field_name]
        limits = self.limits()
        where = (f"the range of {self._name}, {limits[lo_key]:g}..{limits[hi_key]:g} {unit}"
                 if limits else f"the range of {self._name} (the firmware does not report it)")
        return ConfigError(f"radio.{field_name} = {value:g} {unit} is outside {where}",
                           key=f"radio.{field_name}", value=value)

    def upload_sequence(self, sequence: np.ndarray) -> None:
        """Upload one period of the sounding sequence.

        ``sequence``: complex ``[N]`` of any scale, scaled so its largest I or Q magnitude is
        :data:`SEQUENCE_PEAK_CODE` and rounded to int16; or integer I/Q ``[N, 2]`` codes,
        sent exactly (outside int16 is a :class:`ConfigError`). The TX power is set by
        ``RadioConfig.tx_power_dbm``, not by the codes.
        """
        iq = _sequence_to_ci16(sequence)
        n = iq.shape[0]
        if n > self.identity.max_sequence_length:
            raise ConfigError(f"sequence of {n} samples exceeds the device maximum "
                              f"{self.identity.max_sequence_length}", key="sequence_length",
                              value=n)
        data = iq.astype("<i2").tobytes()
        for chunk, start in enumerate(range(0, len(data), p.SEQ_CHUNK_BYTES)):
            self._control("SEQ_WRITE", w_value=chunk,
                          data=data[start:start + p.SEQ_CHUNK_BYTES])
        self._control("SEQ_COMMIT", n, zlib.crc32(data) & 0xFFFFFFFF)
        self._sequence = iq
        if self._radio is not None:
            self._radio = replace(self._radio, sequence_length=n)

    # --- captures -------------------------------------------------------------------------
    def capture_timeout_s(self, periods: int, discard: int, fmt: str) -> float:
        """Default time allowed for a capture: air time + bus time at a slow bus + margin."""
        n = self._period_length()
        rate = self._radio.sample_rate_hz if self._radio else k.DEFAULT_SAMPLE_RATE_HZ
        samples = (periods + discard) * n
        sent = samples if fmt == "ci16" else n
        return (samples / rate + sent * p.BYTES_PER_SAMPLE[fmt] / MIN_BUS_RATE_BYTES_S
                + CAPTURE_TIMEOUT_MARGIN_S)

    def _period_length(self) -> int:
        if self._sequence is None:
            raise ConfigError("no sounding sequence uploaded: call upload_sequence() first",
                              key="sequence", value=None)
        return int(self._sequence.shape[0])

    def arm(self, sector: int, *, periods: int | None = None, discard: int | None = None,
            fmt: str = "ci16") -> int:
        """CAPTURE_ARM with a sector tag; returns the capture id."""
        radio = self._radio or RadioConfig()
        periods = radio.periods if periods is None else periods
        discard = radio.discard_periods if discard is None else discard
        if not (isinstance(sector, int) and 0 <= sector < k.N_SECTORS):
            raise ConfigError(f"sector must be 0..{k.N_SECTORS - 1}, got {sector!r}",
                              key="sector", value=sector)
        if fmt not in p.FORMAT_CODES:
            raise ConfigError(f"format must be ci16 or ci32, got {fmt!r}", key="format",
                              value=fmt)
        if fmt == "ci32" and not self.identity.can_accumulate:
            raise ConfigError(f"{self._name} firmware cannot accumulate on the device (ci32)",
                              key="format", value=fmt)
        if not 1 <= periods <= self.identity.max_periods or not 0 <= discard <= 0xFFFF:
            raise ConfigError(f"periods must be 1..{self.identity.max_periods} and discard "
                              f"0..65535, got {periods}, {discard}", key="periods",
                              value=(periods, discard))
        self._period_length()
        capture_id = self._next_capture_id
        self._next_capture_id = (self._next_capture_id + 1) & 0xFFFFFFFF or 1
        self._control("CAPTURE_ARM", capture_id, sector, p.FORMAT_CODES[fmt], periods, discard)
        self._armed = (capture_id, sector, fmt, periods, discard)
        return capture_id

    def trigger(self) -> None:
        self._control("CAPTURE_TRIGGER")

    def capture(self, sector: int, *, periods: int | None = None, discard: int | None = None,
                fmt: str = "ci16", timeout_s: float | None = None) -> RawCapture:
        """Arm, trigger and read one capture (see :meth:`read_capture`)."""
        self.arm(sector, periods=periods, discard=discard, fmt=fmt)
        self.trigger()
        return self.read_capture(timeout_s=timeout_s)

    def read_capture(self, *, timeout_s: float | None = None) -> RawCapture:
        """Read the frames of the capture armed last, within ``timeout_s`` in total.

        Bad frames set flags and counters. When no frame of the capture arrived in time
        :class:`DeviceTimeoutError` is raised; an incomplete capture is returned flagged
        ``SHORT_READ`` after the device was told to abort it.
        """
        if self._armed is None:
            raise ConfigError("no capture armed: call arm() and trigger() first", key="capture",
                              value=None)
        capture_id, sector, fmt, periods, discard = self._armed
        self._armed = None
        n = self._period_length()
        total = n if fmt == "ci32" else (periods + discard) * n
        bps = p.BYTES_PER_SAMPLE[fmt]
        if timeout_s is None:
            timeout_s = self.capture_timeout_s(periods, discard, fmt)
        deadline = self.clock() + timeout_s
        samples = np.zeros((total, 2), dtype=p.SAMPLE_DTYPES[fmt])
        dst = samples.view(np.uint8).reshape(-1)
        flags = CaptureFlags.ACCUMULATED if fmt == "ci32" else CaptureFlags.NONE
        covered = 0
        frames = 0
        ours = 0  # transfers that belong to this capture, good or bad
        expected_frames = -(-total // self.identity.frame_max_samples)
        sample_offset = -1  # unknown until a frame of this capture arrives
        header_offset = -1  # from a frame whose header parsed but whose payload is bad
        gaps_before = self.counters["seq_gaps"]
        done = False
        while not done:
            left = deadline - self.clock()
            if left <= 0:
                break
            timeout = self._timeout_ms(left)
            if self.on_transfer is not None:
                self.on_transfer("bulk", "capture", timeout)
            try:
                got = self._dev.read(p.EP_CAPTURE_IN, self._buf, timeout=timeout)
            except usb.core.USBError as exc:
                code = getattr(exc, "backend_error_code", None)
                if isinstance(exc, usb.core.USBTimeoutError) or code == p.LIBUSB_ERROR_TIMEOUT:
                    self.counters["bulk_timeouts"] += 1
                    break
                if code == p.LIBUSB_ERROR_OVERFLOW:  # babble: more than any frame can be
                    self.counters["bad_frames"] += 1
                    flags |= CaptureFlags.CRC_ERROR
                    continue
                raise self._translate(exc, f"reading capture {capture_id}") from exc
            frame = memoryview(self._buf)[:got]
            frames += 1
            self.counters["bytes"] += got
            result = self._check_frame(frame, capture_id, sector, fmt, total)
            if result is None:
                continue
            ours += 1
            hdr, frame_flags = result
            flags |= frame_flags
            if frame_flags & (CaptureFlags.SHORT_READ | CaptureFlags.CRC_ERROR):
                if hdr.capture_id == capture_id and hdr.sample_count:
                    header_offset = hdr.sample_offset
                done = ours >= expected_frames
                continue
            start = p.FRAME_HEADER_BYTES
            dst[hdr.sample_index * bps:(hdr.sample_index + hdr.sample_count) * bps] = \
                np.frombuffer(frame, np.uint8, hdr.sample_count * bps, start)
            covered += hdr.sample_count
            sample_offset = hdr.sample_offset
            done = (bool(hdr.flags & p.FrameFlags.LAST) or covered >= total
                    or ours >= expected_frames)
        self.counters["frames"] += frames
        if covered < total:
            # frames the device lost (its last ones cannot show as a gap in this capture);
            # the frame sequence is resynchronised by the next capture's first frame, so a
            # retry is not flagged for this capture's losses
            lost = self._frames_lost(self.counters["seq_gaps"] - gaps_before)
            self._next_seq = None
            if lost:
                flags |= CaptureFlags.SEQUENCE_GAP
            if covered == 0 and frames == 0:
                self.abort_quietly()
                why = (f": the device dropped {lost} frame(s) (a sequence gap)" if lost else
                       "")
                raise DeviceTimeoutError(f"{self._name}: no frame of capture {capture_id} "
                                         f"within {timeout_s:.3f} s{why}", device=self._name)
            flags |= CaptureFlags.SHORT_READ
            self.counters["incomplete_captures"] += 1
            self.abort_quietly()
        if sample_offset < 0:
            # no good frame: the offset a damaged frame's header carried is the best known
            # value (the capture is flagged); -1 only when no header parsed at all
            sample_offset = header_offset
        self.counters["captures"] += 1
        radio = self._radio or RadioConfig()
        span = (periods + discard) * n  # samples on air, also for an accumulated capture
        sample_offset, restarted = self._continue_index(sample_offset, span)
        if restarted:
            flags |= CaptureFlags.CLOCK_RESTART
        # the capture's end on the device clock (tied to the wall clock): when the samples
        # were taken, not when the host finished reading them
        device_end = self._device_time(sample_offset - self._index_base + span,
                                       radio.sample_rate_hz)
        timestamp = time.time() if device_end is None else device_end
        return RawCapture(capture_id, sector, fmt, periods, discard, n, sample_offset,
                          radio.sample_rate_hz, float(self.identity.full_scale), timestamp,
                          samples, flags)

    def _frames_lost(self, seen_as_gaps: int) -> int:
        """Frames the device reports it dropped since the last look (GET_STATUS
        ``frames_dropped``) beyond the ``seen_as_gaps`` this capture's frame sequence showed
        already, counted in ``seq_gaps``; 0 when the status cannot be read."""
        try:
            dropped = int(self.status()["frames_dropped"])
        except (DeviceError, KeyError) as exc:
            log.debug("%s: status after an incomplete capture failed: %s", self._name, exc)
            return 0
        seen, self._frames_dropped_seen = self._frames_dropped_seen, dropped
        lost = max(0, dropped - seen - seen_as_gaps) if seen is not None else 0
        self.counters["seq_gaps"] += lost
        return lost

    def abort_quietly(self) -> None:
        """CAPTURE_ABORT when the state of the device is in doubt; failures only logged."""
        try:
            self.abort()
        except DeviceError as exc:
            log.debug("%s: abort after incomplete capture failed: %s", self._name, exc)

    def _check_frame(self, frame: memoryview, capture_id: int, sector: int, fmt: str,
                     total: int) -> tuple[p.FrameHeader, CaptureFlags] | None:
        """Validate one frame; ``None`` drops it (stale), else its header and flags."""
        if len(frame) < p.FRAME_HEADER_BYTES:
            self.counters["short_reads"] += 1
            self._advance_seq(None)
            return p.FrameHeader(p.FrameFlags.NONE, 0, capture_id, 0, 0, 0, total, fmt,
                                 sector, 0), CaptureFlags.SHORT_READ
        try:
            hdr = p.parse_frame_header(frame)
        except ProtocolError:
            self.counters["bad_frames"] += 1
            self._advance_seq(None)
            return p.FrameHeader(p.FrameFlags.NONE, 0, capture_id, 0, 0, 0, total, fmt,
                                 sector, 0), CaptureFlags.CRC_ERROR
        flags = CaptureFlags.NONE
        expected = p.frame_bytes(hdr.sample_count, hdr.format)
        if len(frame) < expected:
            self.counters["short_reads"] += 1
            self._advance_seq(hdr.seq)
            return hdr, CaptureFlags.SHORT_READ
        crc = p.FRAME_CRC.unpack_from(frame, expected - p.FRAME_CRC_BYTES)[0]
        if len(frame) != expected or p.frame_crc(frame[:expected - p.FRAME_CRC_BYTES]) != crc:
            self.counters["crc_errors"] += 1
            self._advance_seq(None)
            return hdr, CaptureFlags.CRC_ERROR
        if hdr.capture_id != capture_id:
            self.counters["stale_frames"] += 1
            self._advance_seq(hdr.seq)
            return None
        if self._advance_seq(hdr.seq):
            flags |= CaptureFlags.SEQUENCE_GAP
        if (hdr.format != fmt or hdr.sector != sector or hdr.capture_samples != total
                or hdr.sample_index + hdr.sample_count > total):
            self.counters["bad_frames"] += 1
            return hdr, CaptureFlags.CRC_ERROR  # a frame that contradicts the arm: untrusted
        if hdr.flags & p.FrameFlags.OVERFLOW:
            self.counters["overflows"] += 1
            flags |= CaptureFlags.OVERFLOW
        if hdr.flags & p.FrameFlags.CLIPPED:
            self.counters["clipped"] += 1
            flags |= CaptureFlags.CLIPPED
        return hdr, flags

    def _advance_seq(self, seq: int | None) -> bool:
        """Track frame sequence numbers; True when frames were skipped before ``seq``.

        ``seq=None`` (header not trustworthy) assumes the frame was the expected one.
        """
        expected = self._next_seq
        if seq is None:
            if expected is not None:
                self._next_seq = (expected + 1) & 0xFFFFFFFF
            return False
        self._next_seq = (seq + 1) & 0xFFFFFFFF
        if expected is None or seq == expected:
            return False
        self.counters["seq_gaps"] += (seq - expected) & 0xFFFFFFFF
        return True

    # --- reconnect ------------------------------------------------------------------------
    def reconnect(self, timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S) -> None:
        """Wait for the device with this serial to come back, reopen and restore it.

        Re-checks the API version, re-applies the radio settings and re-uploads the
        sequence. :class:`DeviceDisconnectedError` if it does not return in ``timeout_s``.
        """
        serial = self.identity.serial
        self.close()
        deadline = self.clock() + timeout_s
        while True:
            found = find_devices(self._backend, {"serial": serial})
            if found:
                try:
                    self._attach(found[0])
                    break
                except (DeviceDisconnectedError, DeviceTimeoutError) as exc:
                    log.debug("%s: reattach failed, retrying: %s", serial, exc)
                    self.close()
            if self.clock() >= deadline:
                raise DeviceDisconnectedError(f"{serial}: did not reappear within "
                                              f"{timeout_s:.2f} s", device=serial)
            time.sleep(RECONNECT_POLL_S)
        if self._radio is not None:
            self.configure(self._radio)
        if self._sequence is not None:
            self.upload_sequence(self._sequence)
        self.counters["reconnects"] += 1
        log.info("%s: reconnected", serial)


def _dispose_quietly(device: usb.core.Device) -> None:
    """Release the handle pyusb opened for ``device`` (never raises)."""
    try:
        usb.util.dispose_resources(device)
    except usb.core.USBError as exc:
        log.debug("releasing %s failed: %s", device, exc)


def _sequence_to_ci16(sequence: np.ndarray) -> np.ndarray:
    seq = np.asarray(sequence)
    if np.iscomplexobj(seq):
        if seq.ndim != 1:
            raise ConfigError(f"complex sequence must have shape [N], got {seq.shape}",
                              key="sequence", value=seq.shape)
        if not np.all(np.isfinite(seq)):
            raise ConfigError("sequence contains NaN or inf", key="sequence",
                              value="non-finite")
        iq = np.stack([seq.real, seq.imag], axis=-1)
        peak = float(np.max(np.abs(iq))) if iq.size else 0.0
        if peak <= 0:
            raise ConfigError("sequence is all zero", key="sequence", value=0.0)
        iq = iq * (SEQUENCE_PEAK_CODE / peak)
    elif not np.issubdtype(seq.dtype, np.integer):
        raise ConfigError(f"I/Q sequence codes must be integers (or pass complex [N]), got "
                          f"dtype {seq.dtype}", key="sequence", value=str(seq.dtype))
    else:
        if seq.ndim != 2 or seq.shape[1] != 2:
            raise ConfigError(f"I/Q sequence must have shape [N, 2], got {seq.shape}",
                              key="sequence", value=seq.shape)
        iq = seq
    if iq.shape[0] < 1:
        raise ConfigError("sequence is empty", key="sequence", value=0)
    if not np.all(np.isfinite(iq)):
        raise ConfigError("sequence contains NaN or inf", key="sequence", value="non-finite")
    rounded = np.rint(iq)
    peak = float(np.max(np.abs(rounded)))
    if peak > k.ADC_FULL_SCALE_CODE:
        raise ConfigError(f"sequence peak {peak:g} exceeds int16 full scale "
                          f"{k.ADC_FULL_SCALE_CODE}; scale it down", key="sequence", value=peak)
    return rounded.astype(np.int16)
