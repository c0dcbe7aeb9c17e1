"""The one exception tree of sectormap.

Everything raised on purpose derives from :class:`SectormapError`. Driver errors carry the
device and, where the device reported one, its errno; they are raised ``from`` the pyusb or
pyserial error that caused them. Overflow, sequence gaps and clipping are not exceptions:
they are flags and counters on the data (see :class:`~sectormap.firmware_iface.capture.CaptureFlags`).
"""

from __future__ import annotations


class SectormapError(Exception):
    """Base of every error sectormap raises on purpose."""


# --- configuration and input files --------------------------------------------------------
class ConfigError(SectormapError, ValueError):
    """A configuration value is invalid. The message names the key and the bad value."""

    def __init__(self, message: str, *, key: str | None = None, value: object = None) -> None:
        super().__init__(message)
        self.key = key
        self.value = value


class SceneError(ConfigError):
    """A simulated scene or paths file is invalid (unknown material, node outside, …)."""


# --- devices ------------------------------------------------------------------------------
class DeviceError(SectormapError):
    """A device (transceiver or switch) failed."""

    def __init__(self, message: str, *, device: str | None = None) -> None:
        super().__init__(message)
        self.device = device


class DeviceNotFoundError(DeviceError):
    """No device matches the given args string or URL."""


class DeviceBusyError(DeviceError):
    """The device is claimed by another process."""


class DeviceDisconnectedError(DeviceError):
    """The device went away (unplugged, reset) while in use."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """A device operation did not complete within its timeout."""


class CommandFailedError(DeviceError):
    """The device refused a request and reported an errno."""

    def __init__(self, message: str, *, errno: int, device: str | None = None) -> None:
        super().__init__(message, device=device)
        self.errno = errno


class ProtocolError(DeviceError):
    """A reply or frame from the device does not follow the protocol."""


class CRCError(ProtocolError):
    """A frame's CRC does not match its contents."""


class VersionMismatchError(DeviceError):
    """The device's firmware API version is not one this host supports."""


class SwitchStateError(DeviceError):
    """The sector switch is not in the state it was commanded to."""


# --- processing ---------------------------------------------------------------------------
class CaptureFormatError(SectormapError, ValueError):
    """Captured samples have the wrong dtype, shape, length or contents for the DSP."""


class CalibrationError(SectormapError):
    """A calibration file is invalid or was made for other radio settings."""


class EstimatorError(SectormapError, ValueError):
    """The estimator cannot produce a map from the given inputs."""


class RecordingError(SectormapError):
    """A recording cannot be written or read (bad metadata, truncated data, wrong schema)."""


class StreamError(SectormapError):
    """A map-stream message is malformed or a stream endpoint failed."""
