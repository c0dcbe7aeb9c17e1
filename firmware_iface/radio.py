"""The radio interface: what a node needs from its transceiver, and the registry of radio
backends by the kind of their args string.

A node (:class:`~sectormap.firmware_iface.node.Node`) drives its radio through
:class:`Radio` alone, so a radio other than the sectormap USB transceiver (a SoapySDR- or
UHD-backed one) is one new module: a subclass of :class:`Radio` and one
:func:`register_radio` call for its args kind (``"soapy"`` for ``soapy:driver=…``).
``docs/radios.md`` says what each method must do and what another sample rate changes.

The built-in kinds ``usb`` (the transceiver on the real bus) and ``sim`` (the simulated
bench, driven through the same pyusb calls) open
:class:`~sectormap.firmware_iface.transceiver.Transceiver`.
"""

from __future__ import annotations

import abc
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sectormap.firmware_iface.base import CaptureFlags, ConfigError, RadioConfig


@dataclass(frozen=True)
class RawCapture:
    """One dwell as a radio delivers it, before the node tags it with node and sweep.

    ``samples``: interleaved I/Q, ``ci16`` int16 ``[(discard + periods) * period_length, 2]``
    (ADC codes) or ``ci32`` int32 ``[period_length, 2]`` (the on-device sum of ``periods``
    periods). ``sample_offset``: the radio's sample counter at the first sample, never going
    backwards (``-1``: unknown); ``timestamp_s``: wall-clock time (s since epoch) of the
    last sample on the radio's sample clock; ``full_scale``: the ADC full-scale code.
    """

    capture_id: int
    sector: int
    format: str
    periods: int
    discard_periods: int
    period_length: int
    sample_offset: int
    sample_rate_hz: float
    full_scale: float
    timestamp_s: float
    samples: np.ndarray
    flags: CaptureFlags


class Radio(abc.ABC):
    """A full-duplex sounding radio: transmits the uploaded period continuously and captures
    dwells of its echoes on the receive path (behind the node's sector switch).

    Errors are the driver layer's (:mod:`~sectormap.firmware_iface.errors`):
    ``DeviceTimeoutError`` when a dwell's data does not arrive in time,
    ``DeviceDisconnectedError`` when the radio went away (then :meth:`reconnect`),
    ``CommandFailedError`` with the device's errno, ``ConfigError`` for a setting the radio
    cannot apply (naming requested and applied values). Damage to a dwell that arrived is
    not an error but :class:`CaptureFlags` on it.
    """

    counters: Counter[str]  # the radio's fault and traffic counters (names are its own)

    @property
    @abc.abstractmethod
    def serial(self) -> str:
        """The radio's serial number (or another stable name of this unit)."""

    @property
    @abc.abstractmethod
    def radio(self) -> RadioConfig | None:
        """The settings the radio **applied** (its actual, possibly coerced values), or
        ``None`` before :meth:`configure`."""

    @abc.abstractmethod
    def configure(self, radio: RadioConfig) -> None:
        """Apply carrier, rate, bandwidth, TX power and RX gain (Hz, dB, dBm), read the
        applied values back and keep them (:attr:`radio`); a value coerced beyond the
        radio's tolerance raises ``ConfigError``."""

    @abc.abstractmethod
    def upload_sequence(self, sequence: np.ndarray) -> None:
        """Load one period of the sounding sequence (complex ``[N]``, N =
        ``radio.sequence_length``; scaled to the DAC by the radio) for continuous TX."""

    @abc.abstractmethod
    def arm(self, sector: int, *, periods: int, discard: int = 1, fmt: str = "ci16") -> None:
        """Prepare a dwell of ``discard + periods`` periods tagged ``sector`` (the sector the
        node has switched to; the radio does not move the switch)."""

    @abc.abstractmethod
    def trigger(self) -> None:
        """Start the armed dwell now."""

    @abc.abstractmethod
    def read_capture(self, timeout_s: float | None = None) -> RawCapture:
        """The triggered dwell, within ``timeout_s`` seconds (``None``: the radio's own
        bound, air time + transfer time + margin)."""

    @abc.abstractmethod
    def abort_quietly(self) -> None:
        """Abandon a dwell in progress, logging (not raising) any failure."""

    @abc.abstractmethod
    def reconnect(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` s for a radio that went away, reopen it and restore its
        settings and sequence; ``DeviceDisconnectedError`` if it does not return."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the radio (never raises for a radio that went away)."""

    def capture(self, sector: int, *, periods: int, discard: int = 1, fmt: str = "ci16",
                timeout_s: float | None = None) -> RawCapture:
        """Arm, trigger and read one dwell."""
        self.arm(sector, periods=periods, discard=discard, fmt=fmt)
        self.trigger()
        return self.read_capture(timeout_s=timeout_s)

    def __enter__(self) -> Radio:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


RadioOpener = Callable[..., Radio]  # (args, **options) -> an opened Radio
_RADIO_KINDS: dict[str, RadioOpener] = {}


def register_radio(kind: str, opener: RadioOpener) -> None:
    """Make ``opener(args, control_timeout_s=…)`` open radios whose args string starts with
    ``kind:``. A kind registered twice is replaced (the last registration wins)."""
    if not kind.isidentifier():
        raise ConfigError(f"radio kind must be an identifier, got {kind!r}", key="kind",
                          value=kind)
    _RADIO_KINDS[kind] = opener


def radio_kinds() -> tuple[str, ...]:
    """The registered radio kinds."""
    _register_builtin()
    return tuple(sorted(_RADIO_KINDS))


def open_radio(args: str, **options: float) -> Radio:
    """Open the radio ``args`` names (``kind:key=value,…``) with its kind's opener;
    ``options`` (e.g. ``control_timeout_s``) go to the opener."""
    _register_builtin()
    kind = args.split(":", 1)[0]
    opener = _RADIO_KINDS.get(kind)
    if opener is None:
        raise ConfigError(f"unknown radio kind {kind!r} in {args!r}; known: "
                          f"{sorted(_RADIO_KINDS)}", key="radio", value=args)
    return opener(args, **options)


def _register_builtin() -> None:
    if "usb" in _RADIO_KINDS and "sim" in _RADIO_KINDS:
        return
    from sectormap.firmware_iface.transceiver import Transceiver
    _RADIO_KINDS.setdefault("usb", Transceiver.open)
    _RADIO_KINDS.setdefault("sim", Transceiver.open)
