"""Errors of the driver layer: devices that are missing, busy, gone, slow or misbehaving.

Each carries the device and, where the device reported one, its errno; they are raised
``from`` the pyusb or pyserial error that caused them. Overflow, sequence gaps and clipping
are not exceptions: they are flags and counters on the data
(:class:`~sectormap.firmware_iface.base.CaptureFlags`). The root of every sectormap error,
:class:`~sectormap.firmware_iface.base.SectormapError`, is in the base module.
"""

from __future__ import annotations

from sectormap.firmware_iface.base import SectormapError


class DeviceError(SectormapError):
    """A device (transceiver or switch) failed."""

    def __init__(self, message: str, *, device: str | None = None) -> None:
        super().__init__(message)
        self.device = device


class DeviceNotFoundError(DeviceError):
    """No device matches the given args string or URL."""


# what a user without the udev rules must do (the rules and how to install them)
UDEV_HINT = "install the udev rules (docs/protocol.md section 4)"


class DevicePermissionError(DeviceError, PermissionError):
    """The device is there but this user may not open it (no udev rules, no group)."""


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
    """A reply or frame from the device does not follow the protocol (a bad CRC included)."""


class VersionMismatchError(DeviceError):
    """The device's firmware API version is not one this host supports."""


class SwitchStateError(DeviceError):
    """The sector switch is not in the state it was commanded to."""
