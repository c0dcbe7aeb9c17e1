"""A node: one transceiver, one sector switch and an optional calibration handle.

:meth:`Node.sweep` selects each sector (acknowledged and read back), captures it and
returns one tagged :class:`Capture` per sector. Faults are survived where they can be:
a lost or bad capture (timeout, short read, CRC error, sequence gap, overflow, transient
device errno) is retried, an unplugged transceiver is reconnected, and everything is
counted in :attr:`Node.counters`; a capture that is still bad after the last retry is
delivered with its flags, never dropped and never marked good. A sector the switch cannot
reach (read back as another one on every attempt) raises :class:`SwitchStateError` rather
than being passed on under a wrong tag. A vanished switch port or connection is reopened
like the transceiver; switch faults are capped per sweep (``switch_fault_limit`` failed
switch windows, then the switch's typed error).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import (
    BAD_CAPTURE_FLAGS,
    Capture,
    CaptureFlags,
    ConfigError,
    RadioConfig,
)
from sectormap.firmware_iface.errors import (
    CommandFailedError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    ProtocolError,
    SwitchStateError,
)
from sectormap.firmware_iface.protocol import is_transient
from sectormap.firmware_iface.radio import Radio, RawCapture, open_radio
from sectormap.firmware_iface.switch import DEFAULT_SWITCH_RETRIES, SectorSwitch
from sectormap.firmware_iface.transceiver import DEFAULT_RECONNECT_TIMEOUT_S

log = logging.getLogger(__name__)

DEFAULT_CAPTURE_RETRIES = 2  # extra attempts for one sector dwell within a sweep
VERIFY_MODES = ("during", "before", "none")
# the next sector's set command waits for the capture's air time plus one period (the
# capture starts within one period of the trigger acknowledgement) plus this margin
PIPELINE_MARGIN_S = 50e-6
# failed switch windows (a reply or a resynchronisation that did not come) a sweep survives;
# the last one raises the switch's typed error (docs/protocol.md section 2.3)
DEFAULT_SWITCH_FAULT_LIMIT = DEFAULT_SWITCH_RETRIES + 1
NOT_GOOD_FLAGS = BAD_CAPTURE_FLAGS | CaptureFlags.SECTOR_UNVERIFIED

COUNTER_NAMES = ("sweeps", "captures", "retries", "bad_captures", "delivered_bad",
                 "timeouts", "device_errors", "disconnects", "reconnects", "sector_mismatches",
                 "pipeline_fallbacks", "switch_reconnects")


@dataclass(frozen=True)
class SweepTiming:
    """Wall-clock timing of the last sweep, in seconds."""

    started_s: float
    duration_s: float


class Node:
    """Transceiver + switch of one node, sweeping the eight sectors.

    ``fmt`` is ``"ci16"`` (raw periods) or ``"ci32"`` (on-device accumulation).
    ``verify`` says when the switch position is read back: ``"during"`` (default) sends the
    query right after the trigger and checks its reply after the capture, so the serial
    round trip overlaps the dwell; ``"before"`` reads back before triggering; ``"none"``
    trusts the acknowledgement and flags every capture ``SECTOR_UNVERIFIED`` (not good).
    A capture read back on another sector is flagged ``SECTOR_MISMATCH`` and redone.
    ``pipeline`` (default, not with ``verify="before"``) sends the next sector's set
    command as soon as the current capture's air time is over and collects its
    acknowledgement before the next trigger, so the switch round trip overlaps the USB
    transfer; any fault falls back to a plain acknowledged set.
    ``calibration`` is an opaque object for the DSP, carried along.
    ``switch_fault_limit`` caps the failed switch windows of one sweep (see
    :attr:`SectorSwitch.fault_budget`): the one that reaches it raises.
    """

    def __init__(self, node_id: int, transceiver: Radio, switch: SectorSwitch, *,
                 calibration: object | None = None, fmt: str = "ci16",
                 retries: int = DEFAULT_CAPTURE_RETRIES, verify: str = "during",
                 pipeline: bool = True,
                 capture_timeout_s: float | None = None,
                 reconnect_timeout_s: float = DEFAULT_RECONNECT_TIMEOUT_S,
                 switch_fault_limit: int = DEFAULT_SWITCH_FAULT_LIMIT) -> None:
        if fmt not in ("ci16", "ci32"):
            raise ConfigError(f"node format must be ci16 or ci32, got {fmt!r}", key="format",
                              value=fmt)
        if verify not in VERIFY_MODES:
            raise ConfigError(f"node verify must be one of {VERIFY_MODES}, got {verify!r}",
                              key="verify", value=verify)
        if not (isinstance(retries, int) and retries >= 0):
            raise ConfigError(f"node retries must be an integer >= 0, got {retries!r}",
                              key="retries", value=retries)
        self.node_id = node_id
        self.transceiver = transceiver
        self.switch = switch
        self.calibration = calibration
        self.fmt = fmt
        self.retries = retries
        self.verify = verify
        self.pipeline = pipeline
        self.capture_timeout_s = capture_timeout_s
        self.reconnect_timeout_s = reconnect_timeout_s
        if not (isinstance(switch_fault_limit, int) and switch_fault_limit >= 1):
            raise ConfigError(f"node switch_fault_limit must be an integer >= 1, got "
                              f"{switch_fault_limit!r}", key="switch_fault_limit",
                              value=switch_fault_limit)
        self.switch_fault_limit = switch_fault_limit
        self.counters: Counter[str] = Counter({name: 0 for name in COUNTER_NAMES})
        self.last_timing: SweepTiming | None = None
        self._sweep_id = 0
        self._radio: RadioConfig | None = None

    @classmethod
    def open(cls, node_id: int, radio_args: str, switch_url: str, **kwargs) -> Node:
        """Open the radio (args string: any registered kind, :func:`~.radio.open_radio`) and
        the switch (pyserial URL) of a node."""
        switch_kwargs = {key: kwargs.pop(key) for key in ("baudrate", "switch_timeout_s",
                                                          "switch_retries") if key in kwargs}
        if "switch_timeout_s" in switch_kwargs:
            switch_kwargs["timeout_s"] = switch_kwargs.pop("switch_timeout_s")
        if "switch_retries" in switch_kwargs:
            switch_kwargs["retries"] = switch_kwargs.pop("switch_retries")
        control_timeout = kwargs.pop("control_timeout_s", None)
        trx = (open_radio(radio_args) if control_timeout is None
               else open_radio(radio_args, control_timeout_s=control_timeout))
        try:
            sw = SectorSwitch.open(switch_url, **switch_kwargs)
        except BaseException:
            trx.close()
            raise
        try:
            return cls(node_id, trx, sw, **kwargs)
        except BaseException:  # e.g. a bad node option: release both devices again
            trx.close()
            sw.close()
            raise

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.transceiver.close()
        self.switch.close()

    @property
    def radio(self) -> RadioConfig | None:
        """The settings the radio applied (its actual values; ``None`` before
        :meth:`configure`)."""
        return self._radio

    def configure(self, radio: RadioConfig, sequence: np.ndarray) -> None:
        """Apply ``radio`` and upload one period of the sounding sequence (complex [N])."""
        if len(sequence) != radio.sequence_length:
            raise ConfigError(f"sequence has {len(sequence)} samples but radio.sequence_length "
                              f"is {radio.sequence_length}", key="sequence_length",
                              value=len(sequence))
        self.transceiver.configure(radio)
        self.transceiver.upload_sequence(sequence)
        # the settings the radio really applied (a coerced carrier, gain or rate)
        self._radio = self.transceiver.radio

    def all_counters(self) -> dict[str, int]:
        """Node, transceiver and switch counters in one flat dict (prefixed)."""
        out = {f"node.{key}": v for key, v in self.counters.items()}
        out.update({f"usb.{key}": v for key, v in self.transceiver.counters.items()})
        out.update({f"switch.{key}": v for key, v in self.switch.counters.items()})
        return out

    # --- sweeping -------------------------------------------------------------------------
    def sweep(self, sectors: tuple[int, ...] | range = range(k.N_SECTORS)) -> tuple[Capture, ...]:
        """One capture per sector, in order, each tagged with node, sector and sweep id."""
        if self._radio is None:
            raise ConfigError("node not configured: call configure(radio, sequence) first",
                              key="radio", value=None)
        sweep_id = self._sweep_id
        self._sweep_id += 1
        started = time.time()
        t0 = time.perf_counter()
        order = list(sectors)
        self.switch.fault_budget = self.switch_fault_limit
        try:
            captures = tuple(
                self._capture_sector(sector, sweep_id,
                                     order[i + 1] if i + 1 < len(order) else None)
                for i, sector in enumerate(order))
        finally:
            try:
                self.switch.abandon_set()  # a sweep never leaves an acknowledgement unread
            except DeviceError as exc:  # the sweep's own outcome matters more
                log.debug("node %d: collecting the last set failed: %s", self.node_id, exc)
            self.switch.fault_budget = None
        self.last_timing = SweepTiming(started, time.perf_counter() - t0)
        self.counters["sweeps"] += 1
        return captures

    def _capture_sector(self, sector: int, sweep_id: int, next_sector: int | None) -> Capture:
        radio = self._radio
        last_exc: Exception | None = None
        raw: RawCapture | None = None
        flags = CaptureFlags.NONE
        for attempt in range(self.retries + 1):
            if attempt:
                self.counters["retries"] += 1
            try:
                raw, flags = self._dwell(sector, radio, next_sector)
            except DeviceDisconnectedError as exc:
                last_exc = exc
                raw = None
                if exc.device == self.switch.url:  # its port or connection vanished
                    self.transceiver.abort_quietly()
                    self.switch.reconnect(self.reconnect_timeout_s)
                    self.counters["switch_reconnects"] += 1
                    continue
                self.counters["disconnects"] += 1
                self.transceiver.reconnect(self.reconnect_timeout_s)
                self.counters["reconnects"] += 1
                raw = None
                continue
            except DeviceTimeoutError as exc:
                if exc.device == self.switch.url:
                    raise  # the switch driver already retried
                last_exc = exc
                self.counters["timeouts"] += 1
                self.transceiver.abort_quietly()
                raw = None
                continue
            except CommandFailedError as exc:
                if not is_transient(exc.errno):
                    raise
                last_exc = exc
                self.counters["device_errors"] += 1
                raw = None
                continue
            if flags & NOT_GOOD_FLAGS:
                self.counters["bad_captures"] += 1
                if attempt < self.retries:
                    continue
                if flags & CaptureFlags.SECTOR_MISMATCH:
                    raise SwitchStateError(
                        f"switch {self.switch.url}: sector {sector} read back as another "
                        f"sector during {attempt + 1} capture(s); no capture passed on under "
                        f"a wrong tag", device=self.switch.url)
                self.counters["delivered_bad"] += 1
            break
        if raw is None:
            assert last_exc is not None
            raise last_exc
        if attempt:
            flags |= CaptureFlags.RETRIED
        self.counters["captures"] += 1
        return Capture(node_id=self.node_id, sector=sector, sweep_id=sweep_id,
                       capture_id=raw.capture_id, sample_offset=raw.sample_offset,
                       timestamp_s=raw.timestamp_s, sample_rate_hz=raw.sample_rate_hz,
                       format=raw.format, period_length=raw.period_length,
                       periods=raw.periods, discard_periods=raw.discard_periods,
                       full_scale=raw.full_scale, samples=raw.samples, flags=flags)

    def _select(self, sector: int) -> None:
        """Make ``sector`` the acknowledged switch position (collecting a pipelined set)."""
        sw = self.switch
        if sw.pending_set == sector:
            try:
                sw.end_set()
                return
            except (DeviceTimeoutError, ProtocolError, SwitchStateError) as exc:
                self._check_switch_faults(exc)
                self.counters["pipeline_fallbacks"] += 1
        sw.set_sector(sector, verify=self.verify == "before")  # drops a set in flight

    def _dwell(self, sector: int, radio: RadioConfig,
               next_sector: int | None) -> tuple[RawCapture, CaptureFlags]:
        """Select, capture and verify one sector once; the flags include the verification.

        With ``pipeline`` the set command for ``next_sector`` is sent once this capture's
        air time is over, so the serial round trip overlaps the USB transfer.
        """
        trx, sw = self.transceiver, self.switch
        self._select(sector)
        trx.arm(sector, periods=radio.periods, discard=radio.discard_periods, fmt=self.fmt)
        trx.trigger()
        air_end = time.perf_counter() + radio.dwell_s + radio.sequence_length / \
            radio.sample_rate_hz + PIPELINE_MARGIN_S
        if self.verify == "during":
            sw.begin_readback()  # the reply travels while the capture runs
        if self.pipeline and next_sector is not None and self.verify != "before":
            wait_s = air_end - time.perf_counter()
            if wait_s > 0:
                time.sleep(wait_s)  # never switch before the capture's air time is over
            sw.begin_set(next_sector)
        try:
            raw = trx.read_capture(timeout_s=self.capture_timeout_s)
        except Exception:
            if self.verify == "during":
                self._drain_readback()
            raise
        flags = raw.flags
        if self.verify == "during":
            try:
                seen = sw.end_readback()
            except (DeviceTimeoutError, ProtocolError) as exc:
                self._check_switch_faults(exc)
                flags |= CaptureFlags.SECTOR_UNVERIFIED
            else:
                if seen != sector:
                    self.counters["sector_mismatches"] += 1
                    flags |= CaptureFlags.SECTOR_MISMATCH
        elif self.verify == "none":
            flags |= CaptureFlags.SECTOR_UNVERIFIED
        return raw, flags

    def _drain_readback(self) -> None:
        """Collect the pending read-back reply so it cannot answer the next command."""
        try:
            self.switch.end_readback()
        except (DeviceTimeoutError, ProtocolError) as exc:
            self._check_switch_faults(exc)

    def _check_switch_faults(self, exc: Exception) -> None:
        """Raise a switch error the node survived once the sweep's fault limit is reached."""
        if self.switch.budget_exhausted:
            raise type(exc)(f"{exc} (the sweep's limit of {self.switch_fault_limit} failed "
                            f"switch windows is reached)", device=self.switch.url) from exc
