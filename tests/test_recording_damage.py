"""Damaged recordings: every missing, truncated or corrupt file is named, and what is
intact is still read and replayed. Real recordings of a simulated session, damaged on disk
the way a crash, a copy gone wrong or a failing disk would, read back by real processes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.files import check_new_recording_path
from sectormap.tools.record.reader import RecordingReader

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 120  # hang guard: a simulated session and a few replays
CLI = [sys.executable, "-m", "sectormap.tools.cli"]
SWEEPS = 4  # per node; two sweeps a segment: segments 000 and 001 per node
EXIT_DAMAGED = 4


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    rec = tmp_path_factory.mktemp("rec") / "session"
    run = subprocess.run(CLI + ["survey", "--sim", "--sweeps", str(SWEEPS), "--no-stream",
                                "--quiet", "--record", str(rec),
                                "--set", "radio.periods=8",
                                "--set", "recording.sweeps_per_segment=2",
                                "--set", "recording.derived_flush_sweeps=4"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    return rec


@pytest.fixture()
def rec(recording, tmp_path) -> Path:
    """A fresh copy of the recording to damage."""
    return Path(shutil.copytree(recording, tmp_path / "copy"))


def _cli(*argv: str) -> tuple[int, dict]:
    run = subprocess.run(CLI + [*argv, "--json"], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in run.stderr, run.stderr[-2000:]
    return run.returncode, json.loads(run.stdout)


def _flip_bit(path: Path, offset: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x10
    path.write_bytes(bytes(raw))


def test_an_intact_recording_is_complete_and_replays_bit_for_bit(rec):
    rc, info = _cli("info", str(rec))
    assert rc == 0 and info["complete"] and info["damage"] == []
    rc, out = _cli("replay", str(rec))
    assert rc == 0
    assert out["replayed"] == out["sweeps"] == 2 * SWEEPS == out["identical"]


def test_a_missing_segment_metadata_is_named_and_the_recording_is_not_complete(rec):
    (rec / "node1-001.sigmf-meta").unlink()  # the collection names it
    rc, info = _cli("info", str(rec))
    assert rc == EXIT_DAMAGED and not info["complete"]
    assert [Path(d["path"]).name for d in info["damage"]] == ["node1-001.sigmf-meta"]
    assert "collection names it" in info["damage"][0]["problem"]
    with pytest.raises(RecordingError, match="node1-001.sigmf-meta: missing"):
        RecordingReader(rec)  # the strict reader refuses it


def test_a_segment_missing_between_two_of_an_interrupted_session_is_named(rec):
    (rec / "session.sigmf-collection").unlink()  # interrupted: no collection yet
    (rec / "node2-000.sigmf-meta").unlink()
    (rec / "node2-000.sigmf-data").unlink()
    reader = RecordingReader(rec, salvage=True)
    assert [d.path.name for d in reader.damage] == ["node2-000.sigmf-meta"]
    assert "missing between the node's segments [1]" in reader.damage[0].problem


def test_a_data_file_truncated_by_a_sweep_loses_that_sweep_only(rec):
    data = rec / "node2-001.sigmf-data"
    os.truncate(data, data.stat().st_size - 1000)  # into the last sweep of node 2
    rc, info = _cli("info", str(rec))
    assert rc == EXIT_DAMAGED
    assert info["damage"][0]["path"].endswith("node2-001.sigmf-data")
    assert "truncated" in info["damage"][0]["problem"]
    assert "1 of its 2 sweeps" in info["damage"][0]["lost"]
    rc, out = _cli("replay", str(rec))
    assert rc == EXIT_DAMAGED
    assert (out["sweeps"], out["replayed"], out["skipped_sweeps"]) == (2 * SWEEPS,
                                                                       2 * SWEEPS - 1, 1)
    # it was node 2's last sweep: everything before it is reproduced bit for bit
    assert out["identical"] == out["compared"] == 2 * SWEEPS - 1


def test_a_truncated_derived_chunk_is_named_and_every_sweep_still_replays(rec):
    chunk = sorted((rec / "derived").glob("d-*.npz"))[-1]
    os.truncate(chunk, chunk.stat().st_size // 2)
    rc, out = _cli("replay", str(rec))
    assert rc == EXIT_DAMAGED
    assert [Path(d["path"]).name for d in out["damage"]] == [chunk.name]
    assert out["replayed"] == 2 * SWEEPS  # derived data is recomputed from the samples
    assert out["compared"] == out["identical"] == out["recorded_entries"] < 2 * SWEEPS


def test_a_bit_flip_in_the_samples_names_the_file_sweep_and_sector(rec):
    meta = json.loads((rec / "node1-001.sigmf-meta").read_text())
    third = meta["annotations"][2]  # sector 2 of the segment's first sweep
    _flip_bit(rec / "node1-001.sigmf-data", third["core:sample_start"] * 4 + 100)
    rc, info = _cli("info", str(rec))
    assert rc == EXIT_DAMAGED
    (d,) = info["damage"]
    assert d["path"].endswith("node1-001.sigmf-data")
    assert (f"sweep {third['sectormap:sweep_id']} sector 2" in d["problem"]
            and "CRC-32" in d["problem"])
    rc, out = _cli("replay", str(rec))
    assert rc == EXIT_DAMAGED and out["skipped_sweeps"] == 1
    assert f"sweep {third['sectormap:sweep_id']} of node 1" in out["damage"][0]["lost"]
    assert _cli("info", str(rec), "--quick")[0] == 0  # without reading the samples: unseen


def test_a_leftover_temporary_file_is_reported(rec):
    (rec / ".node1-001.sigmf-meta.tmp").write_text("{")
    rc, info = _cli("info", str(rec))
    assert rc == 0  # harmless: the write it belonged to never replaced anything
    assert [Path(p).name for p in info["leftover_files"]] == [".node1-001.sigmf-meta.tmp"]


def test_a_closed_pipe_keeps_replays_exit_status(rec):
    _flip_bit(rec / "node2-000.sigmf-data", 64)
    proc = subprocess.Popen(CLI + ["replay", str(rec)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()  # `sectormap replay REC | true`: the reader is gone at once
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_DAMAGED, err.decode()[-2000:]


@pytest.fixture()
def read_only_dir(tmp_path):
    """A directory this process cannot write to: mode 0555, or for root (who writes
    anywhere) a read-only tmpfs mounted there."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() != 0:
        d.chmod(0o555)
        yield d
        d.chmod(0o755)
        return
    run = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)],
                         capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, f"cannot mount a read-only tmpfs as root: {run.stderr}"
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], capture_output=True, timeout=30)


def test_an_unwritable_destination_is_refused_before_a_session_starts(read_only_dir, tmp_path):
    with pytest.raises(RecordingError, match=f"{read_only_dir} is not writable"):
        check_new_recording_path(read_only_dir / "new" / "rec")
    # the survey refuses it before it opens a node or calibrates: no line of its progress
    run = subprocess.run(CLI + ["survey", "--sim", "--sweeps", "1", "--record",
                                str(read_only_dir / "rec")], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 1 and "is not writable" in run.stderr
    assert "sweeps" not in run.stderr  # the status line of a running session never came
    assert check_new_recording_path(tmp_path / "fine" / "rec") == tmp_path / "fine" / "rec"
