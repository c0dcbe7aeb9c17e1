"""Time to synthesise one full 8-sector sweep with the channel simulator.

Measures ``ChannelSimulator.dwell`` for the 8 sectors of a sweep (N = sequence length,
M + discarded periods each) on one core, and as the in-run baseline the same sweep made
the direct way: the whole TX stream convolved with each sector's band-limited impulse
response (``scipy.signal.fftconvolve``), plus the same noise and ADC. Prints the medians
and their ratio.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy.signal import fftconvolve

from sectormap.dsp.sequences import zadoff_chu
from sectormap.firmware_iface.base import ADC_FULL_SCALE_CODE, N_SECTORS, RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.scene import load_scene
from sectormap.tools.session.config import positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper-room")
    p.add_argument("--repeats", type=positive_int, default=30,
                   help="sweeps to time (median reported)")
    p.add_argument("--periods", type=positive_int, default=None,
                   help="M (default: the radio default)")


def pin_to_one_core() -> int | None:
    """Pin this process to one CPU (the benchmarks' 'one core'); returns it, or None."""
    try:
        cpu = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def _baseline_sweep(sim: ChannelSimulator, x: np.ndarray, n_periods: int, start: int) -> list:
    n = x.size
    stream = np.tile(x / np.sqrt(np.mean(np.abs(x) ** 2)), n_periods + 1)
    out = []
    for k in range(N_SECTORS):
        h = np.fft.ifft((sim.h_paths[k] + sim.leakage_gain(k, start) * sim.h_leak) * sim.sys_phase)
        y = fftconvolve(stream, h)[n:n + n * n_periods] * sim.adc_scale
        rng = np.random.Generator(np.random.PCG64([sim.seed, sim.node_id, k, start]))
        noise = rng.standard_normal((y.size, 2), dtype=np.float32)
        noise *= np.float32(sim.noise_sigma_codes)
        noise[:, 0] += y.real.astype(np.float32)
        noise[:, 1] += y.imag.astype(np.float32)
        np.rint(noise, out=noise)
        np.clip(noise, -ADC_FULL_SCALE_CODE - 1, ADC_FULL_SCALE_CODE, out=noise)
        out.append(noise.astype(np.int16))
        start += y.size
    return out


def run(args: argparse.Namespace) -> dict:
    cpu = pin_to_one_core()
    radio = RadioConfig() if args.periods is None else RadioConfig(periods=args.periods)
    sim = ChannelSimulator(load_scene(args.scenario), radio, pair=0, node=1)
    x = zadoff_chu(radio.sequence_length)
    n_periods = radio.discard_periods + radio.periods
    dwell = radio.dwell_samples

    def ours(i: int) -> None:
        for k in range(N_SECTORS):
            sim.dwell(x, k, n_periods, (i * N_SECTORS + k) * dwell)

    def baseline(i: int) -> None:
        _baseline_sweep(sim, x, n_periods, i * N_SECTORS * dwell)

    def median_ms(fn, repeats: int) -> float:
        fn(0)  # warm caches
        times = []
        for i in range(repeats):
            t0 = time.perf_counter()
            fn(i + 1)
            times.append(time.perf_counter() - t0)
        return float(np.median(times) * 1e3)

    sweep_ms = median_ms(ours, args.repeats)
    baseline_ms = median_ms(baseline, max(5, args.repeats // 3))
    return {
        "benchmark": "sim", "scenario": args.scenario, "sequence_length": radio.sequence_length,
        "periods": radio.periods, "discard_periods": radio.discard_periods,
        "sectors": N_SECTORS, "samples_per_sweep": N_SECTORS * dwell,
        "sweep_ms": round(sweep_ms, 3), "baseline_ms": round(baseline_ms, 3),
        "baseline": "scipy.signal.fftconvolve of the TX stream with each sector's CIR",
        "ratio": round(baseline_ms / sweep_ms, 2),
        "sim_msps": round(N_SECTORS * dwell / sweep_ms / 1e3, 1),
        "realtime_factor": round(radio.dwell_s * N_SECTORS * 1e3 / sweep_ms, 3),
        "cpu": cpu, "repeats": args.repeats,
    }
