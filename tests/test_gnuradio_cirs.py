"""The CIR stream for GNU Radio: read here as a stock gr-zeromq ``ZMQ SUB Source`` reads it
(a plain ZeroMQ SUB socket, every message one vector of little-endian complex64, no header,
no sectormap code in the reading), from a survey running in another process; the vectors
are the survey's own CIRs, bit for bit, one per sector dwell in sector order."""

from __future__ import annotations

import numpy as np
import pytest
import zmq
from gnuradio_survey import check_recorded_cirs, gr_cirs_survey

from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.gnuradio import parse_endpoints

VECTORS = 24  # three sweeps of node 1
RECV_TIMEOUT_MS = 120_000  # a hang guard


def _read_like_gnuradio(endpoint: str, n: int) -> list[bytes]:
    """What a ZMQ SUB Source (type complex, vector length 1024, pass tags off) gets: raw items."""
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
    with gr_cirs_survey(rec) as endpoint:
        got = _read_like_gnuradio(endpoint, VECTORS)
    vectors = check_recorded_cirs(rec, got)
    # a CIR, not noise: its strongest tap is tens of dB above the median (the leakage and
    # wall echoes of the simulated room)
    peak_db = [20 * np.log10(np.max(np.abs(v)) / np.median(np.abs(v))) for v in vectors]
    assert min(peak_db) > 20.0


def test_gr_cirs_endpoints_parse_and_a_bad_one_is_named():
    assert parse_endpoints(["1=5600", "2=tcp://0.0.0.0:5601"]) == {
        1: "tcp://127.0.0.1:5600", 2: "tcp://0.0.0.0:5601"}
    with pytest.raises(StreamError, match="NODE=ENDPOINT"):
        parse_endpoints(["tcp://127.0.0.1:5600"])
