"""The CIR stream into a real GNU Radio flowgraph (stock gr-zeromq ``ZMQ SUB Source`` →
``Head`` → ``Vector Sink``), run by an interpreter that has GNU Radio (Debian's
``gnuradio`` package puts it in ``/usr/bin/python3``; ``SECTORMAP_GNURADIO_PYTHON`` names
another). Where no interpreter can import GNU Radio the test is skipped:
``tests/test_gnuradio_cirs.py`` checks the same stream with a plain ZeroMQ SUB socket."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sectormap.tools.record.derived import load_derived

CLI = [sys.executable, "-m", "sectormap.tools.cli"]
N_TAPS = 1024  # the default sounding sequence's length: the SUB Source's vector length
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
        fg = subprocess.run([GR_PYTHON, str(script), endpoint, str(VECTORS), str(N_TAPS),
                             str(out)], capture_output=True, text=True, timeout=600)
        assert fg.returncode == 0, fg.stderr
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    got = np.load(out)
    assert got.shape == (VECTORS, N_TAPS)
    rows = [(s, row.astype("<c8").tobytes())
            for e in load_derived(rec / "derived") if e.node_id == 1 and e.cir is not None
            for s, row in zip(e.cir.sectors, e.cir.taps, strict=True)]
    index = {b: i for i, (_, b) in enumerate(rows)}
    found = [index.get(v.astype("<c8").tobytes()) for v in got]
    assert None not in found, "GNU Radio read a vector that is not one of the survey's CIRs"
    assert found == list(range(found[0], found[0] + VECTORS))
    sectors = [rows[i][0] for i in found]
    assert sectors == [(sectors[0] + j) % 8 for j in range(VECTORS)]
