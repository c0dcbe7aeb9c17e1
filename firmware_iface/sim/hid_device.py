"""The Mini-Circuits USB switch, simulated behind a pyusb backend (HID interrupt reports).

:class:`SimHidBackend` is a ``usb.backend.IBackend`` like the transceiver's
:class:`.usb_device.SimUsbBackend`, on the same bus mechanics (:mod:`.usb_bus`):
``usb.core.find(backend=testbed.hid_backend(), idVendor=0x20CE, idProduct=0x0022)`` finds
one :class:`SimHidSwitch` per simulated node, and every pyusb call of the host's
:class:`~sectormap.firmware_iface.switch_links.HidLink` lands here as it would land in
libusb: descriptors (one HID interface, class 3, with an interrupt IN endpoint 0x81 and an
interrupt OUT endpoint 0x01 of 64 bytes), the kernel's HID driver bound to the interface
until the host detaches it, claim, and interrupt transfers of 64-byte reports
(docs/protocol.md section 2.1):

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

import usb.util
from usb.core import USBError

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.sim.switch_device import SwitchModel
from sectormap.firmware_iface.sim.usb_bus import (
    DescriptorLayout,
    SimBusBackend,
    busy,
    fill,
    no_device,
    pipe_error,
    string_descriptor,
    timeout_error,
)

MANUFACTURER = "Mini-Circuits"
PRODUCT = "Mini-Circuits RF switch"
KERNEL_DRIVER = "usbhid"
STRINGS = {1: MANUFACTURER, 2: PRODUCT}  # string descriptor indices (no serial string)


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
        """On the bus now (:class:`.usb_bus.BusDevice`): while the switch is plugged in."""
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
                    raise no_device()
                if deadline is not None and now >= deadline:
                    raise timeout_error()
                waits = [t - now for t in (deadline,) if t is not None]
                if self._reports:
                    waits.append(self._reports[0][0] - now)
                self._lock.wait(min(max(0.0, min(waits)), 0.05) if waits else 0.05)


class SimHidBackend(SimBusBackend[SimHidSwitch]):
    """A pyusb backend whose bus holds simulated Mini-Circuits USB switches."""

    # full speed, one HID interface with interrupt IN and OUT endpoints, no serial string
    layout = DescriptorLayout(
        bcdUSB=0x0200, bMaxPacketSize0=8, idVendor=p.MCL_VENDOR_ID,
        idProduct=p.MCL_SWITCH_PRODUCT_ID, iSerialNumber=0, bus=2, speed=usb.util.SPEED_FULL,
        wTotalLength=41, bMaxPower=50, bInterfaceNumber=p.HID_INTERFACE, bInterfaceClass=0x03,
        endpoints=(p.HID_EP_IN, p.HID_EP_OUT), transfer_type=usb.util.ENDPOINT_TYPE_INTR,
        wMaxPacketSize=p.HID_REPORT_BYTES, bInterval=1)

    def find(self, model: SwitchModel) -> SimHidSwitch | None:
        return next((d for d in self.devices if d.model is model), None)

    def bcd_device(self, device: SimHidSwitch) -> int:
        return 0x0100

    # claim and the kernel's HID driver
    def check_claim(self, device: SimHidSwitch) -> None:
        if device.kernel_driver_bound:
            raise busy("Resource busy (the kernel driver holds the interface)")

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
            raise busy()
        device.kernel_driver_bound = True

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        dev_handle.check()
        if bmRequestType & 0x80 and bRequest == 0x06 and wValue >> 8 == usb.util.DESC_TYPE_STRING:
            return fill(data, string_descriptor(wValue & 0xFF, STRINGS))
        raise pipe_error()

    # interrupt transfers
    def intr_write(self, dev_handle, ep, intf, data, timeout):
        device = dev_handle.check()
        if ep != p.HID_EP_OUT or device.claimed_by is not dev_handle:
            raise pipe_error()
        device.write_report(bytes(data))
        dev_handle.check()  # the command may have unplugged it
        return len(data)

    def intr_read(self, dev_handle, ep, intf, buff, timeout):
        device = dev_handle.check()
        if ep != p.HID_EP_IN or device.claimed_by is not dev_handle:
            raise pipe_error()
        report = device.read_report(None if not timeout else timeout / 1000.0)
        dev_handle.check()
        return fill(buff, report)
