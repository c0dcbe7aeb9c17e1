"""The CIR stream into a real GNU Radio flowgraph (stock gr-zeromq ``ZMQ SUB Source`` →
``Head`` → ``Vector Sink``), run by an interpreter that has GNU Radio (Debian's
``gnuradio`` package puts it in ``/usr/bin/python3``; ``SECTORMAP_GNURADIO_PYTHON`` names
another). Where no interpreter can import GNU Radio the test is skipped:
``tests/test_gnuradio_cirs.py`` checks the same stream with a plain ZeroMQ SUB socket."""

from __future__ import annotations

import os
import shutil
import subprocess
import textwrap

import numpy as np
import pytest
from gnuradio_survey import N_TAPS, check_recorded_cirs, gr_cirs_survey

VECTORS = 40  # five sweeps of node 1
FLOWGRAPH = textwrap.dedent("""
    import sys
    import numpy as np
    from gnuradio import blocks, gr, zeromq
    endpoint, n, vlen, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    tb = gr.top_block()
    src = zeromq.sub_source(gr.sizeof_gr_complex, vlen, endpoint, 100, False, -1, "")
    head = blocks.head(gr.sizeof_gr_complex * vlen, n)
    sink = blocks.vector_sink_c(vlen)
    tb.connect(src, head, sink)
    tb.run()
    np.save(out, np.array(sink.data(), dtype=np.complex64).reshape(-1, vlen))
    print(gr.version())
""")


def _gnuradio_python() -> str | None:
    candidates = [os.environ.get("SECTORMAP_GNURADIO_PYTHON"), "/usr/bin/python3",
                  shutil.which("python3")]
    for exe in filter(None, candidates):
        if os.path.exists(exe) and subprocess.run(
                [exe, "-c", "from gnuradio import zeromq, blocks, gr"],
                capture_output=True).returncode == 0:
            return exe
    return None


GR_PYTHON = _gnuradio_python()


@pytest.mark.skipif(GR_PYTHON is None, reason="no interpreter here can import GNU Radio "
                    "(Debian: apt install gnuradio)")
def test_a_real_gnuradio_flowgraph_reads_the_surveys_cirs(tmp_path):
    rec, out, script = tmp_path / "rec", tmp_path / "got.npy", tmp_path / "flowgraph.py"
    script.write_text(FLOWGRAPH)
    with gr_cirs_survey(rec) as endpoint:
        fg = subprocess.run([GR_PYTHON, str(script), endpoint, str(VECTORS), str(N_TAPS),
                             str(out)], capture_output=True, text=True, timeout=600)
        assert fg.returncode == 0, fg.stderr
    got = np.load(out)
    assert got.shape == (VECTORS, N_TAPS)
    check_recorded_cirs(rec, [v.astype("<c8").tobytes() for v in got])
