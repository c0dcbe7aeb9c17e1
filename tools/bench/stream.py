"""Map rate and latency through two node agents, fusion and a subscriber, each its own process.

Starts ``sectormap agent --node 1`` and ``--node 2`` (simulated sweep source) and
``sectormap fusion`` as subprocesses on ephemeral 127.0.0.1 ports, subscribes to the map
stream from this process and measures, over ``--duration`` seconds:

* ``map_rate_hz``: map updates decoded per second by the subscriber;
* ``latency_ms_p50`` / ``latency_ms_p99``: from the wall-clock time of the last sample of
  the newest sweep a map used (``source_wall_s`` in its body) to the moment this
  subscriber had decoded that map;
* gaps and missing updates the subscriber saw.

Targets: ``map_rate_hz`` >= 10 and ``latency_ms_p99`` < 50 on a 2-core machine, with the
fusion's default estimator. The in-run baseline (``--baseline``, default ``live``: the
paper's method, the cheapest live estimator) runs the same pipeline first; its figures are
under ``baseline`` and the ratios of the two as ``ratio_map_rate`` and
``ratio_latency_p50`` / ``ratio_latency_p99`` (estimator / baseline).

``--unknown-heading`` (``--source sim``): the simulated nodes turned to
:data:`UNKNOWN_HEADING_HEADINGS_DEG` and node 1's heading unknown to the estimator (the
agents publish node 2's pose relative to node 1; the fusion finds the room's orientation).
The baseline is then the same estimator on the same turned nodes with the headings known
(the paper's method takes only wall-aligned ones), so the ratios are the cost of finding
the heading. ``estimator_counters`` (the fusion's last heartbeat) says how many full
solves (``heading_searches`` over the whole period, ``heading_refits`` from the current
heading, ``heading_holds`` at a settled heading) the run had.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import selectors
import subprocess
import sys
import time

import numpy as np

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.session.estimators import DEFAULT_FUSION_ESTIMATOR, ESTIMATORS
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import StreamClient

log = logging.getLogger(__name__)

EPHEMERAL = "tcp://127.0.0.1:*"
START_TIMEOUT_S = 20.0  # interpreter start and imports of three processes on a busy machine
MAP_RATE_TARGET_HZ = 10.0
# A simulated sweep costs ~20 ms of synthesis and ~17 ms of DSP CPU; two agents at 10 Hz
# taking turns (half a period apart) leave the fusion a free core, so latency is not
# queueing.
DEFAULT_SIM_SWEEP_RATE_HZ = 10.0
DEFAULT_SYNTHETIC_SWEEP_RATE_HZ = 20.0
LATENCY_P99_TARGET_MS = 50.0
BASELINE_ESTIMATOR = "live"  # the paper's method, live: the cheapest estimator
BASELINE_FIELDS = ("map_rate_hz", "latency_ms_p50", "latency_ms_p99", "latency_ms_max",
                   "maps", "fusion_ms_p50", "fusion_ms_p99", "agent_ms_p50", "agent_ms_p99",
                   "estimator_counters")
# --unknown-heading: the simulated nodes' headings (room frame, deg; node 1's, node 2's)
UNKNOWN_HEADING_HEADINGS_DEG = (37.0, 200.0)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, metavar="S",
                   help="measurement time in seconds (default 10)")
    p.add_argument("--sweep-rate-hz", type=float, default=None,
                   help="at most this many sweeps per second per agent (default: "
                        f"{DEFAULT_SIM_SWEEP_RATE_HZ:g} with --source sim, "
                        f"{DEFAULT_SYNTHETIC_SWEEP_RATE_HZ:g} with synthetic)")
    p.add_argument("--source", default="sim", choices=("sim", "synthetic"),
                   help="agents' sweep source: sim (simulated node through driver layer "
                        "and DSP, default) or synthetic (geometric echoes, no DSP)")
    p.add_argument("--estimator", default=DEFAULT_FUSION_ESTIMATOR, choices=tuple(ESTIMATORS),
                   help=f"fusion estimator (default {DEFAULT_FUSION_ESTIMATOR})")
    p.add_argument("--warmup", type=float, default=1.0, metavar="S",
                   help="seconds ignored after the first map (default 1)")
    p.add_argument("--baseline", default=BASELINE_ESTIMATOR,
                   choices=(*ESTIMATORS, "none"),
                   help=f"fusion estimator of the in-run baseline, measured first "
                        f"(default {BASELINE_ESTIMATOR}; none: no baseline; with "
                        f"--unknown-heading: the estimator with the headings known)")
    p.add_argument("--unknown-heading", action="store_true",
                   help="--source sim: the nodes turned to "
                        f"{UNKNOWN_HEADING_HEADINGS_DEG[0]:g}° and "
                        f"{UNKNOWN_HEADING_HEADINGS_DEG[1]:g}°, node 1's heading unknown to "
                        "the estimator (it finds the room's orientation)")


def _spawn(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sectormap.tools.cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _read_ready(proc: subprocess.Popen, what: str, timeout_s: float) -> dict:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise StreamError(f"{what} exited with {proc.returncode}: "
                              f"{proc.stderr.read()[-2000:]}")
        if sel.select(timeout=0.2):
            line = proc.stdout.readline()
            if line.strip().startswith("{"):
                msg = json.loads(line)
                if msg.get("event") == "ready":
                    return msg
    raise StreamError(f"{what} did not report ready within {timeout_s} s") \
        from TimeoutError(timeout_s)


def _stop(procs: list[subprocess.Popen]) -> dict[str, int | None]:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    codes = {}
    for i, p in enumerate(procs):
        try:
            p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5.0)
        codes[str(i)] = p.returncode
    return codes


def run(args: argparse.Namespace) -> dict:
    if args.sweep_rate_hz is None:
        args.sweep_rate_hz = (DEFAULT_SIM_SWEEP_RATE_HZ if args.source == "sim"
                              else DEFAULT_SYNTHETIC_SWEEP_RATE_HZ)
    unknown = bool(getattr(args, "unknown_heading", False))
    if unknown and args.source != "sim":
        raise ConfigError("--unknown-heading turns the simulated nodes (--source sim)",
                          key="--unknown-heading", value=args.source)
    headings = UNKNOWN_HEADING_HEADINGS_DEG if unknown else None
    baseline = None
    if unknown and args.baseline != "none":  # the same, with the headings known
        base = _run_pipeline(args, args.estimator, headings=headings, known_headings=True)
        baseline = {"estimator": base["estimator"], "headings_known": True,
                    **{name: base[name] for name in BASELINE_FIELDS},
                    "load_avg_1m": base["load_avg_1m"]}
    elif args.baseline != "none" and args.baseline != args.estimator:
        base = _run_pipeline(args, args.baseline)
        baseline = {"estimator": base["estimator"],
                    **{name: base[name] for name in BASELINE_FIELDS},
                    "load_avg_1m": base["load_avg_1m"]}
    result = _run_pipeline(args, args.estimator, headings=headings)
    last = {"room_axis_deg_last": result.pop("room_axis_deg_last"),
            "heading_sigma_deg_last": result.pop("heading_sigma_deg_last")}
    if unknown:  # what the last map found
        result["unknown_heading"] = {"headings_deg": list(headings), **last}
    if baseline is not None:
        result["baseline"] = baseline
        result["ratio_map_rate"] = _ratio(result["map_rate_hz"], baseline["map_rate_hz"])
        for q in ("p50", "p99"):
            result[f"ratio_latency_{q}"] = _ratio(result[f"latency_ms_{q}"],
                                                  baseline[f"latency_ms_{q}"])
    return result


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 2) if b and math.isfinite(a) and math.isfinite(b) else None


def _run_pipeline(args: argparse.Namespace, estimator: str, *,
                  headings: tuple[float, float] | None = None,
                  known_headings: bool = False) -> dict:
    """Two agents, a fusion running ``estimator`` and this subscriber: the figures.
    ``headings``: the simulated nodes turned (node 1's heading unknown to the estimator
    unless ``known_headings``)."""
    load_start = os.getloadavg()[0]
    procs: list[subprocess.Popen] = []
    turned = [] if headings is None else \
        ["--headings", f"{headings[0]!r},{headings[1]!r}",
         *(["--known-headings"] if known_headings else [])]
    try:
        agents = []
        for node in (1, 2):
            p = _spawn(["agent", "--node", str(node), "--source", args.source,
                        "--sweep-rate-hz", str(args.sweep_rate_hz), "--seed", str(node),
                        "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, *turned])
            procs.append(p)
        for node, p in zip((1, 2), procs, strict=True):
            agents.append(_read_ready(p, f"agent {node}", START_TIMEOUT_S))
        fusion_argv = ["fusion", "--pub", EPHEMERAL, "--snapshot", EPHEMERAL,
                       "--estimator", estimator]
        for a in agents:
            fusion_argv += ["--agent", f"{a['pub']},{a['snapshot']}"]
        procs.append(_spawn(fusion_argv))
        fusion = _read_ready(procs[-1], "fusion", START_TIMEOUT_S)
        client = StreamClient(fusion["pub"], fusion["snapshot"],
                              topics=(s.TOPIC_MAP, s.TOPIC_HEARTBEAT))
        try:
            client.sync(START_TIMEOUT_S)
            result = _measure(client, args)
        finally:
            client.close()
    finally:
        codes = _stop(procs)
    # the machine's 1-minute load average before and after (the bench itself adds ~1)
    result["load_avg_1m"] = [round(load_start, 2), round(os.getloadavg()[0], 2)]
    result["estimator"] = fusion.get("estimator")
    result["source"] = args.source
    result["exit_codes"] = codes
    return result


def _measure(client: StreamClient, args: argparse.Namespace) -> dict:
    latencies_ms: list[float] = []
    stages: dict[str, list[float]] = {"agent": [], "fusion": [], "delivery": []}
    first_map_deadline = time.monotonic() + START_TIMEOUT_S
    t_start = t_end = None
    n_maps = 0
    missing_before = 0
    last_map: dict = {}
    while t_end is None or time.monotonic() < t_end:
        if t_end is None and time.monotonic() > first_map_deadline:
            raise StreamError(f"no map from fusion within {START_TIMEOUT_S} s") \
                from TimeoutError(START_TIMEOUT_S)
        ev = client.recv(0.2)
        if ev is None or ev.kind != "update" or ev.message.topic != s.TOPIC_MAP:
            continue
        last_map = ev.message.body
        decoded_wall_s = time.time()
        if t_start is None:
            t_start = time.monotonic() + args.warmup
            t_end = t_start + args.duration
        if time.monotonic() < t_start:
            missing_before = client.counters["missing_map"]
            continue
        n_maps += 1
        body = ev.message.body
        src, pub = body.get("source_wall_s"), body.get("source_published_wall_s")
        if isinstance(src, float):
            latencies_ms.append((decoded_wall_s - src) * 1e3)
        if isinstance(src, float) and isinstance(pub, float):
            stages["agent"].append((pub - src) * 1e3)
            stages["fusion"].append((ev.message.t_wall_s - pub) * 1e3)
            stages["delivery"].append((decoded_wall_s - ev.message.t_wall_s) * 1e3)
    beat = client.last_heartbeat  # its counters: the fusion's estimator's among them
    counters = beat.body.get("counters", {}).get("estimator") if beat is not None else None
    elapsed_s = args.duration
    lat = np.array(latencies_ms) if latencies_ms else np.array([np.nan])
    rate = n_maps / elapsed_s
    p99 = float(np.percentile(lat, 99))
    return {
        "map_rate_hz": round(rate, 2),
        "latency_ms_p50": round(float(np.percentile(lat, 50)), 3),
        "latency_ms_p99": round(p99, 3),
        "latency_ms_max": round(float(np.max(lat)), 3),
        "maps": n_maps,
        "duration_s": elapsed_s,
        "sweep_rate_hz_per_agent": args.sweep_rate_hz,
        "map_updates_missing": client.counters["missing_map"] - missing_before,
        "meets_targets": bool(rate >= MAP_RATE_TARGET_HZ and p99 < LATENCY_P99_TARGET_MS),
        "estimator_counters": counters if isinstance(counters, dict) else {},  # at its last
        #   heartbeat
        "room_axis_deg_last": last_map.get("room_axis_deg"),
        "heading_sigma_deg_last": last_map.get("heading_sigma_deg"),
        # where the latency goes (p50 and p99 of each stage, ms): sweep end -> echoes
        # published by the agent (its DSP), -> map published by fusion (transport +
        # estimator), -> decoded here
        **{f"{name}_ms_p50": round(float(np.median(v)), 3) if v else None
           for name, v in stages.items()},
        **{f"{name}_ms_p99": round(float(np.percentile(v, 99)), 3) if v else None
           for name, v in stages.items()},
    }
