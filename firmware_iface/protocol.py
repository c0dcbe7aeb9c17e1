"""Wire formats of the transceiver and the switch, as data (docs/protocol.md).

One table of vendor requests with their struct formats, one table of device errno to
exception class, the capture-frame header, the CRC, the API version rules and the switch's
ASCII command set. The host driver and the simulated firmware both use this module, so
they cannot disagree about a byte.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass

from sectormap.firmware_iface.errors import (
    CommandFailedError,
    DeviceError,
    ProtocolError,
    VersionMismatchError,
)

# --- identity and versions ---------------------------------------------------------------
USB_VENDOR_ID = 0x1209  # pid.codes open-hardware vendor id
USB_PRODUCT_ID = 0x5EC7  # sectormap transceiver
MANUFACTURER = "sectormap"
PRODUCT = "sectormap transceiver"
API_VERSION = 0x0100  # bcdDevice of firmware implementing this module: API 1.0
SUPPORTED_API_MAJOR = 1
MIN_API_MINOR = 0
SERIAL_MAX_CHARS = 16

INTERFACE_NUMBER = 0
EP_CAPTURE_IN = 0x81
EP_RESERVED_OUT = 0x01
BULK_MAX_PACKET = 1024  # SuperSpeed bulk max packet size
LANGID_EN_US = 0x0409

# bmRequestType of vendor requests to the device
REQTYPE_VENDOR_OUT = 0x40
REQTYPE_VENDOR_IN = 0xC0

SEQ_CHUNK_BYTES = 4096  # one SEQ_WRITE data stage: 1024 ci16 samples
CAPABILITY_ACCUMULATE = 1 << 0
CAPABILITY_FULL_DUPLEX = 1 << 1
CAPABILITY_SAMPLE_COUNTER = 1 << 2

FORMAT_CODES = {"ci16": 1, "ci32": 2}
FORMAT_NAMES = {code: name for name, code in FORMAT_CODES.items()}
BYTES_PER_SAMPLE = {"ci16": 4, "ci32": 8}
SAMPLE_DTYPES = {"ci16": "<i2", "ci32": "<i4"}


def api_version_str(bcd: int) -> str:
    """``0x0100`` -> ``"1.0"``."""
    return f"{(bcd >> 8) & 0xFF}.{bcd & 0xFF}"


def check_api_version(bcd: int, device: str) -> None:
    """Refuse a firmware whose API (``bcdDevice``) this host cannot drive.

    Raises :class:`VersionMismatchError` naming both versions.
    """
    major, minor = (bcd >> 8) & 0xFF, bcd & 0xFF
    if major != SUPPORTED_API_MAJOR or minor < MIN_API_MINOR:
        raise VersionMismatchError(
            f"{device}: firmware API {api_version_str(bcd)} (bcdDevice 0x{bcd:04x}) is not "
            f"supported by this host (API {api_version_str(API_VERSION)}); update sectormap "
            f"or flash firmware with API {SUPPORTED_API_MAJOR}.x", device=device)


# libusb error codes as pyusb's libusb1 backend reports them (USBError.backend_error_code)
LIBUSB_ERROR_ACCESS = -3
LIBUSB_ERROR_NO_DEVICE = -4
LIBUSB_ERROR_BUSY = -6
LIBUSB_ERROR_TIMEOUT = -7
LIBUSB_ERROR_OVERFLOW = -8
LIBUSB_ERROR_PIPE = -9


# --- vendor requests ----------------------------------------------------------------------
class Direction(enum.Enum):
    OUT = "out"  # host to device
    IN = "in"  # device to host


@dataclass(frozen=True)
class Request:
    """One vendor control request: code, direction and the struct of its data stage.

    ``fmt`` is ``None`` for requests without a data stage and ``"raw"`` for requests
    whose data stage is an opaque byte string (sequence chunks).
    """

    name: str
    code: int
    direction: Direction
    fmt: str | None
    fields: tuple[str, ...] = ()

    @property
    def size(self) -> int:
        """Bytes in the data stage (0 without one; the maximum for ``raw``)."""
        if self.fmt is None:
            return 0
        if self.fmt == "raw":
            return SEQ_CHUNK_BYTES
        return struct.calcsize(self.fmt)

    @property
    def request_type(self) -> int:
        return REQTYPE_VENDOR_IN if self.direction is Direction.IN else REQTYPE_VENDOR_OUT

    def pack(self, *values: object) -> bytes:
        if self.fmt is None:
            return b""
        return struct.pack(self.fmt, *values)

    def unpack(self, data: bytes) -> dict[str, object]:
        """Decode a data stage into a dict of its fields; ProtocolError when malformed."""
        if self.fmt in (None, "raw"):
            raise ProtocolError(f"{self.name} has no structured data stage")
        if len(data) != self.size:
            raise ProtocolError(f"{self.name}: data stage is {len(data)} bytes, expected "
                                f"{self.size}")
        return dict(zip(self.fields, struct.unpack(self.fmt, data), strict=True))


_REQUESTS = (
    Request("GET_INFO", 0x01, Direction.IN, "<HBBBxIIIIHH16s",
            ("api_version", "fw_major", "fw_minor", "fw_patch", "capabilities",
             "full_scale", "max_sequence_length", "frame_max_samples", "max_periods",
             "max_packet", "serial")),
    Request("GET_STATUS", 0x02, Direction.IN, "<QIIIIIIi",
            ("sample_counter", "captures", "frames_sent", "frames_dropped", "overflows",
             "stalls", "state", "last_errno")),
    Request("GET_LAST_ERROR", 0x03, Direction.IN, "<iB3x", ("errno", "request")),
    Request("RESET", 0x04, Direction.OUT, None),
    Request("SET_CARRIER", 0x10, Direction.OUT, "<d", ("carrier_hz",)),
    Request("SET_SAMPLE_RATE", 0x11, Direction.OUT, "<d", ("sample_rate_hz",)),
    Request("SET_BANDWIDTH", 0x12, Direction.OUT, "<d", ("bandwidth_hz",)),
    Request("SET_TX_POWER", 0x13, Direction.OUT, "<d", ("tx_power_dbm",)),
    Request("SET_RX_GAIN", 0x14, Direction.OUT, "<d", ("rx_gain_db",)),
    Request("GET_SETTINGS", 0x15, Direction.IN, "<ddddd",
            ("carrier_hz", "sample_rate_hz", "bandwidth_hz", "tx_power_dbm", "rx_gain_db")),
    # optional (EOPNOTSUPP on firmware without it); the host asks after an ERANGE
    Request("GET_LIMITS", 0x16, Direction.IN, "<dddddddddd",
            ("carrier_min_hz", "carrier_max_hz", "sample_rate_min_hz", "sample_rate_max_hz",
             "bandwidth_min_hz", "bandwidth_max_hz", "tx_power_min_dbm", "tx_power_max_dbm",
             "rx_gain_min_db", "rx_gain_max_db")),
    Request("SEQ_WRITE", 0x20, Direction.OUT, "raw"),
    Request("SEQ_COMMIT", 0x21, Direction.OUT, "<II", ("length", "crc32")),
    Request("CAPTURE_ARM", 0x30, Direction.OUT, "<IBBHH2x",
            ("capture_id", "sector", "format", "periods", "discard_periods")),
    Request("CAPTURE_TRIGGER", 0x31, Direction.OUT, None),
    Request("CAPTURE_ABORT", 0x32, Direction.OUT, None),
)
REQUESTS: dict[str, Request] = {r.name: r for r in _REQUESTS}
REQUESTS_BY_CODE: dict[int, Request] = {r.code: r for r in _REQUESTS}

# the setting requests in the order GET_SETTINGS returns them
SETTING_REQUESTS = {
    "carrier_hz": "SET_CARRIER",
    "sample_rate_hz": "SET_SAMPLE_RATE",
    "bandwidth_hz": "SET_BANDWIDTH",
    "tx_power_dbm": "SET_TX_POWER",
    "rx_gain_db": "SET_RX_GAIN",
}

# setting field -> (GET_LIMITS min field, max field, unit) for messages naming the limit
SETTING_LIMITS = {
    "carrier_hz": ("carrier_min_hz", "carrier_max_hz", "Hz"),
    "sample_rate_hz": ("sample_rate_min_hz", "sample_rate_max_hz", "Hz"),
    "bandwidth_hz": ("bandwidth_min_hz", "bandwidth_max_hz", "Hz"),
    "tx_power_dbm": ("tx_power_min_dbm", "tx_power_max_dbm", "dBm"),
    "rx_gain_db": ("rx_gain_min_db", "rx_gain_max_db", "dB"),
}

# --- device errno table --------------------------------------------------------------------
@dataclass(frozen=True)
class DeviceErrno:
    errno: int
    name: str
    description: str
    exception: type[DeviceError]
    transient: bool  # the same request may succeed when retried


_ERRNOS = (
    DeviceErrno(1, "EPERM", "operation not permitted in this state", CommandFailedError, False),
    DeviceErrno(5, "EIO", "hardware fault", CommandFailedError, True),
    DeviceErrno(11, "EAGAIN", "try again", CommandFailedError, True),
    DeviceErrno(16, "EBUSY", "capture running", CommandFailedError, True),
    DeviceErrno(22, "EINVAL", "bad argument", CommandFailedError, False),
    DeviceErrno(34, "ERANGE", "value out of range", CommandFailedError, False),
    DeviceErrno(61, "ENODATA", "no sequence uploaded or capture not armed",
                CommandFailedError, False),
    DeviceErrno(74, "EBADMSG", "malformed request or bad sequence CRC", ProtocolError, False),
    DeviceErrno(75, "EOVERFLOW", "FIFO overflow", CommandFailedError, True),
    DeviceErrno(95, "EOPNOTSUPP", "request not supported by this firmware",
                CommandFailedError, False),
)
DEVICE_ERRNOS: dict[int, DeviceErrno] = {e.errno: e for e in _ERRNOS}
ERRNO_BY_NAME: dict[str, int] = {e.name: e.errno for e in _ERRNOS}


def command_error(errno: int, request: str, device: str) -> DeviceError:
    """The exception for a request the device refused with ``errno`` (not raised here)."""
    entry = DEVICE_ERRNOS.get(errno)
    if entry is None:
        return CommandFailedError(f"{device}: {request} failed: device errno {errno} (unknown "
                                  f"to this host)", errno=errno, device=device)
    message = (f"{device}: {request} failed: device errno {errno} {entry.name} "
               f"({entry.description})")
    if issubclass(entry.exception, CommandFailedError):
        return entry.exception(message, errno=errno, device=device)
    err = entry.exception(message, device=device)
    err.errno = errno  # type: ignore[attr-defined]
    return err


def is_transient(errno: int) -> bool:
    """True when the device errno means the request may succeed if retried."""
    entry = DEVICE_ERRNOS.get(errno)
    return bool(entry and entry.transient)


# --- capture frames ------------------------------------------------------------------------
FRAME_MAGIC = b"SMCF"
FRAME_VERSION = 1
FRAME_HEADER = struct.Struct("<4sBBHIIQIIIBBH")
FRAME_HEADER_BYTES = FRAME_HEADER.size  # 40
FRAME_CRC = struct.Struct("<I")
FRAME_CRC_BYTES = FRAME_CRC.size
DEFAULT_FRAME_MAX_SAMPLES = 16384  # payload <= 128 kB (ci32) / 64 kB (ci16) a frame


class FrameFlags(enum.IntFlag):
    NONE = 0
    OVERFLOW = 1 << 0
    CLIPPED = 1 << 1
    ACCUMULATED = 1 << 2
    LAST = 1 << 3


@dataclass(frozen=True)
class FrameHeader:
    """Decoded header of one capture frame (docs/protocol.md section 1.5)."""

    flags: FrameFlags
    seq: int
    capture_id: int
    sample_offset: int
    sample_index: int
    sample_count: int
    capture_samples: int
    format: str
    sector: int
    periods: int

    def pack(self) -> bytes:
        return FRAME_HEADER.pack(FRAME_MAGIC, FRAME_VERSION, FRAME_HEADER_BYTES, int(self.flags),
                                 self.seq & 0xFFFFFFFF, self.capture_id, self.sample_offset,
                                 self.sample_index, self.sample_count, self.capture_samples,
                                 FORMAT_CODES[self.format], self.sector, self.periods)


def frame_crc(data: bytes | memoryview) -> int:
    """CRC-32 (zlib, IEEE 802.3) of a frame's header and payload."""
    return zlib.crc32(data) & 0xFFFFFFFF


def build_frame(header: FrameHeader, payload: bytes | memoryview) -> bytes:
    """Header + payload + CRC-32, the bytes of one bulk transfer."""
    head = header.pack()
    crc = zlib.crc32(payload, zlib.crc32(head)) & 0xFFFFFFFF
    return b"".join((head, payload, FRAME_CRC.pack(crc)))


def parse_frame_header(data: bytes | memoryview) -> FrameHeader:
    """Decode a frame header; ProtocolError for a runt, bad magic, version or format."""
    if len(data) < FRAME_HEADER_BYTES:
        raise ProtocolError(f"frame of {len(data)} bytes is shorter than its "
                            f"{FRAME_HEADER_BYTES}-byte header")
    (magic, version, header_len, flags, seq, capture_id, sample_offset, sample_index,
     sample_count, capture_samples, fmt, sector, periods) = FRAME_HEADER.unpack_from(data)
    if magic != FRAME_MAGIC or version != FRAME_VERSION or header_len != FRAME_HEADER_BYTES:
        raise ProtocolError(f"bad frame header: magic {magic!r}, version {version}, "
                            f"header_len {header_len}")
    if fmt not in FORMAT_NAMES:
        raise ProtocolError(f"bad frame format code {fmt}")
    return FrameHeader(FrameFlags(flags), seq, capture_id, sample_offset, sample_index,
                       sample_count, capture_samples, FORMAT_NAMES[fmt], sector, periods)


def frame_bytes(sample_count: int, fmt: str) -> int:
    """Total bytes of a frame carrying ``sample_count`` samples of ``fmt``."""
    return FRAME_HEADER_BYTES + sample_count * BYTES_PER_SAMPLE[fmt] + FRAME_CRC_BYTES


def read_buffer_bytes(frame_max_samples: int) -> int:
    """Size of a bulk read buffer that holds any frame, rounded up to the packet size."""
    n = frame_bytes(frame_max_samples, "ci32")
    return -(-n // BULK_MAX_PACKET) * BULK_MAX_PACKET


# --- sector switch (Mini-Circuits-compatible ASCII) ----------------------------------------
SWITCH_BAUDRATE = 115200
SWITCH_EOL = b"\r\n"
SWITCH_ALL_OFF = 0
SWITCH_SET = ":SP8T:STATE:{port}"
SWITCH_QUERY = ":SP8T:STATE?"
SWITCH_MODEL_QUERY = "MN?"
SWITCH_SERIAL_QUERY = "SN?"
SWITCH_ACK = "1"
SWITCH_NAK = "0"
SWITCH_MAX_REPLY_BYTES = 64
# The switch's transports (docs/protocol.md section 2.1): Mini-Circuits USB models are HID
# devices carrying the ASCII commands in 64-byte interrupt reports; the Ethernet (RC) models
# answer HTTP GET and Telnet.
MCL_VENDOR_ID = 0x20CE  # Mini-Circuits
MCL_SWITCH_PRODUCT_ID = 0x0022  # their USB RF switches
HID_REPORT_BYTES = 64
HID_INTERFACE = 0
HID_EP_OUT = 0x01  # interrupt OUT
HID_EP_IN = 0x81  # interrupt IN
HID_CODE_SCPI = 42  # byte 0 of a report carrying an ASCII command / its reply ('*')
HID_CODE_MODEL = 40  # "get device model name" (binary interrupt code)
HID_CODE_SERIAL = 41  # "get device serial number" (binary interrupt code)
TELNET_PORT = 23
TELNET_EOL = b"\r\n"  # after each command
TELNET_REPLY_START = b"\r\n"  # a Telnet reply is framed CR LF <reply> LF CR
TELNET_REPLY_END = b"\n\r"
HTTP_PORT = 80


def sector_to_port(sector: int) -> int:
    """Sector k (0..7) is wired to switch port k + 1."""
    return sector + 1


def port_to_sector(port: int) -> int | None:
    """Switch port (1..8, one per sector: ``constants.N_SECTORS``) to sector; ``None`` for
    0 (all off)."""
    return None if port == SWITCH_ALL_OFF else port - 1
