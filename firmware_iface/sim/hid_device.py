"""The Mini-Circuits USB switch, simulated behind a pyusb backend (HID interrupt reports).

:class:`SimHidBackend` is a ``usb.backend.IBackend`` like the transceiver's
:class:`.usb_device.SimUsbBackend`: ``usb.core.find(backend=testbed.hid_backend(),
idVendor=0x20CE, idProduct=0x0022)`` finds one :class:`SimHidSwitch` per simulated node,
and every pyusb call of the host's :class:`~sectormap.firmware_iface.switch_links.HidLink`
lands here as it would land in libusb: descriptors (one HID interface, class 3, with an
interrupt IN endpoint 0x81 and an interrupt OUT endpoint 0x01 of 64 bytes), the kernel's
HID driver bound to the interface until the host detaches it, claim, and interrupt
transfers of 64-byte reports (docs/protocol.md section 2.1):

* OUT report ``42`` (``*``) + ASCII command, NUL-padded → the :class:`.switch_device.
  SwitchModel` executes it; its reply comes back as an IN report ``42`` + ASCII reply
  (``MN?``/``SN?`` without their ``MN=``/``SN=``, as the USB models answer);
* OUT report ``40`` / ``41`` (the binary model-name / serial-number requests) → IN report
  ``40`` / ``41`` + the model name / serial number.

Replies queue in order on the IN endpoint; the model's switch faults apply (no reply, a
garbage report, a wrong port, a late report, and ``switch_unplug``: the device leaves the
bus and comes back at a new address).
"""

from __future__ import annotations

import errno as errno_mod
import threading
import time
from collections import deque
from dataclasses import dataclass

import usb.backend
import usb.util
from usb.core import USBError, USBTimeoutError

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.sim.switch_device import SwitchModel

MANUFACTURER = "Mini-Circuits"
PRODUCT = "Mini-Circuits RF switch"
KERNEL_DRIVER = "usbhid"


def _no_device() -> USBError:
    return USBError("No such device (it may have been disconnected)", p.LIBUSB_ERROR_NO_DEVICE,
                    errno_mod.ENODEV)


def _pipe_error() -> USBError:
    return USBError("Pipe error", p.LIBUSB_ERROR_PIPE, errno_mod.EPIPE)


def _report(code: int, text: bytes) -> bytes:
    text = text[:p.HID_REPORT_BYTES - 2]
    return bytes((code,)) + text + bytes(p.HID_REPORT_BYTES - 1 - len(text))


class SimHidSwitch:
    """One simulated USB switch: its reports, its kernel-driver binding and its plug."""

    def __init__(self, model: SwitchModel) -> None:
        self.model = model
        self._lock = threading.Condition()
        self._reports: deque[tuple[float, bytes]] = deque()  # (ready time, IN report)
        self._in_free_at = 0.0
        self.kernel_driver_bound = True  # usbhid owns a HID interface until detached
        self.claimed_by: object | None = None
        self.address = 1
        self._generation = model.generation
        self.reports_out: list[bytes] = []  # every OUT report, for byte-level tests
        self.open_handles = 0

    @property
    def serial(self) -> str:
        return self.model.serial

    @property
    def generation(self) -> int:
        """Changes at every unplug; a replugged switch is a new device at a new address."""
        gen = self.model.generation
        if gen != self._generation and self.model.plugged:
            with self._lock:
                self._generation = gen
                self.address += 1
                self._reports.clear()
                self.kernel_driver_bound = True
                self.claimed_by = None
        return gen

    @property
    def present(self) -> bool:
        return self.model.plugged

    def write_report(self, data: bytes) -> None:
        """An OUT report from the host."""
        report = bytes(data).ljust(p.HID_REPORT_BYTES, b"\0")[:p.HID_REPORT_BYTES]
        self.reports_out.append(report)
        code, text = report[0], report[1:].split(b"\0", 1)[0]
        if code == p.HID_CODE_SCPI:
            reply, delay_s = self.model.answer(text)
            if reply is not None:
                reply = reply.rstrip(b"\r\n")
                if text.strip().upper().lstrip(b":") in (p.SWITCH_MODEL_QUERY.encode(),
                                                         p.SWITCH_SERIAL_QUERY.encode()):
                    reply = reply.split(b"=", 1)[-1]  # the USB models answer without MN=/SN=
                reply = (reply if reply.isascii() else None, reply)
        elif code in (p.HID_CODE_MODEL, p.HID_CODE_SERIAL):
            query = p.SWITCH_MODEL_QUERY if code == p.HID_CODE_MODEL else p.SWITCH_SERIAL_QUERY
            reply, delay_s = self.model.answer(query.encode())
            if reply is not None:
                reply = reply.rstrip(b"\r\n")
                reply = (reply.split(b"=", 1)[-1], reply) if reply.isascii() else (None, reply)
        else:
            return  # an unknown code is ignored
        if reply is None:
            return
        text_reply, raw = reply
        out = _report(code, text_reply) if text_reply is not None else \
            raw.ljust(p.HID_REPORT_BYTES, b"\xff")[:p.HID_REPORT_BYTES]  # garbage: no code
        with self._lock:
            ready = max(time.monotonic() + delay_s, self._in_free_at)
            self._in_free_at = ready
            self._reports.append((ready, out))
            self._lock.notify_all()

    def read_report(self, timeout_s: float | None) -> bytes:
        """The next IN report, waiting up to ``timeout_s``; libusb's timeout otherwise."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._lock:
            while True:
                now = time.monotonic()
                if self._reports and self._reports[0][0] <= now:
                    return self._reports.popleft()[1]
                if not self.model.plugged:
                    raise _no_device()
                if deadline is not None and now >= deadline:
                    raise USBTimeoutError("Operation timed out", p.LIBUSB_ERROR_TIMEOUT,
                                          errno_mod.ETIMEDOUT)
                waits = [t - now for t in (deadline,) if t is not None]
                if self._reports:
                    waits.append(self._reports[0][0] - now)
                self._lock.wait(min(max(0.0, min(waits)), 0.05) if waits else 0.05)


class _Desc:
    def __init__(self, **fields: object) -> None:
        self.__dict__.update(fields)


@dataclass(frozen=True)
class _DevId:
    device: SimHidSwitch
    generation: int


class _Handle:
    def __init__(self, device: SimHidSwitch, generation: int) -> None:
        self.device = device
        self.generation = generation
        self.open = True

    def check(self) -> SimHidSwitch:
        dev = self.device
        if not self.open or not dev.present or dev.generation != self.generation:
            raise _no_device()
        return dev


class SimHidBackend(usb.backend.IBackend):
    """A pyusb backend whose bus holds simulated Mini-Circuits USB switches."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()
        self._devices: list[SimHidSwitch] = []

    def attach(self, device: SimHidSwitch) -> None:
        with self._lock:
            if device not in self._devices:
                self._devices.append(device)

    def detach(self, device: SimHidSwitch) -> None:
        with self._lock:
            if device in self._devices:
                self._devices.remove(device)

    @property
    def devices(self) -> list[SimHidSwitch]:
        with self._lock:
            return list(self._devices)

    def find(self, model: SwitchModel) -> SimHidSwitch | None:
        return next((d for d in self.devices if d.model is model), None)

    # descriptors
    def enumerate_devices(self):
        for dev in self.devices:
            if dev.present:
                yield _DevId(dev, dev.generation)

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        device = dev.device
        index = self.devices.index(device) if device in self.devices else 0
        return _Desc(bLength=18, bDescriptorType=usb.util.DESC_TYPE_DEVICE, bcdUSB=0x0200,
                     bDeviceClass=0, bDeviceSubClass=0, bDeviceProtocol=0, bMaxPacketSize0=8,
                     idVendor=p.MCL_VENDOR_ID, idProduct=p.MCL_SWITCH_PRODUCT_ID,
                     bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=0,
                     bNumConfigurations=1, address=device.address, bus=2,
                     port_number=index + 1, port_numbers=(index + 1,),
                     speed=usb.util.SPEED_FULL)

    def get_configuration_descriptor(self, dev, config):
        return _Desc(bLength=9, bDescriptorType=usb.util.DESC_TYPE_CONFIG, wTotalLength=41,
                     bNumInterfaces=1, bConfigurationValue=1, iConfiguration=0,
                     bmAttributes=0x80, bMaxPower=50, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        return _Desc(bLength=9, bDescriptorType=usb.util.DESC_TYPE_INTERFACE,
                     bInterfaceNumber=p.HID_INTERFACE, bAlternateSetting=0, bNumEndpoints=2,
                     bInterfaceClass=0x03, bInterfaceSubClass=0, bInterfaceProtocol=0,
                     iInterface=0, extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        address = (p.HID_EP_IN, p.HID_EP_OUT)[ep]
        return _Desc(bLength=7, bDescriptorType=usb.util.DESC_TYPE_ENDPOINT,
                     bEndpointAddress=address, bmAttributes=usb.util.ENDPOINT_TYPE_INTR,
                     wMaxPacketSize=p.HID_REPORT_BYTES, bInterval=1, bRefresh=0,
                     bSynchAddress=0, extra_descriptors=[])

    # handles
    def open_device(self, dev):
        device = dev.device
        if not device.present or device.generation != dev.generation:
            raise _no_device()
        device.open_handles += 1
        return _Handle(device, dev.generation)

    def close_device(self, dev_handle):
        device = dev_handle.device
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

    def claim_interface(self, dev_handle, intf):
        device = dev_handle.check()
        if device.kernel_driver_bound:
            raise USBError("Resource busy (the kernel driver holds the interface)",
                           p.LIBUSB_ERROR_BUSY, errno_mod.EBUSY)
        if device.claimed_by is not None and device.claimed_by is not dev_handle:
            raise USBError("Resource busy", p.LIBUSB_ERROR_BUSY, errno_mod.EBUSY)
        device.claimed_by = dev_handle

    def release_interface(self, dev_handle, intf):
        device = dev_handle.device
        if device.claimed_by is dev_handle:
            device.claimed_by = None

    def is_kernel_driver_active(self, dev_handle, intf):
        return dev_handle.check().kernel_driver_bound

    def detach_kernel_driver(self, dev_handle, intf):
        device = dev_handle.check()
        if not device.kernel_driver_bound:
            raise USBError("Entity not found", -5, errno_mod.ENOENT)
        device.kernel_driver_bound = False

    def attach_kernel_driver(self, dev_handle, intf):
        device = dev_handle.check()
        if device.claimed_by is not None:
            raise USBError("Resource busy", p.LIBUSB_ERROR_BUSY, errno_mod.EBUSY)
        device.kernel_driver_bound = True

    def clear_halt(self, dev_handle, ep):
        dev_handle.check()

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        dev_handle.check()
        if bmRequestType & 0x80 and bRequest == 0x06 and wValue >> 8 == usb.util.DESC_TYPE_STRING:
            index = wValue & 0xFF
            if index == 0:
                reply = bytes((4, 3)) + p.LANGID_EN_US.to_bytes(2, "little")
            elif index in (1, 2):
                text = (MANUFACTURER, PRODUCT)[index - 1].encode("utf-16-le")
                reply = bytes((2 + len(text), 3)) + text
            else:
                raise _pipe_error()
            n = min(len(data) * data.itemsize, len(reply))
            memoryview(data).cast("B")[:n] = reply[:n]
            return n
        raise _pipe_error()

    # interrupt transfers
    def intr_write(self, dev_handle, ep, intf, data, timeout):
        device = dev_handle.check()
        if ep != p.HID_EP_OUT or device.claimed_by is not dev_handle:
            raise _pipe_error()
        device.write_report(bytes(data))
        dev_handle.check()  # the command may have unplugged it
        return len(data)

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        device = dev_handle.check()
        if ep != p.HID_EP_IN or device.claimed_by is not dev_handle:
            raise _pipe_error()
        report = device.read_report(None if not timeout else timeout / 1000.0)
        dev_handle.check()
        n = min(len(buff) * buff.itemsize, len(report))
        memoryview(buff).cast("B")[:n] = report[:n]
        return n
