"""Captures → calibrated CIRs → echoes, against scipy.signal.correlate, on one core.

Synthesises sweeps of one node with the channel simulator (default: paper-room, pair 0,
node 1), measures a calibration on the same radio in free space (the scene's placements
with no propagation paths: leakage, noise and ADC only), then times

* ``dsp_msps``: int16 captures of one sweep (8 sectors × (1 + M) periods × N, the discarded
  period included) → 8 calibrated CIRs (:func:`sectormap.dsp.calibrated_cirs`), in input
  samples per second (median over the repeats; ``dsp_msps_best`` the fastest);
* ``baseline_msps``: the same captures through :func:`scipy.signal.correlate` of the full
  capture (kept periods) with one sequence period, then the periods averaged;
* ``echo_ms_per_sweep``: detection, sub-sample RTT and joint leakage re-fit of every echo
  of the 8 CIRs of one sweep (:func:`sectormap.dsp.detect_echoes`, median), by the default
  compiled detector; ``echo_ms_spectral`` the same sweeps through the spectral reference
  implementation of the same schedule (``DetectorConfig(compiled=False)``) in the same run,
  ``echo_speedup`` their ratio; ``echo_ms_separate_leakage`` the compiled detector with
  the leakage and the echoes near it fitted in turn instead of jointly
  (``DetectorConfig(joint_leakage=False)``, the detector before the joint fit), alternated
  with the default sweep by sweep, and ``echo_joint_cost`` the default's time over it.

The process is pinned to one CPU (``os.sched_setaffinity``) and every FFT runs with
``workers=1``; no BLAS call is on the timed path.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import time

import numpy as np
from scipy import signal

from sectormap.dsp import (
    DetectorConfig,
    SequenceSpec,
    calibrated_cirs,
    detect_echoes,
    measure_calibration,
)
from sectormap.firmware_iface.base import (
    ADC_FULL_SCALE_CODE,
    DEFAULT_SAMPLE_RATE_HZ,
    RadioConfig,
)
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.scene import load_scene


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper-room", help="scene name or file")
    parser.add_argument("--pair", type=int, default=0, help="pair placement index")
    parser.add_argument("--node", type=int, default=1, choices=(1, 2))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sweeps", type=int, default=4, help="distinct sweeps synthesised")
    parser.add_argument("--repeats", type=int, default=200,
                        help="timed sweeps for the DSP figures")
    parser.add_argument("--baseline-repeats", type=int, default=8,
                        help="timed sweeps for the scipy.signal.correlate baseline")
    parser.add_argument("--cpu", type=int, default=None,
                        help="CPU to pin to (default: the last one allowed)")
    parser.add_argument("--max-echoes", type=int, default=None,
                        help="echoes per sector at most (default: the detector's default)")
    parser.add_argument("--spectral-repeats", type=int, default=20,
                        help="timed sweeps for the spectral detector's figure")
    parser.add_argument("--no-clip-check", action="store_true",
                        help="trust the capture flags instead of scanning for clipped codes")


def run(args: argparse.Namespace) -> dict:


    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1] if args.cpu is None else args.cpu
    os.sched_setaffinity(0, {cpu})

    radio = RadioConfig()
    spec = SequenceSpec("zc", radio.sequence_length)
    tx = spec.generate()
    sim = ChannelSimulator(load_scene(args.scenario), radio=radio, pair=args.pair,
                           node=args.node, seed=args.seed)
    twin = sim.without_room()
    per = (radio.discard_periods + radio.periods) * radio.sequence_length
    cal = measure_calibration([twin.sweep_captures(tx, i, i * 8 * per)
                               for i in range(2)], spec, device=f"sim:node={args.node}",
                              system_gain=sim.adc_scale / ADC_FULL_SCALE_CODE)
    t_start = 10 * int(radio.sample_rate_hz)  # 10 s after the calibration: leakage drifted
    sweeps = [sim.sweep_captures(tx, 100 + i, t_start + i * 8 * per)
              for i in range(args.sweeps)]
    samples_per_sweep = sum(c.samples.shape[0] for c in sweeps[0])
    check = not args.no_clip_check

    for caps in sweeps:  # warm caches (correlator, leakage bases)
        calibrated_cirs(caps, spec, cal, check_clipping=check)
    cir_times = []
    for i in range(args.repeats):
        caps = sweeps[i % len(sweeps)]
        t0 = time.perf_counter()
        calibrated_cirs(caps, spec, cal, check_clipping=check)
        cir_times.append(time.perf_counter() - t0)

    sweeps_cal = [calibrated_cirs(caps, spec, cal, check_clipping=check) for caps in sweeps]
    pulse = sweeps_cal[0].correlator.pulse
    detector = (DetectorConfig() if args.max_echoes is None
                else DetectorConfig(max_echoes=args.max_echoes))
    separate = dataclasses.replace(detector, joint_leakage=False)
    echo_times = []
    separate_times = []
    n_echoes = []
    for i in range(max(10, args.repeats // 4)):
        cs = sweeps_cal[i % len(sweeps_cal)]
        t0 = time.perf_counter()
        found, _ = detect_echoes(cs.cir, pulse, config=detector, leakage=cs.leakage,
                                 spectrum=cs.spectrum)
        echo_times.append(time.perf_counter() - t0)
        n_echoes.append(sum(len(se.echoes) for se in found))
        t0 = time.perf_counter()
        detect_echoes(cs.cir, pulse, config=separate, leakage=cs.leakage,
                      spectrum=cs.spectrum)
        separate_times.append(time.perf_counter() - t0)

    spectral = dataclasses.replace(detector, compiled=False)
    spectral_times = []
    for i in range(args.spectral_repeats):
        cs = sweeps_cal[i % len(sweeps_cal)]
        t0 = time.perf_counter()
        detect_echoes(cs.cir, pulse, config=spectral, leakage=cs.leakage, spectrum=cs.spectrum)
        spectral_times.append(time.perf_counter() - t0)

    n = radio.sequence_length
    base_times = []
    for i in range(args.baseline_repeats):
        caps = sweeps[i % len(sweeps)]
        t0 = time.perf_counter()
        for c in caps:
            kept = c.samples[c.discard_periods * n:].astype(np.float64)
            y = (kept[:, 0] + 1j * kept[:, 1]) / c.full_scale
            full = signal.correlate(y, tx, mode="valid")  # lag k at index k, 0 … (M−1)·N
            cir = full[: (c.periods - 1) * n].reshape(c.periods - 1, n).mean(axis=0) / n
            del cir
        base_times.append(time.perf_counter() - t0)

    dsp_s = float(np.median(cir_times))
    echo_s = float(np.median(echo_times))
    spectral_s = float(np.median(spectral_times)) if spectral_times else math.nan
    base_s = float(np.median(base_times))
    dsp_msps = samples_per_sweep / dsp_s / 1e6
    baseline_msps = samples_per_sweep / base_s / 1e6
    return {
        "dsp_msps": round(dsp_msps, 1),
        "dsp_msps_best": round(samples_per_sweep / min(cir_times) / 1e6, 1),
        "baseline_msps": round(baseline_msps, 2),
        "ratio": round(dsp_msps / baseline_msps, 1),
        "realtime_factor": round(dsp_msps * 1e6 / DEFAULT_SAMPLE_RATE_HZ, 2),
        "echo_ms_per_sweep": round(echo_s * 1e3, 3),
        "echo_ms_per_sweep_best": round(min(echo_times) * 1e3, 3),
        "echo_ms_spectral": round(spectral_s * 1e3, 3),
        "echo_speedup": round(spectral_s / echo_s, 1),
        "echo_ms_separate_leakage": round(float(np.median(separate_times)) * 1e3, 3),
        "echo_joint_cost": round(echo_s / float(np.median(separate_times)), 2),
        "echoes_per_sweep": float(np.mean(n_echoes)),
        "cir_ms_per_sweep": round(dsp_s * 1e3, 3),
        "samples_per_sweep": samples_per_sweep,
        "clip_check": check, "max_echoes_per_sector": detector.max_echoes,
        "scenario": args.scenario, "pair": args.pair, "node": args.node,
        "repeats": args.repeats, "cpu": cpu, "load_avg_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(), "numpy": np.__version__,
    }
