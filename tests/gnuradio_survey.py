"""A survey that publishes node 1's CIRs for GNU Radio, and the check that vectors read off
that stream are the survey's own recorded CIRs (shared by the GNU Radio stream tests)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sectormap.tools.record.derived import load_derived

CLI = [sys.executable, "-m", "sectormap.tools.cli"]
N_TAPS = 1024  # the default sounding sequence's length: the SUB Source's vector length


@contextmanager
def gr_cirs_survey(rec: Path) -> Iterator[str]:
    """Run ``survey --sim --gr-cirs 1=…`` recording to ``rec`` until the block ends; yield
    the endpoint it bound. On leaving, Ctrl-C ends the survey, which must exit 0."""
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
        yield endpoint
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0


def check_recorded_cirs(rec: Path, vectors: list[bytes]) -> list[np.ndarray]:
    """Assert each vector (raw ``<c8`` items) is one of node 1's recorded CIRs, bit for bit,
    consecutive and in sector order (a late joiner may start mid-sweep); the vectors."""
    arrays = [np.frombuffer(b, dtype="<c8") for b in vectors]
    assert all(v.shape == (N_TAPS,) for v in arrays)
    rows = [(s, row.astype("<c8").tobytes())
            for e in load_derived(rec / "derived") if e.node_id == 1 and e.cir is not None
            for s, row in zip(e.cir.sectors, e.cir.taps, strict=True)]
    index = {b: i for i, (_, b) in enumerate(rows)}
    found = [index.get(b) for b in vectors]
    assert None not in found, "a vector that is not one of the survey's CIRs"
    assert found == list(range(found[0], found[0] + len(vectors)))
    sectors = [rows[i][0] for i in found]
    assert sectors == [(sectors[0] + j) % 8 for j in range(len(vectors))]
    return arrays
