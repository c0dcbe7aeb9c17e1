"""The CIR stream for GNU Radio: read here as a stock gr-zeromq ``ZMQ SUB Source`` reads it
(a plain ZeroMQ SUB socket, every message one vector of little-endian complex64, no header,
no sectormap code in the reading), from a survey running in another process; the vectors
are the survey's own CIRs, bit for bit, one per sector dwell in sector order."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import numpy as np
import pytest
import zmq

from sectormap.tools.record.derived import load_derived
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.gnuradio import parse_endpoints

CLI = [sys.executable, "-m", "sectormap.tools.cli"]
N_TAPS = 1024  # the default sounding sequence's length: the flowgraph's vector length
VECTORS = 24  # three sweeps of node 1
RECV_TIMEOUT_MS = 120_000  # a hang guard


def _read_like_gnuradio(endpoint: str, n: int) -> list[bytes]:
    """What a ZMQ SUB Source (type complex, vlen N_TAPS, pass tags off) gets: raw items."""
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.rcvtimeo = RECV_TIMEOUT_MS
    sub.connect(endpoint)
    try:
        out = []
        while len(out) < n:
            parts = sub.recv_multipart()
            assert len(parts) == 1  # no header frame: one frame of items
            out.append(parts[0])
        return out
    finally:
        sub.close(linger=0)
        ctx.term()


def test_a_zmq_sub_source_reads_every_dwells_cir_as_a_complex_vector(tmp_path):
    rec = tmp_path / "rec"
    proc = subprocess.Popen(CLI + ["-v", "survey", "--sim", "--sweeps", "0", "--no-stream",
                                   "--quiet", "--set", "radio.periods=8", "--record", str(rec),
                                   "--gr-cirs", "1=tcp://127.0.0.1:*"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        endpoint = None
        for line in proc.stderr:
            m = re.search(r"node 1 CIRs for GNU Radio on (tcp://\S+)", line)
            if m:
                endpoint = m.group(1)
                break
        assert endpoint is not None, "the survey never bound the GNU Radio stream"
        got = _read_like_gnuradio(endpoint, VECTORS)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    vectors = [np.frombuffer(b, dtype="<c8") for b in got]
    assert all(v.shape == (N_TAPS,) for v in vectors)
    # the survey's recorded CIRs of node 1, each sector's row, in recorded order
    rows = [(e.sweep_id, s, row.astype("<c8").tobytes())
            for e in load_derived(rec / "derived") if e.node_id == 1 and e.cir is not None
            for s, row in zip(e.cir.sectors, e.cir.taps, strict=True)]
    index = {b: i for i, (_, _, b) in enumerate(rows)}
    found = [index.get(b) for b in got]
    assert None not in found, "a vector that is not one of the survey's CIRs"
    # consecutive dwells, in the node's sector order (a late joiner may start mid-sweep)
    assert found == list(range(found[0], found[0] + VECTORS))
    sectors = [rows[i][1] for i in found]
    assert sectors == [(sectors[0] + j) % 8 for j in range(VECTORS)]
    # a CIR, not noise: its strongest tap is tens of dB above the median (the leakage and
    # wall echoes of the simulated room)
    peak_db = [20 * np.log10(np.max(np.abs(v)) / np.median(np.abs(v))) for v in vectors]
    assert min(peak_db) > 20.0


def test_gr_cirs_endpoints_parse_and_a_bad_one_is_named():
    assert parse_endpoints(["1=5600", "2=tcp://0.0.0.0:5601"]) == {
        1: "tcp://127.0.0.1:5600", 2: "tcp://0.0.0.0:5601"}
    with pytest.raises(StreamError, match="NODE=ENDPOINT"):
        parse_endpoints(["tcp://127.0.0.1:5600"])
