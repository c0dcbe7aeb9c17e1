"""Wire formats: request table, frame header and CRC, errno table, API version rule."""

from __future__ import annotations

import struct
import zlib

import pytest

from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.errors import CommandFailedError, ProtocolError, VersionMismatchError


def test_request_codes_are_unique_and_vendor_typed():
    codes = [r.code for r in p.REQUESTS.values()]
    assert len(codes) == len(set(codes))
    for req in p.REQUESTS.values():
        assert req.request_type in (0x40, 0xC0)
        assert (req.request_type == 0xC0) == (req.direction is p.Direction.IN)


@pytest.mark.parametrize("name, size", [("GET_INFO", 42), ("GET_STATUS", 36),
                                        ("GET_LAST_ERROR", 8), ("GET_SETTINGS", 40),
                                        ("SEQ_COMMIT", 8), ("CAPTURE_ARM", 12),
                                        ("SET_CARRIER", 8), ("RESET", 0)])
def test_request_data_stage_sizes_match_the_protocol_document(name, size):
    assert p.REQUESTS[name].size == size


def test_every_structured_request_round_trips_its_fields():
    arm = p.REQUESTS["CAPTURE_ARM"]
    fields = arm.unpack(arm.pack(7, 3, 2, 64, 1))
    assert fields == {"capture_id": 7, "sector": 3, "format": 2, "periods": 64,
                      "discard_periods": 1}


def test_unpack_of_wrong_length_is_a_protocol_error_naming_sizes():
    with pytest.raises(ProtocolError, match="7 bytes, expected 8"):
        p.REQUESTS["GET_LAST_ERROR"].unpack(b"\0" * 7)


def test_frame_header_is_40_bytes_and_round_trips():
    hdr = p.FrameHeader(p.FrameFlags.LAST | p.FrameFlags.CLIPPED, 12, 99, 123456789, 16384,
                        1024, 66560, "ci16", 5, 64)
    raw = hdr.pack()
    assert len(raw) == 40 and raw[:4] == b"SMCF"
    assert p.parse_frame_header(raw) == hdr


def test_frame_crc_is_zlib_crc32_over_header_and_payload_and_detects_a_flip():
    hdr = p.FrameHeader(p.FrameFlags.NONE, 0, 1, 0, 0, 2, 2, "ci16", 0, 1)
    payload = struct.pack("<4h", 1, -2, 3, -4)
    frame = p.build_frame(hdr, payload)
    assert len(frame) == p.frame_bytes(2, "ci16") == 40 + 8 + 4
    (crc,) = struct.unpack_from("<I", frame, len(frame) - 4)
    assert crc == zlib.crc32(hdr.pack() + payload)
    corrupt = bytearray(frame)
    corrupt[41] ^= 1
    assert p.frame_crc(bytes(corrupt[:-4])) != crc


@pytest.mark.parametrize("data", [b"SMCX" + b"\0" * 36, b"\0" * 10])
def test_parse_rejects_runt_and_bad_magic(data):
    with pytest.raises(ProtocolError):
        p.parse_frame_header(data)


def test_read_buffer_holds_the_largest_frame_in_whole_packets():
    size = p.read_buffer_bytes(16384)
    assert size % p.BULK_MAX_PACKET == 0
    assert size >= p.frame_bytes(16384, "ci32")


def test_api_major_mismatch_is_refused_naming_both_versions():
    with pytest.raises(VersionMismatchError) as err:
        p.check_api_version(0x0203, "SIM9")
    assert "2.3" in str(err.value) and "1.0" in str(err.value) and "SIM9" in str(err.value)


def test_newer_minor_api_is_accepted():
    p.check_api_version(0x0107, "SIM9")


def test_device_errno_maps_to_typed_error_with_name_and_errno():
    err = p.command_error(34, "SET_CARRIER", "SIM1")
    assert isinstance(err, CommandFailedError) and err.errno == 34
    assert "ERANGE" in str(err) and "SET_CARRIER" in str(err)
    bad = p.command_error(74, "SEQ_COMMIT", "SIM1")
    assert isinstance(bad, ProtocolError)
    unknown = p.command_error(200, "RESET", "SIM1")
    assert isinstance(unknown, CommandFailedError) and unknown.errno == 200


def test_only_busy_like_errnos_are_transient():
    assert p.is_transient(p.ERRNO_BY_NAME["EBUSY"])
    assert p.is_transient(p.ERRNO_BY_NAME["EOVERFLOW"])
    assert not p.is_transient(p.ERRNO_BY_NAME["EINVAL"])
    assert not p.is_transient(999)


def test_sector_k_is_switch_port_k_plus_1():
    assert [p.sector_to_port(s) for s in range(8)] == list(range(1, 9))
    assert p.port_to_sector(0) is None and p.port_to_sector(8) == 7
