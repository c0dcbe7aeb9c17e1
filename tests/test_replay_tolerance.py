"""Replay's reproducibility: the same bits on one machine however the detector was compiled,
and the documented tolerance (not the last bit) between machines."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np

from sectormap.dsp.types import CIR, Echo, EchoFlags, SectorEchoes
from sectormap.tools.record.derived import REPLAY_ATOL, REPLAY_RTOL, entry_parts_close

CLI = [sys.executable, "-m", "sectormap.tools.cli"]
FS = 100e6


def _entry(rng: np.random.Generator) -> tuple[CIR, tuple[SectorEchoes, ...], None]:
    taps = (rng.standard_normal((2, 64)) + 1j * rng.standard_normal((2, 64))).astype(
        np.complex64) * 1e-3
    cir = CIR(1, 3, (0, 1), FS, taps, np.arange(64) / FS, np.array([1e-8, 2e-8]), (0, 0))
    echoes = tuple(SectorEchoes(1, 3, s, (Echo(s, 2.0e-8 + s * 1e-9, 1e-10, 30.0,
                                               complex(1e-3, -2e-4)),), -80.0)
                   for s in (0, 1))
    return cir, echoes, None


def _nudge_rtt(entry, rel: float):
    cir, echoes, m = entry
    e = echoes[0].echoes[0]
    moved = dataclasses.replace(echoes[0], echoes=(dataclasses.replace(
        e, rtt_s=e.rtt_s * (1.0 + rel)),))
    return cir, (moved,) + echoes[1:], m


def test_results_within_the_tolerance_agree_and_beyond_it_or_in_kind_differ():
    a = _entry(np.random.default_rng(1))
    assert entry_parts_close(a, a) == []
    # 1000 last bits of an RTT (2e-8 s · 1e-13): another machine's rounding, agrees
    assert entry_parts_close(a, _nudge_rtt(a, 1e-13)) == []
    # 10 ppm of 20 ns (0.2 ps, 30 µm of range): 1e4 times the tolerance, differs
    assert entry_parts_close(a, _nudge_rtt(a, 1e4 * REPLAY_RTOL)) == ["echoes"]
    # CIR taps: tolerance relative to the array's peak
    cir = a[0]
    peak = float(np.max(np.abs(cir.taps)))
    small = cir.taps.copy()
    small[0, 5] += np.complex64(0.1 * REPLAY_RTOL * peak)
    big = cir.taps.copy()
    big[0, 5] += np.complex64(1e-5 * peak)  # above float32 resolution of the peak
    assert entry_parts_close(a, (dataclasses.replace(cir, taps=small),) + a[1:]) == []
    assert entry_parts_close(a, (dataclasses.replace(cir, taps=big),) + a[1:]) == ["cir"]
    # a flag or one echo more is a difference however close the numbers
    flagged = dataclasses.replace(a[1][1], flags=EchoFlags.LEAKAGE_MISFIT)
    assert entry_parts_close(a, (a[0], (a[1][0], flagged), None)) == ["echoes"]
    assert entry_parts_close(a, (a[0], a[1][:1], None)) == ["echoes"]
    assert REPLAY_ATOL <= 1e-15  # 1 fs, 1 fm: no physical slack


def test_a_recording_made_while_compiling_replays_bit_for_bit_from_the_cached_build(tmp_path):
    """The survey compiles the echo detector into an empty cache; the replay loads that
    build from the cache. Both must give the same bits (fastmath reassociation, which can
    differ between a fresh compilation and a cached one, is not used)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    rec = tmp_path / "R"
    survey = subprocess.run(CLI + ["survey", "--sim", "paper-room", "--sweeps", "2",
                                   "--no-stream", "--quiet", "--record", str(rec)],
                            env=env, capture_output=True, text=True, timeout=600)
    assert survey.returncode == 0, survey.stderr[-2000:]
    assert any((tmp_path / "cache").rglob("*.nbc")), "the survey compiled nothing into the cache"
    replay = subprocess.run(CLI + ["replay", str(rec), "--json"], env=env,
                            capture_output=True, text=True, timeout=600)
    out = json.loads(replay.stdout)
    assert out["compared"] == out["recorded_entries"] == 4
    assert out["identical"] == 4, out["mismatched_parts"]
    assert replay.returncode == 0
