"""One simulated USB bus behind pyusb: what the simulated USB devices' backends share.

The simulated transceiver (:class:`.usb_device.SimUsbBackend`) and the simulated
Mini-Circuits USB switch (:class:`.hid_device.SimHidBackend`) are ``usb.backend.IBackend``
implementations over the same bus mechanics, kept here:

* :class:`Descriptor`, the attribute bag pyusb reads libusb's descriptor structs from, and
  :class:`DescriptorLayout`, the values that differ between the devices' descriptors (all
  of them have one configuration of one interface with two endpoints);
* :class:`DeviceId`, what ``enumerate_devices`` yields: a device and the generation it had
  when it was seen, so an id taken before an unplug does not open the replugged device;
* :class:`Handle`, an open device handle that fails with ``LIBUSB_ERROR_NO_DEVICE`` once
  it is closed, the device has left the bus, or the device came back as a new one;
* :class:`SimBusBackend`, the backend base: the device list (attach / detach), enumeration,
  the descriptors from the subclass's layout, open / close, configuration and alternate
  setting, claim / release, clear-halt;
* :func:`string_descriptor` (a GET_DESCRIPTOR(STRING) reply, LANGID table at index 0),
  :func:`fill` (an IN data stage into pyusb's buffer) and the typed ``USBError``
  constructors the backends raise (:func:`no_device`, :func:`pipe_error`, :func:`busy`,
  :func:`timeout_error`).

A backend subclass keeps what its device does differently: its descriptors' values
(:attr:`SimBusBackend.layout`, :meth:`SimBusBackend.bcd_device`), its transfers, its
kernel-driver binding, and whether the host may open it (:meth:`SimBusBackend.check_open`).
A device on the bus is anything of the :class:`BusDevice` shape.
"""

from __future__ import annotations

import contextlib
import errno as errno_mod
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import ClassVar, Generic, Protocol, TypeVar

import usb.backend
import usb.util
from usb.core import USBError, USBTimeoutError

from sectormap.firmware_iface import protocol as p


# --- typed libusb errors ------------------------------------------------------------------
def no_device() -> USBError:
    """``LIBUSB_ERROR_NO_DEVICE``: the device has left the bus (or came back as a new one)."""
    return USBError("No such device (it may have been disconnected)", p.LIBUSB_ERROR_NO_DEVICE,
                    errno_mod.ENODEV)


def pipe_error() -> USBError:
    """``LIBUSB_ERROR_PIPE``: the endpoint stalled (a refused or unknown request)."""
    return USBError("Pipe error", p.LIBUSB_ERROR_PIPE, errno_mod.EPIPE)


def busy(message: str = "Resource busy") -> USBError:
    """``LIBUSB_ERROR_BUSY``: the interface is held (by another handle, or a kernel driver)."""
    return USBError(message, p.LIBUSB_ERROR_BUSY, errno_mod.EBUSY)


def timeout_error() -> USBTimeoutError:
    """``LIBUSB_ERROR_TIMEOUT``: the transfer did not complete within its timeout."""
    return USBTimeoutError("Operation timed out", p.LIBUSB_ERROR_TIMEOUT, errno_mod.ETIMEDOUT)


# --- descriptors and data stages ----------------------------------------------------------
class Descriptor:
    """Attribute bag standing in for libusb's descriptor structs."""

    def __init__(self, **fields: object) -> None:
        self.__dict__.update(fields)


@dataclass(frozen=True)
class DescriptorLayout:
    """The descriptor values of a kind of simulated device, by their USB field names.

    What is not here is the same for every simulated device: device class per interface,
    manufacturer and product at string indices 1 and 2, configuration 1 (bus-powered, no
    string) with one interface (alternate setting 0, no subclass, protocol or string) with
    two endpoints of one transfer type.
    """

    bcdUSB: int
    bMaxPacketSize0: int
    idVendor: int
    idProduct: int
    iSerialNumber: int  # 0: no serial-number string
    bus: int  # the bus number pyusb reports
    speed: int  # usb.util.SPEED_*
    wTotalLength: int
    bMaxPower: int  # in 2 mA units
    bInterfaceNumber: int
    bInterfaceClass: int
    endpoints: tuple[int, int]  # bEndpointAddress of endpoint index 0 and 1
    transfer_type: int  # bmAttributes of both endpoints (usb.util.ENDPOINT_TYPE_*)
    wMaxPacketSize: int
    bInterval: int


def string_descriptor(index: int, strings: Mapping[int, str]) -> bytes:
    """The GET_DESCRIPTOR(STRING) reply for string ``index``.

    Index 0 is the LANGID table (US English only); any other index is looked up in
    ``strings`` and sent as UTF-16LE. An index the device has no string for stalls
    (:func:`pipe_error`).
    """
    if index == 0:
        return bytes((4, usb.util.DESC_TYPE_STRING)) + p.LANGID_EN_US.to_bytes(2, "little")
    if index not in strings:
        raise pipe_error()
    text = strings[index].encode("utf-16-le")
    return bytes((2 + len(text), usb.util.DESC_TYPE_STRING)) + text


def fill(buff, reply: bytes) -> int:
    """Copy ``reply`` into pyusb's IN buffer ``buff`` (as much as fits); return the count."""
    n = min(len(buff) * buff.itemsize, len(reply))
    memoryview(buff).cast("B")[:n] = reply[:n]
    return n


# --- devices, ids and handles -------------------------------------------------------------
class BusDevice(Protocol):
    """What a simulated device shows the bus.

    ``present`` is whether it is plugged in now; ``generation`` changes at every unplug, so
    a replugged device is a new device for ids and handles taken before. ``claimed_by`` is
    the handle that claimed its interface, ``open_handles`` counts the host's open handles.
    """

    address: int
    claimed_by: object | None
    open_handles: int

    @property
    def present(self) -> bool: ...

    @property
    def generation(self) -> int: ...


DeviceT = TypeVar("DeviceT", bound=BusDevice)


@dataclass(frozen=True)
class DeviceId(Generic[DeviceT]):
    """A device as ``enumerate_devices`` saw it: the device and its generation then."""

    device: DeviceT
    generation: int


class Handle(Generic[DeviceT]):
    """An open device handle: valid while open and while its device is the one it opened."""

    def __init__(self, device: DeviceT, generation: int) -> None:
        self.device = device
        self.generation = generation
        self.open = True

    def check(self) -> DeviceT:
        """The device, or :func:`no_device` when the handle is closed, the device has left
        the bus, or it was replugged since the handle was opened."""
        dev = self.device
        if not self.open or not dev.present or dev.generation != self.generation:
            raise no_device()
        return dev


# --- the backend base ---------------------------------------------------------------------
class SimBusBackend(usb.backend.IBackend, Generic[DeviceT]):
    """A pyusb backend whose bus holds simulated devices (the parts all of them share).

    Subclasses set :attr:`layout` and :meth:`bcd_device` (the descriptors' values) and
    provide the transfers and the kernel-driver methods; they may refuse to open a device
    (:meth:`check_open`) and serialise handle bookkeeping with the device's own lock
    (:meth:`device_lock`).
    """

    layout: ClassVar[DescriptorLayout]

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()
        self._devices: list[DeviceT] = []

    # the bus
    def attach(self, device: DeviceT) -> None:
        """Put ``device`` on the bus (once)."""
        with self._lock:
            if device not in self._devices:
                self._devices.append(device)

    def detach(self, device: DeviceT) -> None:
        """Take ``device`` off the bus."""
        with self._lock:
            if device in self._devices:
                self._devices.remove(device)

    @property
    def devices(self) -> list[DeviceT]:
        """The devices on the bus, in attach order (a copy)."""
        with self._lock:
            return list(self._devices)

    def port_number(self, device: DeviceT) -> int:
        """The hub port ``device`` sits on: its place on the bus, from 1."""
        return (self.devices.index(device) if device in self.devices else 0) + 1

    # hooks
    def bcd_device(self, device: DeviceT) -> int:
        """The device's release number (``bcdDevice``)."""
        raise NotImplementedError

    def check_open(self, device: DeviceT) -> None:
        """Raise to refuse the host a handle to a present device (default: allowed)."""

    def device_lock(self, device: DeviceT) -> contextlib.AbstractContextManager[object]:
        """The lock that guards ``device``'s handle bookkeeping (default: none)."""
        return contextlib.nullcontext()

    # descriptors
    def enumerate_devices(self) -> Iterator[DeviceId[DeviceT]]:
        for device in self.devices:
            if device.present:
                yield DeviceId(device, device.generation)

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        device, lay = dev.device, self.layout
        port = self.port_number(device)
        return Descriptor(bLength=18, bDescriptorType=usb.util.DESC_TYPE_DEVICE,
                          bcdUSB=lay.bcdUSB, bDeviceClass=0, bDeviceSubClass=0,
                          bDeviceProtocol=0, bMaxPacketSize0=lay.bMaxPacketSize0,
                          idVendor=lay.idVendor, idProduct=lay.idProduct,
                          bcdDevice=self.bcd_device(device), iManufacturer=1, iProduct=2,
                          iSerialNumber=lay.iSerialNumber, bNumConfigurations=1,
                          address=device.address, bus=lay.bus, port_number=port,
                          port_numbers=(port,), speed=lay.speed)

    def get_configuration_descriptor(self, dev, config):
        return Descriptor(bLength=9, bDescriptorType=usb.util.DESC_TYPE_CONFIG,
                          wTotalLength=self.layout.wTotalLength, bNumInterfaces=1,
                          bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80,
                          bMaxPower=self.layout.bMaxPower, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        return Descriptor(bLength=9, bDescriptorType=usb.util.DESC_TYPE_INTERFACE,
                          bInterfaceNumber=self.layout.bInterfaceNumber, bAlternateSetting=0,
                          bNumEndpoints=2, bInterfaceClass=self.layout.bInterfaceClass,
                          bInterfaceSubClass=0, bInterfaceProtocol=0, iInterface=0,
                          extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        lay = self.layout
        return Descriptor(bLength=7, bDescriptorType=usb.util.DESC_TYPE_ENDPOINT,
                          bEndpointAddress=lay.endpoints[ep], bmAttributes=lay.transfer_type,
                          wMaxPacketSize=lay.wMaxPacketSize, bInterval=lay.bInterval,
                          bRefresh=0, bSynchAddress=0, extra_descriptors=[])

    # handles
    def open_device(self, dev: DeviceId[DeviceT]) -> Handle[DeviceT]:
        device = dev.device
        if not device.present or device.generation != dev.generation:
            raise no_device()
        self.check_open(device)
        with self.device_lock(device):
            device.open_handles += 1
        return Handle(device, dev.generation)

    def close_device(self, dev_handle: Handle[DeviceT]) -> None:
        device = dev_handle.device
        with self.device_lock(device):
            if device.claimed_by is dev_handle:
                device.claimed_by = None
            if dev_handle.open:
                device.open_handles -= 1
            dev_handle.open = False

    def set_configuration(self, dev_handle, config_value):
        dev_handle.check()

    def get_configuration(self, dev_handle):
        dev_handle.check()
        return 1

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        dev_handle.check()

    def check_claim(self, device: DeviceT) -> None:
        """Raise when something other than a host handle holds ``device``'s interface
        (default: nothing does)."""

    def claim_interface(self, dev_handle, intf):
        device = dev_handle.check()
        with self.device_lock(device):
            self.check_claim(device)
            if device.claimed_by is not None and device.claimed_by is not dev_handle:
                raise busy()
            device.claimed_by = dev_handle

    def release_interface(self, dev_handle, intf):
        device = dev_handle.device
        with self.device_lock(device):
            if device.claimed_by is dev_handle:
                device.claimed_by = None

    def clear_halt(self, dev_handle, ep):
        dev_handle.check()
