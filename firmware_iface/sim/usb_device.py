"""The transceiver firmware, simulated behind a pyusb backend.

:class:`SimUsbBackend` is a ``usb.backend.IBackend``: ``usb.core.find(backend=…)`` finds
its devices, and every pyusb call of the host driver (descriptors, string descriptors,
claim, control and bulk transfers) lands here as it would land in libusb (the bus mechanics
shared with the simulated USB switch are :mod:`.usb_bus`'s). Each device is a
:class:`SimTransceiverFirmware`, which implements docs/protocol.md section 1 with the
request table of :mod:`sectormap.firmware_iface.protocol`:

* settings, sequence upload (``SEQ_WRITE`` / ``SEQ_COMMIT``), capture arm/trigger, status,
  last error, reset; a refused request stalls EP0 with a device errno;
* on trigger it reads which sector the node's switch (:class:`.switch_device.SwitchModel`)
  has selected *now* and synthesises that antenna's RX samples from the uploaded sequence
  with a synthesiser (the channel simulator, or :class:`NoiseSynthesiser`);
* timing: a capture's frames become available as their samples are captured (air time),
  and bulk transfers are limited to ``bus_rate_bytes_s`` (SuperSpeed, ~350 MB/s);
* on-device accumulation (``ci32``): the sum of the M kept periods, 1/(M+discard) of the
  raw traffic;
* fault injection through a :class:`.faults.FaultPlan`, including unplug and replug.
"""

from __future__ import annotations

import errno as errno_mod
import itertools
import logging
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field, replace

import numpy as np
import usb.util
from usb.core import USBError

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.sim.faults import FaultPlan, replug_after
from sectormap.firmware_iface.sim.switch_device import SwitchModel
from sectormap.firmware_iface.sim.usb_bus import (
    DescriptorLayout,
    SimBusBackend,
    fill,
    no_device,
    pipe_error,
    string_descriptor,
    timeout_error,
)

log = logging.getLogger(__name__)

# Limits of the simulated radio hardware (what the firmware accepts before ERANGE).
CARRIER_RANGE_HZ = (70e6, 6e9)
SAMPLE_RATE_RANGE_HZ = (1e6, 125e6)
TX_POWER_RANGE_DBM = (-40.0, 20.0)
RX_GAIN_RANGE_DB = (0.0, 60.0)
MAX_SEQUENCE_LENGTH = 65536
MAX_PERIODS = 65535
FIRMWARE_VERSION = (1, 0, 0)
USB3_BULK_RATE_BYTES_S = 350e6  # sustained SuperSpeed bulk payload rate
BUS_SLEEP_QUANTUM_S = 300e-6  # bus time owed below this is carried, not slept (timer slack)
USB_MAX_ADDRESS = 127  # device addresses of one bus are 1..127
SWITCH_OFF_NOISE_CODES = 4.0  # rms ADC codes seen with all switch ports off
PATTERN_SECTOR_STEP = 1000  # Q code step between sectors in the test pattern
CAPTURE_LOG_LENGTH = 4096  # captures kept for inspection


STATE_IDLE, STATE_ARMED, STATE_CAPTURING = 0, 1, 2

# (radio, tx_period [N] complex, sector or None, n_periods, start_sample) -> (iq, clipped)
Synthesiser = Callable[[RadioConfig, np.ndarray, int | None, int, int], tuple[np.ndarray, bool]]


_addresses = itertools.count()


def _next_address() -> int:
    """The next USB device address of the simulated bus (1..127, as a host assigns them on
    enumeration: a new one for every device and every replug)."""
    return 1 + next(_addresses) % USB_MAX_ADDRESS


def _access_denied() -> USBError:
    return USBError("Access denied (insufficient permissions)", p.LIBUSB_ERROR_ACCESS,
                    errno_mod.EACCES)


class NoiseSynthesiser:
    """Stand-in synthesiser: complex Gaussian noise of ``rms_codes`` per component.

    Used when there is no channel model (switch all-off, tools without a scene, fast
    driver tests). Returns int16 ``[n_periods * N, 2]``.
    """

    def __init__(self, rms_codes: float = SWITCH_OFF_NOISE_CODES, seed: int = 0) -> None:
        self.rms_codes = rms_codes
        self._rng = np.random.default_rng(seed)

    def __call__(self, radio: RadioConfig, tx_period: np.ndarray, sector: int | None,
                 n_periods: int, start_sample: int) -> tuple[np.ndarray, bool]:
        n = n_periods * len(tx_period)
        iq = self._rng.standard_normal((n, 2), dtype=np.float32)
        iq *= np.float32(self.rms_codes)
        np.rint(iq, out=iq)
        np.clip(iq, -k.ADC_FULL_SCALE_CODE - 1, k.ADC_FULL_SCALE_CODE, out=iq)  # int16 range
        return iq.astype(np.int16), False


class PatternSynthesiser:
    """Test-pattern synthesiser (like an SDR's test mode): samples that say where they
    come from, so the data path can be checked exactly.

    I of sample ``n`` of period ``m`` = the uploaded sequence's I code ``n``; Q =
    ``PATTERN_SECTOR_STEP * (sector + 1) + m``. Returns int16 ``[n_periods * N, 2]``.
    """

    def __call__(self, radio: RadioConfig, tx_period: np.ndarray, sector: int | None,
                 n_periods: int, start_sample: int) -> tuple[np.ndarray, bool]:
        n = len(tx_period)
        if n_periods >= PATTERN_SECTOR_STEP:
            raise ConfigError(f"pattern mode supports fewer than {PATTERN_SECTOR_STEP} "
                              f"periods, got {n_periods}", key="n_periods", value=n_periods)
        i = np.tile(np.rint(tx_period.real), n_periods)
        q = np.repeat(PATTERN_SECTOR_STEP * ((sector or 0) + 1) + np.arange(n_periods), n)
        return np.stack([i, q], axis=-1).astype(np.int16), False


class _Stall(Exception):
    """Raised inside a request handler: the firmware refuses with a device errno."""

    def __init__(self, errno: int) -> None:
        super().__init__(errno)
        self.errno = errno


@dataclass
class _Capture:
    capture_id: int
    sector_tag: int
    fmt: str
    periods: int
    discard: int
    period_length: int
    trigger_time: float  # monotonic s the first sample is captured (trigger + latency)
    start_sample: int
    rf_sector: int | None  # what the switch had selected at trigger
    overflow: bool
    frames: list[tuple[float, tuple]] | None = None  # (ready time, (header, payload))
    next_frame: int = 0
    ready: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


class SimTransceiverFirmware:
    """One simulated transceiver: the firmware state machine of docs/protocol.md."""

    def __init__(self, serial: str, *, switch: SwitchModel | None = None,
                 synthesiser: Synthesiser | None = None, faults: FaultPlan | None = None,
                 api_version: int = p.API_VERSION,
                 frame_max_samples: int = p.DEFAULT_FRAME_MAX_SAMPLES,
                 bus_rate_bytes_s: float | None = USB3_BULK_RATE_BYTES_S,
                 realtime: bool = True) -> None:
        if not serial or len(serial) > p.SERIAL_MAX_CHARS or not serial.isascii():
            raise ConfigError(f"serial must be 1..{p.SERIAL_MAX_CHARS} ASCII characters, got "
                              f"{serial!r}", key="serial", value=serial)
        self.serial = serial
        self.switch = switch
        self.synthesiser: Synthesiser = synthesiser or NoiseSynthesiser()
        self.faults = faults if faults is not None else FaultPlan()
        self.api_version = api_version
        self.frame_max_samples = frame_max_samples
        self.bus_rate_bytes_s = bus_rate_bytes_s
        self.realtime = realtime
        self._lock = threading.RLock()
        self.plugged = True
        self.generation = 0
        self.address = _next_address()
        # the host user may not open the device (as without the udev rules): opening it fails
        # with LIBUSB_ERROR_ACCESS, though it enumerates
        self.access_denied = False
        # settings the hardware can only approximate, as a real radio coerces them: the
        # carrier to the synthesiser's step, the gains to their steps (None: exact)
        self.lo_step_hz: float | None = None
        self.gain_step_db: float | None = None
        self.claimed_by: object | None = None
        self.open_handles = 0  # host handles opened and not closed (leak checks in tests)
        # (capture start, end of air time, RF sector, periods) of recent captures, monotonic s
        self.capture_log: deque[tuple[float, float, int | None, int]] = deque(
            maxlen=CAPTURE_LOG_LENGTH)
        self._start_latency = random.Random(serial)  # capture start after the trigger
        self.power_on()

    # --- power and plug -----------------------------------------------------------------
    def power_on(self) -> None:
        """State after power-up: default settings, no sequence, counters at zero."""
        with self._lock:
            self.radio = RadioConfig()
            self._seq_buf = bytearray()
            self.tx_period: np.ndarray | None = None
            self._armed: dict | None = None
            self._capture: _Capture | None = None
            self.frame_seq = 0
            self.last_errno = 0
            self.last_errno_request = 0
            self.counters = dict(captures=0, frames_sent=0, frames_dropped=0, overflows=0,
                                 stalls=0)
            self._t0 = time.monotonic()
            self._bus_free_at = 0.0

    def unplug(self, replug_after_s: float | None = None) -> None:
        """Disappear from the bus; reappear powered-up after ``replug_after_s`` seconds."""
        with self._lock:
            self.plugged = False
            self.generation += 1
            self.claimed_by = None
        log.debug("sim %s unplugged (replug after %s s)", self.serial, replug_after_s)
        replug_after(replug_after_s, self.replug)

    @property
    def present(self) -> bool:
        """On the bus now (:class:`.usb_bus.BusDevice`): while plugged in."""
        return self.plugged

    def replug(self) -> None:
        with self._lock:
            self.power_on()
            self.address = _next_address()
            self.plugged = True
        log.debug("sim %s replugged at address %d", self.serial, self.address)

    def age_clock(self, seconds: float) -> None:
        """Make the device ``seconds`` longer powered up: its sample counter jumps ahead by
        ``seconds × sample rate`` (a device in the field has run for hours before a replug
        restarts its counter)."""
        with self._lock:
            self._t0 -= seconds

    def sample_counter(self, now: float | None = None) -> int:
        now = time.monotonic() if now is None else now
        return int((now - self._t0) * self.radio.sample_rate_hz)

    # --- EP0 vendor requests ------------------------------------------------------------
    def control(self, code: int, w_value: int, w_index: int, data: bytes,
                timeout_s: float | None) -> bytes | None:
        """Handle one vendor request; return the IN data stage (``None`` for OUT)."""
        req = p.REQUESTS_BY_CODE.get(code)
        name = req.name if req else f"0x{code:02x}"
        fault = self.faults.check("control", request=name)
        if fault is not None:
            if fault.kind == "control_timeout":
                _sleep(timeout_s)
                raise timeout_error()
            if fault.kind == "unplug":
                self.unplug(fault.params.get("replug_after_s"))
                raise no_device()
            if fault.kind == "stall":
                self._record_stall(int(fault.params.get("errno", p.ERRNO_BY_NAME["EIO"])), code)
                raise pipe_error()
        with self._lock:
            try:
                if req is None:
                    raise _Stall(p.ERRNO_BY_NAME["EOPNOTSUPP"])
                handler = getattr(self, "_req_" + req.name.lower())
                return handler(req, w_value, data)
            except _Stall as stall:
                self._record_stall(stall.errno, code)
                raise pipe_error() from None

    def _record_stall(self, errno: int, code: int) -> None:
        with self._lock:
            self.last_errno, self.last_errno_request = errno, code
            self.counters["stalls"] += 1

    @staticmethod
    def _args(req: p.Request, data: bytes) -> dict:
        if len(data) != req.size:
            raise _Stall(p.ERRNO_BY_NAME["EBADMSG"])
        return req.unpack(data)

    def _req_get_info(self, req, w_value, data):
        caps = p.CAPABILITY_ACCUMULATE | p.CAPABILITY_FULL_DUPLEX | p.CAPABILITY_SAMPLE_COUNTER
        return req.pack(self.api_version, *FIRMWARE_VERSION, caps, k.ADC_FULL_SCALE_CODE,
                        MAX_SEQUENCE_LENGTH, self.frame_max_samples, MAX_PERIODS,
                        p.BULK_MAX_PACKET, self.serial.encode("ascii"))

    def _req_get_status(self, req, w_value, data):
        state = STATE_IDLE
        if self._capture is not None:
            state = STATE_CAPTURING
        elif self._armed is not None:
            state = STATE_ARMED
        c = self.counters
        return req.pack(self.sample_counter(), c["captures"], c["frames_sent"],
                        c["frames_dropped"], c["overflows"], c["stalls"], state, self.last_errno)

    def _req_get_last_error(self, req, w_value, data):
        out = req.pack(self.last_errno, self.last_errno_request)
        self.last_errno, self.last_errno_request = 0, 0
        return out

    def _req_reset(self, req, w_value, data):
        self._capture = None
        self._armed = None
        self.frame_seq = 0
        self.last_errno, self.last_errno_request = 0, 0

    def _set(self, data: bytes, req: p.Request, lo: float, hi: float) -> float:
        value = next(iter(self._args(req, data).values()))
        if not (lo <= value <= hi):
            raise _Stall(p.ERRNO_BY_NAME["ERANGE"])
        if self._capture is not None:
            raise _Stall(p.ERRNO_BY_NAME["EBUSY"])
        return value

    @staticmethod
    def _coerce(value: float, step: float | None) -> float:
        return value if step is None else round(value / step) * step

    def _req_set_carrier(self, req, w_value, data):
        carrier = self._coerce(self._set(data, req, *CARRIER_RANGE_HZ), self.lo_step_hz)
        self.radio = replace(self.radio, carrier_hz=carrier)

    def _req_set_sample_rate(self, req, w_value, data):
        rate = self._set(data, req, *SAMPLE_RATE_RANGE_HZ)
        self.radio = replace(self.radio, sample_rate_hz=rate,
                             bandwidth_hz=min(self.radio.bandwidth_hz, rate))

    def _req_set_bandwidth(self, req, w_value, data):
        bw = self._set(data, req, SAMPLE_RATE_RANGE_HZ[0], self.radio.sample_rate_hz)
        self.radio = replace(self.radio, bandwidth_hz=bw)

    def _req_set_tx_power(self, req, w_value, data):
        power = self._coerce(self._set(data, req, *TX_POWER_RANGE_DBM), self.gain_step_db)
        self.radio = replace(self.radio, tx_power_dbm=power)

    def _req_set_rx_gain(self, req, w_value, data):
        gain = self._coerce(self._set(data, req, *RX_GAIN_RANGE_DB), self.gain_step_db)
        self.radio = replace(self.radio, rx_gain_db=gain)

    def _req_get_settings(self, req, w_value, data):
        r = self.radio
        return req.pack(r.carrier_hz, r.sample_rate_hz, r.bandwidth_hz, r.tx_power_dbm,
                        r.rx_gain_db)

    def _req_get_limits(self, req, w_value, data):
        return req.pack(*CARRIER_RANGE_HZ, *SAMPLE_RATE_RANGE_HZ, SAMPLE_RATE_RANGE_HZ[0],
                        self.radio.sample_rate_hz, *TX_POWER_RANGE_DBM, *RX_GAIN_RANGE_DB)

    def _req_seq_write(self, req, w_value, data):
        if len(data) == 0 or len(data) > p.SEQ_CHUNK_BYTES or len(data) % 4:
            raise _Stall(p.ERRNO_BY_NAME["EINVAL"])
        offset = w_value * p.SEQ_CHUNK_BYTES
        if offset + len(data) > MAX_SEQUENCE_LENGTH * 4:
            raise _Stall(p.ERRNO_BY_NAME["ERANGE"])
        if w_value == 0:
            self._seq_buf = bytearray()
        if offset != len(self._seq_buf):
            raise _Stall(p.ERRNO_BY_NAME["EINVAL"])  # chunks must arrive in order
        self._seq_buf += data

    def _req_seq_commit(self, req, w_value, data):
        args = self._args(req, data)
        length, crc = args["length"], args["crc32"]
        if not 1 <= length <= MAX_SEQUENCE_LENGTH:
            raise _Stall(p.ERRNO_BY_NAME["ERANGE"])
        if length * 4 != len(self._seq_buf) or p.frame_crc(bytes(self._seq_buf)) != crc:
            raise _Stall(p.ERRNO_BY_NAME["EBADMSG"])
        iq = np.frombuffer(bytes(self._seq_buf), dtype="<i2").reshape(-1, 2).astype(np.float64)
        self.tx_period = iq[:, 0] + 1j * iq[:, 1]
        prepare = getattr(self.synthesiser, "prepare", None)
        if prepare is not None:  # a synthesiser that can get ready for these settings
            prepare(self.radio)
        self.radio = replace(self.radio, sequence_length=length)
        self._capture = None
        self._armed = None

    def _req_capture_arm(self, req, w_value, data):
        args = self._args(req, data)
        if self._capture is not None:
            raise _Stall(p.ERRNO_BY_NAME["EBUSY"])
        if self.tx_period is None:
            raise _Stall(p.ERRNO_BY_NAME["ENODATA"])
        if args["format"] not in p.FORMAT_NAMES or not 1 <= args["periods"] <= MAX_PERIODS:
            raise _Stall(p.ERRNO_BY_NAME["EINVAL"])
        if not 0 <= args["sector"] < k.N_SECTORS:
            raise _Stall(p.ERRNO_BY_NAME["ERANGE"])
        self._armed = args

    def _req_capture_trigger(self, req, w_value, data):
        if self._armed is None:
            raise _Stall(p.ERRNO_BY_NAME["ENODATA"])
        if self._capture is not None:
            raise _Stall(p.ERRNO_BY_NAME["EBUSY"])
        a, self._armed = self._armed, None
        # the capture starts at the next period boundary of the running transmission: some
        # time within one period after the trigger (seeded per unit, so runs repeat)
        period_s = len(self.tx_period) / self.radio.sample_rate_hz
        now = time.monotonic() + self._start_latency.uniform(0.0, period_s)
        overflow = self.faults.check("trigger") is not None
        self._capture = _Capture(
            capture_id=a["capture_id"], sector_tag=a["sector"], fmt=p.FORMAT_NAMES[a["format"]],
            periods=a["periods"], discard=a["discard_periods"],
            period_length=len(self.tx_period), trigger_time=now,
            start_sample=self.sample_counter(now),
            rf_sector=self.switch.selected_sector() if self.switch else None,
            overflow=overflow)
        self.counters["captures"] += 1
        n_periods = a["discard_periods"] + a["periods"]
        air_s = n_periods * len(self.tx_period) / self.radio.sample_rate_hz
        self.capture_log.append((now, now + air_s, self._capture.rf_sector, n_periods))
        if overflow:
            self.counters["overflows"] += 1
        # the radio captures in the background while the host goes on (air time)
        threading.Thread(target=self._synthesise, args=(self._capture,), daemon=True,
                         name=f"sim-capture-{self.serial}").start()

    def _synthesise(self, cap: _Capture) -> None:
        try:
            cap.frames = self._build_frames(cap)
        except BaseException as exc:  # surfaced to the host as an EIO error on its next read
            log.warning("sim %s: capture %d synthesis failed: %s", self.serial, cap.capture_id,
                        exc)
            cap.error = exc
        finally:
            cap.ready.set()

    def _req_capture_abort(self, req, w_value, data):
        self._capture = None
        self._armed = None

    # --- capture synthesis and bulk IN --------------------------------------------------
    def _build_frames(self, cap: _Capture) -> list[tuple[float, bytes]]:
        radio = replace(self.radio, periods=cap.periods, discard_periods=cap.discard)
        n = cap.period_length
        n_periods = cap.discard + cap.periods
        if cap.rf_sector is None:
            iq, clipped = NoiseSynthesiser()(radio, self.tx_period, None, n_periods,
                                             cap.start_sample)
        else:
            iq, clipped = self.synthesiser(radio, self.tx_period, cap.rf_sector, n_periods,
                                           cap.start_sample)
        flags = p.FrameFlags.NONE
        if clipped:
            flags |= p.FrameFlags.CLIPPED
        if cap.overflow:
            flags |= p.FrameFlags.OVERFLOW
        offset = cap.start_sample
        if cap.fmt == "ci32":
            kept = iq[cap.discard * n:].reshape(cap.periods, n, 2)
            samples = kept.sum(axis=0, dtype=np.int32)
            flags |= p.FrameFlags.ACCUMULATED
            offset += cap.discard * n
        else:
            samples = np.ascontiguousarray(iq, dtype=np.int16)
        payload = memoryview(samples.astype(p.SAMPLE_DTYPES[cap.fmt], copy=False).tobytes())
        bps = p.BYTES_PER_SAMPLE[cap.fmt]
        total = samples.shape[0]
        fs = radio.sample_rate_hz
        frames = []
        for start in range(0, total, self.frame_max_samples):
            count = min(self.frame_max_samples, total - start)
            last = start + count >= total
            hdr = p.FrameHeader(flags | (p.FrameFlags.LAST if last else 0), 0, cap.capture_id,
                                offset, start, count, total, cap.fmt, cap.sector_tag,
                                cap.periods)
            captured = n_periods * n if cap.fmt == "ci32" else start + count
            frames.append((cap.trigger_time + captured / fs,
                           (hdr, payload[start * bps:(start + count) * bps])))
        return frames

    def bulk_read(self, buff, timeout_s: float | None) -> int:
        """Deliver the next capture frame into ``buff``; honours ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            cap = self._capture
            if cap is not None and not cap.ready.is_set():
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                if not cap.ready.wait(left):
                    raise timeout_error()
            if cap is not None and cap.error is not None:
                raise USBError(f"capture synthesis failed: {cap.error}", -1, errno_mod.EIO)
            with self._lock:
                if cap is not self._capture:
                    continue  # aborted or replaced meanwhile
                pending = cap is not None and cap.next_frame < len(cap.frames)
                if pending:
                    ready_at, (hdr, payload) = cap.frames[cap.next_frame]
                    n_bytes = p.FRAME_HEADER_BYTES + len(payload) + p.FRAME_CRC_BYTES
                    done = self._bus_done(ready_at, n_bytes)
            if not pending or (deadline is not None and done > deadline):
                _sleep_until(deadline)  # nothing (in time): the frame, if any, stays queued
                raise timeout_error()
            with self._lock:
                fault = self.faults.check("bulk")
                kind = fault.kind if fault is not None else None
                if kind == "bulk_timeout":
                    pass  # the device hangs this once; the frame stays queued
                else:
                    seq = self.frame_seq
                    self.frame_seq = (self.frame_seq + 1) & 0xFFFFFFFF
                    cap.next_frame += 1
                    if cap.next_frame >= len(cap.frames):
                        self._capture = None
                    if kind == "sequence_gap":
                        self.counters["frames_dropped"] += 1
                    else:
                        self._bus_free_at = done
            if kind == "bulk_timeout":
                _sleep_until(deadline)
                raise timeout_error()
            if kind == "bulk_unplug":
                self.unplug(fault.params.get("replug_after_s"))
                raise no_device()
            if kind == "sequence_gap":
                continue  # lost on the device: the host sees the next frame's seq jump
            data = p.build_frame(replace(hdr, seq=seq), payload)
            if kind == "short_read":
                keep = float(fault.params.get("keep_fraction", 0.5))
                data = data[:max(1, int(len(data) * keep))]
            elif kind == "crc_error":
                corrupt = bytearray(data)
                corrupt[p.FRAME_HEADER_BYTES + len(payload) // 2] ^= 0x5A
                data = bytes(corrupt)
            now = time.monotonic()
            wait_s = done - now
            # bus time owed below the quantum is carried, but a frame never leaves before
            # its last sample has been captured
            if self.realtime and (wait_s > BUS_SLEEP_QUANTUM_S or ready_at > now):
                time.sleep(max(wait_s, ready_at - now))
            if not self.plugged:
                raise no_device()
            if len(data) > len(buff) * buff.itemsize:
                raise USBError("Overflow", p.LIBUSB_ERROR_OVERFLOW, errno_mod.EOVERFLOW)
            memoryview(buff).cast("B")[:len(data)] = data
            with self._lock:
                self.counters["frames_sent"] += 1
            return len(data)

    def _bus_done(self, ready_at: float, n_bytes: int) -> float:
        """When a transfer of ``n_bytes`` available at ``ready_at`` would complete."""
        now = time.monotonic()
        if not self.realtime:
            return now
        start = max(now, ready_at, self._bus_free_at)
        return start + (n_bytes / self.bus_rate_bytes_s if self.bus_rate_bytes_s else 0.0)


def _sleep(timeout_s: float | None) -> None:
    if timeout_s is None:
        raise USBError("infinite timeout requested from a faulty simulated device",
                       p.LIBUSB_ERROR_TIMEOUT, errno_mod.ETIMEDOUT)
    time.sleep(timeout_s)


def _sleep_until(deadline: float | None) -> None:
    if deadline is None:
        raise USBError("infinite timeout requested from an idle simulated device",
                       p.LIBUSB_ERROR_TIMEOUT, errno_mod.ETIMEDOUT)
    left = deadline - time.monotonic()
    if left > 0:
        time.sleep(left)


# --- the pyusb backend ----------------------------------------------------------------------
class SimUsbBackend(SimBusBackend[SimTransceiverFirmware]):
    """A pyusb backend whose bus holds simulated sectormap transceivers."""

    # SuperSpeed, one vendor-class interface with bulk IN and OUT endpoints
    layout = DescriptorLayout(
        bcdUSB=0x0320, bMaxPacketSize0=9, idVendor=p.USB_VENDOR_ID, idProduct=p.USB_PRODUCT_ID,
        iSerialNumber=3, bus=1, speed=usb.util.SPEED_SUPER, wTotalLength=32, bMaxPower=112,
        bInterfaceNumber=p.INTERFACE_NUMBER, bInterfaceClass=0xFF,
        endpoints=(p.EP_CAPTURE_IN, p.EP_RESERVED_OUT), transfer_type=usb.util.ENDPOINT_TYPE_BULK,
        wMaxPacketSize=p.BULK_MAX_PACKET, bInterval=0)

    def detach(self, firmware: SimTransceiverFirmware) -> None:
        """Take ``firmware`` off the bus: it is unplugged for good."""
        super().detach(firmware)
        firmware.unplug(None)

    def bcd_device(self, device: SimTransceiverFirmware) -> int:
        return device.api_version

    # handles
    def check_open(self, device: SimTransceiverFirmware) -> None:
        """Without the udev rules the host user may not open it: ``LIBUSB_ERROR_ACCESS``."""
        if device.access_denied:
            raise _access_denied()

    def device_lock(self, device: SimTransceiverFirmware) -> AbstractContextManager[object]:
        """Handles are counted and claimed under the firmware's own lock."""
        return device._lock

    # no kernel driver binds a vendor-class interface
    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        pass

    def attach_kernel_driver(self, dev_handle, intf):
        pass

    def reset_device(self, dev_handle):
        fw = dev_handle.check()
        fw.unplug(0.0)  # a port reset re-enumerates the device
        raise no_device()

    # transfers
    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        fw = dev_handle.check()
        timeout_s = None if not timeout else timeout / 1000.0
        rtype = bmRequestType & (3 << 5)
        is_in = bool(bmRequestType & 0x80)
        if rtype == usb.util.CTRL_TYPE_STANDARD:
            if bRequest == 0x06 and is_in:  # GET_DESCRIPTOR
                reply = self._descriptor(fw, wValue >> 8, wValue & 0xFF)
                return fill(data, reply)
            raise pipe_error()
        if rtype != usb.util.CTRL_TYPE_VENDOR:
            raise pipe_error()
        out = b"" if is_in else bytes(data)
        reply = fw.control(bRequest, wValue, wIndex, out, timeout_s)
        dev_handle.check()
        if is_in:
            return fill(data, reply or b"")
        return len(out)

    def _descriptor(self, fw: SimTransceiverFirmware, dtype: int, index: int) -> bytes:
        if dtype == usb.util.DESC_TYPE_STRING:
            return string_descriptor(index, {1: p.MANUFACTURER, 2: p.PRODUCT, 3: fw.serial})
        raise pipe_error()

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        fw = dev_handle.check()
        if ep != p.EP_CAPTURE_IN:
            raise pipe_error()
        n = fw.bulk_read(buff, None if not timeout else timeout / 1000.0)
        dev_handle.check()
        return n

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        dev_handle.check()
        raise pipe_error()  # EP 0x01 is reserved in API 1.x

