"""Device addressing and discovery: args strings, the USB backend to search, ``probe()``.

Args strings follow the SDR habit (SoapySDR's ``driver=…,serial=…``):

* ``usb:`` / ``usb:serial=ABC123`` / ``usb:bus=1,address=7`` — a transceiver on the real
  USB bus, found through libusb from ``libusb-package`` (no system library needed);
* ``sim:scenario=paper-room,pair=0,node=1,serial=SIM0001`` — a simulated transceiver on
  the in-process simulated bus (:mod:`.sim.testbed`), driven through the same pyusb calls.

Both kinds end in the same ``usb.core.find(backend=…)`` and the same driver code.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field

import usb.core
import usb.util

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import ConfigError
from sectormap.firmware_iface.errors import (
    UDEV_HINT,
    DeviceError,
    DeviceNotFoundError,
    DevicePermissionError,
)

log = logging.getLogger(__name__)

USB_ARG_KEYS = ("serial", "bus", "address")
PROBE_TIMEOUT_S = 0.5  # GET_INFO during probe


@dataclass(frozen=True)
class DeviceArgs:
    """A parsed args string: ``kind`` (``usb`` or ``sim``) and its ``key=value`` pairs."""

    kind: str
    params: dict[str, str] = field(default_factory=dict)

    def __str__(self) -> str:
        return f"{self.kind}:" + ",".join(f"{k}={v}" for k, v in self.params.items())


def _usb_backend(params: dict[str, str]) -> tuple[object, dict[str, str]]:
    return libusb_backend(), dict(params)


def _sim_backend(params: dict[str, str]) -> tuple[object, dict[str, str]]:
    from sectormap.firmware_iface.sim import testbed
    sim_node = testbed.node_from_args(params)
    return testbed.usb_backend(), {"serial": sim_node.serial}


# kind -> (resolver returning (pyusb backend, match criteria), allowed keys or None = any)
# (python-can's interface registry habit: implementations chosen by name)
BACKENDS: dict[str, tuple] = {
    "usb": (_usb_backend, USB_ARG_KEYS),
    "sim": (_sim_backend, None),  # the sim validates its own keys
}


def parse_args(args: str) -> DeviceArgs:
    """Split ``kind:key=value,…``; :class:`ConfigError` naming the bad part otherwise."""
    if not isinstance(args, str) or not args.strip():
        raise ConfigError(f"device args must be a non-empty string like 'usb:serial=ABC123' "
                          f"or 'sim:node=1', got {args!r}", key="args", value=args)
    kind, _, rest = args.strip().partition(":")
    kind = kind.lower()
    if kind not in BACKENDS:
        raise ConfigError(f"device args {args!r}: kind must be one of {sorted(BACKENDS)}, "
                          f"got {kind!r}", key="args", value=args)
    params: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ConfigError(f"device args {args!r}: {item!r} is not key=value",
                              key="args", value=args)
        params[key.strip().lower()] = value.strip()
    keys = BACKENDS[kind][1]
    if keys is not None:
        unknown = set(params) - set(keys)
        if unknown:
            raise ConfigError(f"device args {args!r}: unknown key(s) {sorted(unknown)}; known: "
                              f"{list(keys)}", key="args", value=args)
    return DeviceArgs(kind, params)


def libusb_backend():
    """The libusb-1.0 pyusb backend shipped by ``libusb-package``."""
    import libusb_package
    backend = libusb_package.get_libusb1_backend()
    if backend is None:
        raise DeviceError("libusb-1.0 could not be loaded from libusb-package; reinstall "
                          "libusb-package for this platform")
    return backend


def backend_for(dargs: DeviceArgs) -> tuple[object, dict[str, str]]:
    """The pyusb backend to search and the match criteria (serial/bus/address)."""
    return BACKENDS[dargs.kind][0](dargs.params)


def find_devices(backend, match: dict[str, str] | None = None,
                 unreadable: list[usb.core.Device] | None = None) -> list[usb.core.Device]:
    """Sectormap transceivers on ``backend`` matching serial/bus/address.

    A transceiver whose serial must be read to match it but cannot be (pyusb's "no langid":
    this user may not open it, usually for want of the udev rules) does not match; it is
    appended to ``unreadable`` when given."""
    match = match or {}

    def matches(dev: usb.core.Device) -> bool:
        if "bus" in match and str(dev.bus) != match["bus"]:
            return False
        if "address" in match and str(dev.address) != match["address"]:
            return False
        if "serial" in match:
            try:
                return dev.serial_number == match["serial"]
            except (usb.core.USBError, ValueError):
                if unreadable is not None:
                    unreadable.append(dev)
                return False
        return True

    try:
        found = usb.core.find(find_all=True, backend=backend, idVendor=p.USB_VENDOR_ID,
                              idProduct=p.USB_PRODUCT_ID, custom_match=matches)
        return list(found)
    except usb.core.USBError as exc:
        raise DeviceError(f"USB enumeration failed: {exc}") from exc


def find_one(args: str) -> tuple[usb.core.Device, object, DeviceArgs]:
    """The one device ``args`` names; :class:`DeviceNotFoundError` when there is none,
    :class:`DevicePermissionError` when the only candidates cannot be opened by this user."""
    dargs = parse_args(args)
    backend, match = backend_for(dargs)
    unreadable: list[usb.core.Device] = []
    devices = find_devices(backend, match, unreadable)
    if not devices and unreadable:
        where = ", ".join(f"bus {d.bus} address {d.address}" for d in unreadable)
        raise DevicePermissionError(
            f"permission denied: {len(unreadable)} sectormap transceiver(s) ({where}) cannot "
            f"be opened by this user, so none could be checked for {args!r}; {UDEV_HINT}",
            device=args)
    if not devices:
        raise DeviceNotFoundError(
            f"no sectormap transceiver matches {args!r} (VID:PID "
            f"{p.USB_VENDOR_ID:04x}:{p.USB_PRODUCT_ID:04x}); check the cable and `sectormap "
            f"probe`", device=args)
    return devices[0], backend, dargs


@dataclass(frozen=True)
class DeviceInfo:
    """What ``probe`` reports about one transceiver."""

    args: str
    serial: str | None
    api_version: str
    bcd_device: int
    compatible: bool
    firmware_version: str | None
    bus: int | None
    address: int | None
    capabilities: tuple[str, ...] = ()
    error: str | None = None

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__, capabilities=list(self.capabilities))


def _capability_names(mask: int) -> tuple[str, ...]:
    names = {p.CAPABILITY_ACCUMULATE: "accumulate", p.CAPABILITY_FULL_DUPLEX: "full_duplex",
             p.CAPABILITY_SAMPLE_COUNTER: "sample_counter"}
    return tuple(name for bit, name in names.items() if mask & bit)


def describe(dev: usb.core.Device, kind: str) -> DeviceInfo:
    """Read serial (string descriptor), API (bcdDevice) and firmware version (GET_INFO);
    the device handle opened for it is released again."""
    try:
        return _describe(dev, kind)
    finally:
        try:
            usb.util.dispose_resources(dev)
        except usb.core.USBError as exc:
            log.debug("releasing %s after probe failed: %s", dev, exc)


def _describe(dev: usb.core.Device, kind: str) -> DeviceInfo:
    error = None
    try:
        serial = dev.serial_number
    except ValueError as exc:  # pyusb's "no langid": the device could not be opened
        serial, error = None, f"permission denied ({exc}); {UDEV_HINT}"
    except usb.core.USBError as exc:
        serial, error = None, f"serial unreadable: {exc}"
    bcd = int(dev.bcdDevice)
    compatible = True
    try:
        p.check_api_version(bcd, serial or "device")
    except DeviceError as exc:
        compatible, error = False, str(exc)
    firmware = None
    caps: tuple[str, ...] = ()
    if compatible and serial is not None:
        req = p.REQUESTS["GET_INFO"]
        try:
            data = bytes(dev.ctrl_transfer(req.request_type, req.code, 0, 0, req.size,
                                           timeout=int(PROBE_TIMEOUT_S * 1000)))
            info = req.unpack(data)
            firmware = f"{info['fw_major']}.{info['fw_minor']}.{info['fw_patch']}"
            caps = _capability_names(int(info["capabilities"]))
        except (usb.core.USBError, DeviceError) as exc:
            error = f"GET_INFO failed: {exc}"
    args = f"usb:serial={serial}" if serial else f"usb:bus={dev.bus},address={dev.address}"
    if kind == "sim" and serial:
        from sectormap.firmware_iface.sim import testbed
        sim_node = testbed.get_node(serial) if serial else None
        args = sim_node.radio_args if sim_node else f"sim:serial={serial}"
    return DeviceInfo(args, serial, p.api_version_str(bcd), bcd, compatible, firmware, dev.bus,
                      dev.address, caps, error)


def probe(*, sim: bool = False) -> list[DeviceInfo]:
    """Transceivers attached: the real USB bus, or with ``sim`` the simulated bench.

    With ``sim`` the two nodes of the default simulated pair are created first if no
    simulated node exists yet.
    """
    if sim:
        from sectormap.firmware_iface.sim import testbed
        if not testbed.nodes():
            for node in (1, 2):
                testbed.create_node(node=node)
        backend, kind = testbed.usb_backend(), "sim"
    else:
        backend, kind = libusb_backend(), "usb"
    return [describe(dev, kind) for dev in find_devices(backend)]


@dataclass(frozen=True)
class SwitchInfo:
    """What ``probe`` reports about one sector switch: how to address it and where it is."""

    url: str
    kind: str  # "sim" (the simulated bench's), "mcl-usb" (a Mini-Circuits USB device)
    serial: str | None = None
    bus: int | None = None
    address: int | None = None
    product_id: int | None = None

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def probe_switches(*, sim: bool = False) -> list[SwitchInfo]:
    """Sector switches attached: with ``sim`` the simulated bench's (their ``sp8tsim://``
    URLs), else the Mini-Circuits USB devices on the real bus (VID 0x20CE), found by their
    descriptors alone (nothing is opened). Serial-line and Ethernet switches cannot be
    discovered: they are addressed by their port or host."""
    if sim:
        return [SwitchInfo(url, "sim", serial=serial) for serial, url in iter_sim_switch_urls()]
    try:
        found = list(usb.core.find(find_all=True, backend=libusb_backend(),
                                   idVendor=p.MCL_VENDOR_ID))
    except (usb.core.USBError, usb.core.NoBackendError, DeviceError) as exc:
        log.debug("USB enumeration for switches failed: %s", exc)
        return []
    return [SwitchInfo(f"mcl-usb:bus={d.bus},address={d.address}", "mcl-usb", bus=d.bus,
                       address=d.address, product_id=int(d.idProduct)) for d in found]


def iter_sim_switch_urls() -> Iterator[tuple[str, str]]:
    """(serial, switch URL) of each simulated node, for listings."""
    from sectormap.firmware_iface.sim import testbed
    for sim_node in testbed.nodes():
        yield sim_node.serial, sim_node.switch_url
