"""Crash safety of a recorded session on the simulated radio: SIGKILL at any moment.

A child process records both simulated nodes of paper-room sweep after sweep and reports
each committed sweep on stdout; the parent SIGKILLs it mid-sweep, reopens the recording
with sigmf's own reader and with :class:`RecordingReader`, and checks that every sweep the
child reported is there with exactly the samples the node delivered. The child drives the
nodes through the driver layer (pyusb on the simulated USB bus, pyserial on the simulated
switch).
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest
import sigmf
from children import stop_child

from sectormap.tools.record.reader import RecordingReader

RADIO_KW = {"periods": 8}  # fewer periods than the default keep the test fast
CHILD = textwrap.dedent("""
    import hashlib
    from sectormap.firmware_iface.base import RadioConfig
    from sectormap.tools.session import config as sc
    from sectormap.tools.session.pipeline import sequence_spec
    from sectormap.tools.session.setup import open_sim_nodes
    from sectormap.tools.record.writer import SessionRecorder
    cfg = sc.SessionConfig(radio=RadioConfig(**{radio_kw!r}))
    spec = sequence_spec(cfg.sequence, cfg.radio)
    setup = open_sim_nodes(cfg, spec)
    rec = SessionRecorder({path!r}, radio=cfg.radio, sequence=spec.to_dict(),
                          poses=setup.poses, session_config=cfg.to_dict(),
                          sweeps_per_segment={per_segment})
    print("ready", flush=True)
    while True:
        for source in setup.sources:
            caps = source.sweep().captures
            rec.write_sweep(caps)
            digest = hashlib.sha256(b"".join(c.samples.tobytes() for c in caps)).hexdigest()
            print(caps[0].node_id, caps[0].sweep_id, digest, flush=True)
""")
STARTUP_TIMEOUT_S = 60.0


def _run_and_kill(path: Path, n_reported: int, extra_delay_s: float,
                  per_segment: int = 256) -> tuple[list[tuple[int, int]], dict]:
    """Run the child until it reported ``n_reported`` committed sweeps, wait, SIGKILL it.
    Returns the reported (node, sweep) ids and their sample digests."""
    code = CHILD.format(radio_kw=RADIO_KW, path=str(path), per_segment=per_segment)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    reported: list[tuple[int, int]] = []
    digests: dict[tuple[int, int], str] = {}
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    try:
        while len(reported) < n_reported:
            left = deadline - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                raise AssertionError(f"child did not report sweeps in time: "
                                     f"{proc.stderr.read() if proc.poll() is not None else ''}")
            ready, _, _ = select.select([proc.stdout], [], [], left)
            if not ready:
                continue
            line = proc.stdout.readline().split()
            if len(line) == 3:
                reported.append((int(line[0]), int(line[1])))
                digests[reported[-1]] = line[2]
        time.sleep(extra_delay_s)  # land somewhere inside a later sweep
    finally:
        stop_child(proc, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    return reported, digests


def _check_recording(path: Path, reported: list[tuple[int, int]]) -> RecordingReader:
    # sigmf's own reader opens every node's file and holds every reported sweep; segments
    # finished by rotation are final (checksummed, verified by sigmf), the open one is not
    metas = sorted(path.glob("node*-*.sigmf-meta"))
    last = {m.name.split("-")[0]: m for m in metas}
    for meta_path in metas:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no "non-integer number of samples" either
            meta = sigmf.fromfile(str(meta_path))
        is_open = last[meta_path.name.split("-")[0]] == meta_path
        assert meta.get_global_field("sectormap:complete") is (not is_open)
        on_disk = json.loads(meta_path.read_text())["global"]
        assert ("core:sha512" in on_disk) is (not is_open)  # checksums once finalised
        assert len(meta.get_captures()) == len(meta.get_annotations())
    reader = RecordingReader(path)
    assert not reader.complete
    got = [(s.node_id, s.sweep_id) for s in reader.sweeps()]
    assert got[:len(reported)] == reported  # every reported sweep, in order
    assert len(got) - len(reported) <= 1  # at most one committed but not yet reported
    for meta_path in path.glob("node*-*.sigmf-meta"):
        meta = json.loads(meta_path.read_text())
        n_annot = len(meta["annotations"])
        assert n_annot % 8 == 0  # whole sweeps only
    return reader


@pytest.mark.parametrize("extra_delay_s", [0.0, 0.013])
def test_sigkill_mid_sweep_leaves_every_completed_sweep_readable(tmp_path, extra_delay_s):
    rec = tmp_path / "rec"
    reported, digests = _run_and_kill(rec, n_reported=6, extra_delay_s=extra_delay_s)
    reader = _check_recording(rec, reported)
    # the samples read back are exactly those the node delivered to the recorder
    for sweep in reader.sweeps():
        key = (sweep.node_id, sweep.sweep_id)
        if key in digests:
            got = hashlib.sha256(b"".join(c.samples.tobytes() for c in sweep.captures))
            assert got.hexdigest() == digests[key], key


def test_sigkill_across_segment_rotation_keeps_all_segments(tmp_path):
    rec = tmp_path / "rec"
    reported, _ = _run_and_kill(rec, n_reported=7, extra_delay_s=0.002, per_segment=2)
    reader = _check_recording(rec, reported)
    assert len({s.index for s in reader.segments}) >= 2
    assert os.path.getsize(reader.segments[0].data_path) == reader.segments[0].data_bytes
