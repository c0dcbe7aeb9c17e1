"""Recording throughput: sweeps committed per second by the SigMF recorder.

Writes synthetic raw sweeps (``ci16``, N × (M + discard) samples a dwell, eight dwells a
sweep, two nodes alternating) into a fresh recording in a temporary directory, with and
without the per-sweep ``fsync``, and reports sweeps/s, MB/s and the time of one commit.
The in-run baseline is a plain ``numpy.ndarray.tofile`` append of the same bytes (no
metadata, no fsync): the cost of the SigMF bookkeeping is the ratio between them.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import Capture, RadioConfig
from sectormap.tools.bench.sweep import TARGET_SWEEPS_PER_S
from sectormap.tools.record.writer import SessionRecorder
from sectormap.tools.session.config import positive_int

N_NODES = 2  # the recorder alternates the sweeps of the two nodes of a session


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sweeps", type=positive_int, default=200, help="sweeps per run (both nodes)")
    parser.add_argument("--periods", type=positive_int, default=k.DEFAULT_PERIODS, help="M")
    parser.add_argument("--dir", default=None, help="directory to write in (default: temp)")


def _sweeps(radio: RadioConfig, n: int) -> list[list[Capture]]:
    rng = np.random.default_rng(0)
    block = rng.integers(-3000, 3000, (radio.dwell_samples, 2)).astype(np.int16)
    out = []
    for i in range(n):
        node, sweep = 1 + i % N_NODES, i // N_NODES
        out.append([Capture(node_id=node, sector=s, sweep_id=sweep,
                            capture_id=sweep * k.N_SECTORS + s,
                            sample_offset=(sweep * k.N_SECTORS + s) * radio.dwell_samples,
                            timestamp_s=time.time(), sample_rate_hz=radio.sample_rate_hz,
                            format="ci16", period_length=radio.sequence_length,
                            periods=radio.periods, discard_periods=radio.discard_periods,
                            full_scale=float(k.ADC_FULL_SCALE_CODE), samples=block)
                    for s in range(k.N_SECTORS)])
    return out


def _run_recorder(base: Path, name: str, radio: RadioConfig, sweeps: list, durable: bool
                  ) -> tuple[float, list[float]]:
    commits = []
    t0 = time.perf_counter()
    with SessionRecorder(base / name, radio=radio, durable=durable) as rec:
        for caps in sweeps:
            t = time.perf_counter()
            rec.write_sweep(caps)
            commits.append(time.perf_counter() - t)
    return time.perf_counter() - t0, commits


def run(args: argparse.Namespace) -> dict:
    radio = RadioConfig(periods=args.periods)
    sweeps = _sweeps(radio, args.sweeps)
    sweep_bytes = k.N_SECTORS * radio.dwell_samples * 4
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        base = Path(tmp)
        t_base = time.perf_counter()
        with open(base / "baseline.bin", "wb") as fp:
            for caps in sweeps:
                for c in caps:
                    c.samples.tofile(fp)
        t_base = time.perf_counter() - t_base
        t_durable, c_durable = _run_recorder(base, "durable", radio, sweeps, True)
        t_fast, c_fast = _run_recorder(base, "no_fsync", radio, sweeps, False)
    n = len(sweeps)
    return {
        "sweeps": n, "sweep_bytes": sweep_bytes,
        "fsync_sweeps_per_s": n / t_durable,
        "fsync_mb_per_s": n * sweep_bytes / t_durable / 1e6,
        "fsync_commit_ms_p50": float(np.percentile(c_durable, 50) * 1e3),
        "fsync_commit_ms_p99": float(np.percentile(c_durable, 99) * 1e3),
        "no_fsync_sweeps_per_s": n / t_fast,
        "no_fsync_mb_per_s": n * sweep_bytes / t_fast / 1e6,
        "no_fsync_commit_ms_p99": float(np.percentile(c_fast, 99) * 1e3),
        "baseline_tofile_mb_per_s": n * sweep_bytes / t_base / 1e6,
        "needed_sweeps_per_s": N_NODES * TARGET_SWEEPS_PER_S,  # both nodes at the target
    }
