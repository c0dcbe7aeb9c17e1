"""SigMF session recordings: round trip, sigmf's own reader, failures and bad files."""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import os
import re
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import sigmf

from sectormap.estimator.types import NodePose
from sectormap.firmware_iface.base import Capture, CaptureFlags, RadioConfig
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.format import DEFAULT_ANTENNA_MODEL
from sectormap.tools.record.reader import RecordingReader
from sectormap.tools.record.writer import SessionRecorder

N, M, D = 64, 4, 1  # small period layout: 320 samples a ci16 dwell
RADIO = RadioConfig(sequence_length=N, periods=M, discard_periods=D)
POSES = {1: NodePose(1, 0.0, 0.0, 0.0), 2: NodePose(2, 1.2, -0.4, 90.0)}
T0 = 1_765_000_000.0  # a fixed epoch time (s) for capture timestamps


def make_sweep(node: int, sweep: int, fmt: str = "ci16", seed: int = 0, *, n: int = N,
               m: int = M, d: int = D) -> list[Capture]:
    rng = np.random.default_rng([seed, node, sweep])
    caps = []
    for s in range(8):
        if fmt == "ci16":
            samples = rng.integers(-2000, 2000, ((d + m) * n, 2)).astype(np.int16)
        else:
            samples = rng.integers(-2**20, 2**20, (n, 2)).astype(np.int32)
        caps.append(Capture(
            node_id=node, sector=s, sweep_id=sweep, capture_id=sweep * 8 + s,
            sample_offset=123_456 + (sweep * 8 + s) * (d + m) * n,
            timestamp_s=T0 + sweep * 0.01 + s * 0.001 + node * 1e-4, sample_rate_hz=100e6,
            format=fmt, period_length=n, periods=m, discard_periods=d, full_scale=32767.0,
            samples=samples,
            flags=(CaptureFlags.CLIPPED if s == 5 else CaptureFlags.NONE)
            | (CaptureFlags.ACCUMULATED if fmt == "ci32" else CaptureFlags.NONE)))
    return caps


def record(path: Path, sweeps: int = 3, **kw) -> list[list[Capture]]:
    written = []
    with SessionRecorder(path, radio=RADIO, sequence={"kind": "zc", "length": N, "root": 1},
                         poses=POSES, calibration={"path": "cal.json"},
                         session_config={"session": {"method": "robust"}}, **kw) as rec:
        for i in range(sweeps):
            for node in (1, 2):
                caps = make_sweep(node, i)
                rec.write_sweep(caps)
                written.append(caps)
    return written


def assert_same_capture(a: Capture, b: Capture) -> None:
    for f in ("node_id", "sector", "sweep_id", "capture_id", "sample_offset", "timestamp_s",
              "sample_rate_hz", "format", "period_length", "periods", "discard_periods",
              "full_scale", "flags"):
        assert getattr(a, f) == getattr(b, f), f
    assert a.samples.dtype == b.samples.dtype
    np.testing.assert_array_equal(a.samples, b.samples)


def test_round_trip_returns_every_capture_bit_identical_in_recorded_order(tmp_path):
    written = record(tmp_path / "rec")
    reader = RecordingReader(tmp_path / "rec")
    sweeps = list(reader.sweeps())
    assert [(s.node_id, s.sweep_id) for s in sweeps] == [(c[0].node_id, c[0].sweep_id)
                                                          for c in written]
    for got, want in zip(sweeps, written, strict=True):
        for a, b in zip(got.captures, want, strict=True):
            assert_same_capture(a, b)
    assert reader.complete


def test_sigmf_reader_sees_one_segment_and_annotation_per_dwell(tmp_path):
    written = record(tmp_path / "rec")
    meta = sigmf.fromfile(str(tmp_path / "rec" / "node2-000.sigmf-meta"), autoscale=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. undeclared extensions
        meta.validate()  # the full SigMF schema, every capture and annotation
    node2 = [c for sweep in written for c in sweep if c.node_id == 2]
    assert meta.get_global_field("core:datatype") == "ci16_le"
    assert meta.get_global_field("core:sample_rate") == 100e6
    assert {"name": "antenna", "version": "1.0.0", "optional": True} in \
        meta.get_global_field("core:extensions")
    caps, annots = meta.get_captures(), meta.get_annotations()
    assert len(caps) == len(annots) == len(node2) == 24
    for i, c in enumerate(node2):
        assert caps[i]["core:global_index"] == c.sample_offset
        assert caps[i]["core:frequency"] == RADIO.carrier_hz
        t = dt.datetime.strptime(caps[i]["core:datetime"], "%Y-%m-%dT%H:%M:%S.%fZ")
        start_s = c.timestamp_s - (D + M) * N / 100e6  # first sample of the dwell
        assert abs(t.replace(tzinfo=dt.UTC).timestamp() - start_s) < 2e-6
        a = annots[i]
        # node-frame boresight under a sectormap name: the extension's azimuth is from North
        assert a["sectormap:sector_azimuth_deg"] == 45.0 * c.sector
        assert "antenna:azimuth_angle" not in a
        assert a["sectormap:azimuth_room_deg"] == (45.0 * c.sector + 90.0) % 360.0
        assert (a["sectormap:node_id"], a["sectormap:sweep_id"], a["sectormap:sector"]) == \
            (2, c.sweep_id, c.sector)
        assert a["sectormap:flags"] == int(c.flags)
        assert ("CLIPPED" in a["sectormap:flag_names"]) == (c.sector == 5)
        iq = meta.read_samples_in_capture(i)
        np.testing.assert_array_equal(iq, c.samples[:, 0] + 1j * c.samples[:, 1])
    g = meta.get_global_info()
    assert g["sectormap:poses"][1] == {"node_id": 2, "x_m": 1.2, "y_m": -0.4,
                                       "heading_deg": 90.0}
    assert g["sectormap:sequence"] == {"kind": "zc", "length": N, "root": 1}
    assert g["sectormap:calibration"] == {"path": "cal.json"}
    assert g["sectormap:radio"]["rx_gain_db"] == RADIO.rx_gain_db


def test_finalised_recording_carries_data_checksum_and_collection(tmp_path):
    record(tmp_path / "rec")
    data = (tmp_path / "rec" / "node1-000.sigmf-data").read_bytes()
    meta = json.loads((tmp_path / "rec" / "node1-000.sigmf-meta").read_text())
    assert meta["global"]["core:sha512"] == hashlib.sha512(data).hexdigest()
    sigmf.fromfile(str(tmp_path / "rec" / "node1-000.sigmf-meta"))  # verifies the hash
    coll = sigmf.fromfile(str(tmp_path / "rec" / "session.sigmf-collection"))
    assert sorted(coll.get_stream_names()) == ["node1-000", "node2-000"]


def test_accumulated_and_raw_sweeps_go_to_separate_segments_of_one_format(tmp_path):
    with SessionRecorder(tmp_path / "rec", radio=RADIO) as rec:
        raw, acc = make_sweep(1, 0, "ci16"), make_sweep(1, 1, "ci32")
        rec.write_sweep(raw)
        rec.write_sweep(acc)
    reader = RecordingReader(tmp_path / "rec")
    assert [(s.node_id, s.index, s.datatype) for s in reader.segments] == \
        [(1, 0, "ci16_le"), (1, 1, "ci32_le")]
    got = list(reader.sweeps())
    for a, b in zip(got[1].captures, acc, strict=True):
        assert_same_capture(a, b)
    meta = sigmf.fromfile(str(tmp_path / "rec" / "node1-001.sigmf-meta"), autoscale=False)
    assert meta.sample_count == 8 * N
    np.testing.assert_array_equal(meta.read_samples_in_capture(3).real, acc[3].samples[:, 0])


def test_long_sessions_rotate_segments_and_read_back_in_order(tmp_path):
    written = record(tmp_path / "rec", sweeps=5, sweeps_per_segment=2)
    reader = RecordingReader(tmp_path / "rec")
    assert [s.sweeps for s in reader.segments if s.node_id == 1] == [2, 2, 1]
    got = [(s.node_id, s.sweep_id) for s in reader.sweeps()]
    assert got == [(c[0].node_id, c[0].sweep_id) for c in written]


def test_existing_recording_is_never_overwritten(tmp_path):
    record(tmp_path / "rec", sweeps=1)
    before = {p.name: p.read_bytes() for p in (tmp_path / "rec").iterdir() if p.is_file()}
    with pytest.raises(RecordingError, match="already exists") as err:
        record(tmp_path / "rec", sweeps=1)
    assert str(tmp_path / "rec") in str(err.value)
    after = {p.name: p.read_bytes() for p in (tmp_path / "rec").iterdir() if p.is_file()}
    assert after == before


def test_unwritable_recording_path_names_the_path(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.raises(RecordingError, match="a_file"):
        SessionRecorder(blocker / "rec", radio=RADIO)


def test_invalid_sweeps_are_refused_and_leave_the_recording_readable(tmp_path):
    rec = SessionRecorder(tmp_path / "rec", radio=RADIO)
    rec.write_sweep(make_sweep(1, 0))
    mixed = make_sweep(1, 1)[:4] + make_sweep(2, 1)[4:]
    with pytest.raises(RecordingError, match="one node"):
        rec.write_sweep(mixed)
    bad = make_sweep(1, 1)
    bad[2] = Capture(**{**bad[2].__dict__, "samples": bad[2].samples[:-1]})
    with pytest.raises(RecordingError, match="needs 320 samples"):
        rec.write_sweep(bad)
    rec.write_sweep(make_sweep(1, 1))
    rec.close()
    assert [s.sweep_id for s in RecordingReader(tmp_path / "rec").sweeps()] == [0, 1]


DISK_FULL_CHILD = textwrap.dedent("""
    import resource, signal, sys
    sys.path.insert(0, {tests!r})
    from test_recording import RADIO, make_sweep
    from dataclasses import replace
    from sectormap.tools.record.errors import RecordingError
    from sectormap.tools.record.writer import SessionRecorder
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # get EFBIG instead of a signal
    rec = SessionRecorder({path!r}, radio=replace(RADIO, **{radio_kw}))
    resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
    n = 0
    try:
        while True:
            rec.write_sweep(make_sweep(1, n, **{sweep_kw}))
            n += 1
    except RecordingError as exc:
        print(n, "|", exc)
        try:
            rec.close()
        except RecordingError:
            pass
""")


def test_full_disk_gives_recording_error_and_keeps_committed_sweeps(tmp_path):
    # RLIMIT_FSIZE makes the kernel refuse writes past the limit (EFBIG), as a full disk
    # refuses them with ENOSPC: the recorder sees a real failed write().
    limit = 5 * 8 * 320 * 4 + 1000  # room for five sweeps and a bit of the sixth
    code = DISK_FULL_CHILD.format(tests=str(Path(__file__).parent), path=str(tmp_path / "rec"),
                                  limit=limit, sweep_kw={}, radio_kw={})
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    n_ok, message = out.split("|", 1)
    assert int(n_ok) == 5
    assert "node1-000.sigmf-data" in message and "intact" in message
    reader = RecordingReader(tmp_path / "rec")
    assert [s.sweep_id for s in reader.sweeps()] == [0, 1, 2, 3, 4]
    assert reader.segments[0].uncommitted_bytes == 0  # the partial sweep was cut off
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        meta = sigmf.fromfile(str(tmp_path / "rec" / "node1-000.sigmf-meta"))
    assert len(meta.get_annotations()) == 40


def test_metadata_that_cannot_be_written_rolls_the_sweep_back(tmp_path):
    # tiny dwells (128 bytes a sweep) with a limit the growing metadata reaches first
    code = DISK_FULL_CHILD.format(tests=str(Path(__file__).parent), path=str(tmp_path / "rec"),
                                  limit=20_000, sweep_kw={"n": 4, "m": 1, "d": 0},
                                  radio_kw={"sequence_length": 4, "periods": 1,
                                            "discard_periods": 0})
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    n_ok, message = out.split("|", 1)
    assert int(n_ok) >= 1
    assert "node1-000.sigmf-meta" in message
    reader = RecordingReader(tmp_path / "rec")
    assert [s.sweep_id for s in reader.sweeps()] == list(range(int(n_ok)))
    assert reader.segments[0].uncommitted_bytes == 0  # data cut back to the last commit
    assert not list((tmp_path / "rec").glob(".*.tmp"))  # no temporary file left behind


# --- damaged and foreign recordings ---------------------------------------------------
@pytest.fixture()
def rec_dir(tmp_path) -> Path:
    record(tmp_path / "rec", sweeps=2)
    return tmp_path / "rec"


def _edit_meta(rec_dir: Path, fn) -> None:
    """Edit node 1's metadata as an older or another writer could have written it; the
    session's collection, whose hash of that file would now differ, goes."""
    p = rec_dir / "node1-000.sigmf-meta"
    meta = json.loads(p.read_text())
    fn(meta)
    p.write_text(json.dumps(meta))
    (rec_dir / "session.sigmf-collection").unlink(missing_ok=True)


def test_truncated_data_is_reported_with_sizes(rec_dir):
    data = rec_dir / "node1-000.sigmf-data"
    size = data.stat().st_size
    os.truncate(data, size - 100)
    with pytest.raises(RecordingError, match=f"truncated: {size - 100} bytes.*{size} bytes"):
        RecordingReader(rec_dir)


def test_missing_data_file_is_named(rec_dir):
    (rec_dir / "node2-000.sigmf-data").unlink()
    with pytest.raises(RecordingError, match="node2-000.sigmf-data is missing"):
        RecordingReader(rec_dir)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["global"].__setitem__("core:sample_rate", "fast"), "core:sample_rate"),
    (lambda m: m["annotations"][3].__setitem__("sectormap:sector", "north"),
     r"annotations\[3\].*sectormap:sector"),
    (lambda m: m["annotations"][5].pop("sectormap:sweep_id"),
     r"annotations\[5\].*'sectormap:sweep_id' is missing"),
    (lambda m: m["global"].__setitem__("core:datatype", "cf32_le"), "cf32_le"),
    (lambda m: m["captures"][2].__setitem__("core:global_index", "x"),
     r"captures\[2\].*core:global_index"),
    (lambda m: m["captures"].pop(), "capture segments but"),
    (lambda m: m["annotations"][1].__setitem__("core:sample_start", 7), "contiguous"),
    (lambda m: m["global"].__setitem__("sectormap:schema_version", "2.0"),
     "schema version '2.0'.*reads schema 1.x"),
    (lambda m: m["global"].__setitem__("sectormap:schema", "someone.else"),
     "not a sectormap recording"),
    (lambda m: m["annotations"][3].__setitem__("sectormap:sector", 12),
     r"annotations\[3\].*sectormap:sector must be 0..7, got 12"),
    (lambda m: m["annotations"][2].__setitem__("sectormap:periods", 3),
     r"annotations\[2\].*core:sample_count 320 does not match the period layout"),
    (lambda m: m["annotations"][1].__setitem__("sectormap:period_length", 7),
     r"annotations\[1\].*period_length 7 differs from sectormap:radio.sequence_length 64"),
    (lambda m: m["global"].__setitem__("core:sample_rate", 5e6),
     r"core:sample_rate 5e\+06 Hz differs from sectormap:radio.sample_rate_hz 1e\+08 Hz"),
    (lambda m: m["global"]["sectormap:radio"].__setitem__("sample_rate_hz", "fast"),
     r"sectormap:radio invalid: .*sample_rate_hz.*'fast'"),
    (lambda m: m["global"]["sectormap:radio"].__setitem__("colour", "red"),
     r"sectormap:radio has unknown field\(s\) \['colour'\]"),
    (lambda m: m["captures"][4].__setitem__("core:global_index", 5),
     r"captures\[4\].*core:global_index equal to sectormap:sample_offset"),
    (lambda m: m["annotations"][4].__setitem__("sectormap:sample_offset", -2),
     r"annotations\[4\].*sample_offset' must be >= 0 \(or -1, unknown\), got -2"),
])
def test_bad_metadata_field_names_the_field(rec_dir, edit, message):
    _edit_meta(rec_dir, edit)
    with pytest.raises(RecordingError, match=message) as err:
        RecordingReader(rec_dir)
    assert "node1-000.sigmf-meta" in str(err.value)


def test_metadata_that_is_not_json_is_reported(rec_dir):
    (rec_dir / "node1-000.sigmf-meta").write_text('{"global": {')
    with pytest.raises(RecordingError, match="not valid JSON"):
        RecordingReader(rec_dir)


def test_modified_data_fails_checksum_verification(rec_dir):
    data = rec_dir / "node1-000.sigmf-data"
    raw = bytearray(data.read_bytes())
    raw[10] ^= 0xFF
    data.write_bytes(bytes(raw))
    reader = RecordingReader(rec_dir)  # sizes are fine …
    with pytest.raises(RecordingError, match="node 1 sweep 0 sector 0 fails its CRC-32"):
        reader.verify_checksums()  # … the content is not: the dwell's CRC names it
    # a recording of schema 1.0 has no CRC per dwell: the file's SHA-512 still catches it
    _edit_meta(rec_dir, lambda m: [a.pop("sectormap:crc32") for a in m["annotations"]])
    with pytest.raises(RecordingError, match="core:sha512"):
        RecordingReader(rec_dir).verify_checksums()


def test_bytes_after_the_last_committed_sweep_are_ignored_and_reported(rec_dir):
    _edit_meta(rec_dir, lambda m: m["global"].__setitem__("sectormap:complete", False))
    with open(rec_dir / "node1-000.sigmf-data", "ab") as fp:
        fp.write(b"\x01\x02\x03\x04" * 50)
    reader = RecordingReader(rec_dir)
    assert reader.info()["nodes"]["1"]["uncommitted_bytes"] == 200
    assert [s.sweep_id for s in reader.sweeps(node_id=1)] == [0, 1]


def test_info_summarises_nodes_sweeps_and_radio(rec_dir):
    info = RecordingReader(rec_dir).info()
    assert info["complete"] is True
    assert info["sweeps"] == 4
    assert info["nodes"]["1"]["captures"] == 16
    assert info["nodes"]["2"]["flag_counts"] == {"CLIPPED": 2}  # sector 5 of each sweep
    assert info["nodes"]["2"]["flagged_captures"] == 0  # clipped captures are still good
    assert info["data_bytes"] == 4 * 8 * 320 * 4
    assert info["radio"]["sequence_length"] == N
    assert info["nodes"]["2"]["pose"]["heading_deg"] == 90.0
    assert 0.01 - 1e-9 <= info["duration_s"] <= 0.02


def test_info_command_prints_summary_and_json(rec_dir, capsys):
    from sectormap.tools.cli import main
    assert main(["info", str(rec_dir), "--json", "--verify"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["sweeps"] == 4
    assert main(["info", str(rec_dir / "missing")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_damaged_recordings_are_named_by_info_in_one_line_each(rec_dir, capsys):
    from sectormap.tools.cli import main
    data = rec_dir / "node1-000.sigmf-data"
    os.truncate(data, data.stat().st_size - 8)
    assert main(["info", str(rec_dir)]) == 4  # damaged, the damage named
    out = capsys.readouterr()
    assert "DAMAGED" in out.out and "Traceback" not in out.err
    (line,) = [ln for ln in out.out.splitlines() if "damaged:" in ln]
    assert "node1-000.sigmf-data" in line and "truncated" in line and "1 of its 2 sweeps" in line
    (rec_dir / "node2-000.sigmf-data").unlink()
    os.truncate(data, data.stat().st_size + 8)  # back to its size (zeros, sizes only)
    assert main(["info", str(rec_dir), "--quick"]) == 4
    out = capsys.readouterr().out
    assert "node2-000.sigmf-data is missing" in out
    for name in ("node1-000", "node2-000"):
        (rec_dir / f"{name}.sigmf-data").unlink(missing_ok=True)
    assert main(["info", str(rec_dir)]) == 1  # nothing readable is an error, not damage
    assert "no readable segment" in capsys.readouterr().err


def test_new_recording_path_is_checked_before_a_session_starts(tmp_path):
    from sectormap.tools.record.files import check_new_recording_path
    (tmp_path / "taken").mkdir()
    with pytest.raises(RecordingError, match="taken-2"):  # suggests a free name
        check_new_recording_path(tmp_path / "taken")
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecordingError, match="is not a directory"):
        check_new_recording_path(tmp_path / "file" / "deeper" / "rec")
    assert check_new_recording_path(tmp_path / "new" / "rec") == tmp_path / "new" / "rec"


def test_one_segment_opens_by_its_metadata_or_data_file(rec_dir):
    for name in ("node2-000.sigmf-meta", "node2-000.sigmf-data"):
        reader = RecordingReader(rec_dir / name)
        assert reader.node_ids == (2,)
        assert [s.sweep_id for s in reader.sweeps()] == [0, 1]
    with pytest.raises(RecordingError, match="does not exist"):
        RecordingReader(rec_dir / "node3-000.sigmf-meta")


def test_unknown_sample_offset_is_written_without_global_index_and_read_back(tmp_path):
    sweep = make_sweep(1, 0)
    sweep[4] = dataclasses.replace(sweep[4], sample_offset=-1,
                                   flags=CaptureFlags.SHORT_READ | CaptureFlags.RETRIED)
    with SessionRecorder(tmp_path / "rec", radio=RADIO) as rec:
        rec.write_sweep(sweep)
    meta_path = tmp_path / "rec" / "node1-000.sigmf-meta"
    segments = json.loads(meta_path.read_text())["captures"]
    assert "core:global_index" not in segments[4]
    assert [s["core:global_index"] for i, s in enumerate(segments) if i != 4] == \
        [c.sample_offset for i, c in enumerate(sweep) if i != 4]
    sigmf.fromfile(str(meta_path))  # still valid SigMF (the global index is optional)
    (got,) = RecordingReader(tmp_path / "rec").sweeps()
    assert [c.sample_offset for c in got.captures] == [c.sample_offset for c in sweep]


@pytest.mark.parametrize("change, named", [
    ({"period_length": 32, "samples": np.zeros((5 * 32, 2), np.int16)}, "period length 32"),
    ({"sample_rate_hz": 50e6}, "rate 5e+07 Hz"),
    ({"sector": 8}, "sector must be 0..7"),
])
def test_recorder_refuses_a_capture_the_reader_would_refuse(tmp_path, change, named):
    sweep = [dataclasses.replace(c, **change) for c in make_sweep(1, 0)]
    with SessionRecorder(tmp_path / "rec", radio=RADIO) as rec:
        with pytest.raises(RecordingError, match=re.escape(named)):
            rec.write_sweep(sweep)


def test_antenna_fields_describe_the_antennas_in_use(tmp_path):
    with SessionRecorder(tmp_path / "rec", radio=RADIO,
                         antenna={"gain_dbi": 7.5, "beamwidth_deg": 60.0}) as rec:
        rec.write_sweep(make_sweep(1, 0))
    meta = sigmf.fromfile(str(tmp_path / "rec" / "node1-000.sigmf-meta"))
    assert meta.get_global_field("antenna:gain") == 7.5
    assert meta.get_global_field("antenna:horizontal_beam_width") == 60.0
    assert meta.get_global_field("antenna:vertical_beam_width") == 60.0  # design default
    # the antenna extension's one required field
    assert meta.get_global_field("antenna:model") == DEFAULT_ANTENNA_MODEL
    with pytest.raises(RecordingError, match="unknown field.*'colour'"):
        SessionRecorder(tmp_path / "rec2", radio=RADIO, antenna={"colour": 1.0})


def test_a_named_antenna_model_is_recorded_and_an_empty_one_refused(tmp_path):
    with SessionRecorder(tmp_path / "rec", radio=RADIO,
                         antenna={"model": "ACME SA-8 sector panel"}) as rec:
        rec.write_sweep(make_sweep(1, 0))
    meta = sigmf.fromfile(str(tmp_path / "rec" / "node1-000.sigmf-meta"))
    assert meta.get_global_field("antenna:model") == "ACME SA-8 sector panel"
    meta.validate()  # the SigMF schema of the installed sigmf package
    with pytest.raises(RecordingError, match="antenna.model"):
        SessionRecorder(tmp_path / "rec2", radio=RADIO, antenna={"model": ""})


def test_a_recordings_sectormap_fields_validate_against_the_published_schema(tmp_path):
    import jsonschema
    schema = json.loads((Path(__file__).parents[1] / "docs" /
                         "sigmf-sectormap.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    record(tmp_path / "rec", sweeps=2)
    metas = sorted((tmp_path / "rec").glob("*.sigmf-meta"))
    assert metas
    for meta_path in metas:
        meta = json.loads(meta_path.read_text())
        jsonschema.validate(meta["global"], {**schema, "$ref": "#/$defs/global"})
        for a in meta["annotations"]:
            jsonschema.validate(a, {**schema, "$ref": "#/$defs/annotation"})
    # and it is not vacuous: a dwell of sector 9 is refused
    bad = dict(meta["annotations"][0], **{"sectormap:sector": 9})
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, {**schema, "$ref": "#/$defs/annotation"})
