"""kill -9 of a recording survey, at moments chosen by what it has written (not by time):
whatever it had committed is readable afterwards, nothing is reported damaged, and the
recording replays bit for bit."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sectormap.tools.record.reader import RecordingReader

CLI = [sys.executable, "-m", "sectormap.tools.cli"]
SURVEY = ["survey", "--sim", "--sweeps", "0", "--quiet", "--no-stream",
          "--set", "radio.periods=4"]
# kill points: the sweeps (both nodes together) committed before the kill; two seeded
# random ones besides the first sweep and a metadata rewrite boundary
KILL_AFTER = (1, 16, *np.random.default_rng(14).integers(2, 40, 2).tolist())


def _committed(rec: Path) -> dict[int, int]:
    """Sweeps per node the recorder's metadata says are committed (what a user was told)."""
    out: dict[int, int] = {}
    for meta in rec.glob("node*-*.sigmf-meta"):
        try:
            g = json.loads(meta.read_text())["global"]
            node = int(g["sectormap:node_id"])
            out[node] = out.get(node, 0) + int(g["sectormap:committed"]["sweeps"])
        except (OSError, ValueError, KeyError):
            pass  # being replaced at this moment (atomic rename: the old one or the new one)
    return out


def _kill_after(rec: Path, sweeps: int) -> dict[int, int]:
    proc = subprocess.Popen(CLI + SURVEY + ["--record", str(rec)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        seen: dict[int, int] = {}
        while sum(seen.values()) < sweeps:
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            seen = _committed(rec) if rec.exists() else {}
            time.sleep(0.01)  # a poll, not a deadline: the kill point is what was written
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return seen


@pytest.mark.parametrize("sweeps", KILL_AFTER)
def test_a_survey_killed_while_recording_leaves_every_committed_sweep_readable(tmp_path,
                                                                                sweeps):
    rec = tmp_path / "rec"
    told = _kill_after(rec, sweeps)
    reader = RecordingReader(rec, salvage=True)
    assert reader.damage == []
    read: dict[int, int] = {}
    for sw in reader.sweeps():
        read[sw.node_id] = read.get(sw.node_id, 0) + 1
    for node, n in told.items():  # nothing the user was told is committed is lost
        assert read.get(node, 0) >= n, (node, read, told)
    info = subprocess.run(CLI + ["info", str(rec)], capture_output=True, text=True,
                          timeout=300)
    assert info.returncode == 0, info.stdout + info.stderr
    assert "INTERRUPTED" in info.stdout
    replay = subprocess.run(CLI + ["replay", str(rec), "--json"], capture_output=True,
                            text=True, timeout=600)
    out = json.loads(replay.stdout)
    assert replay.returncode == 0, out
    assert out["replayed"] == sum(read.values())
    assert out["identical"] == out["compared"] == out["recorded_entries"]
