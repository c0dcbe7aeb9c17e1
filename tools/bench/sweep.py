"""Sweeps per second of one node against the simulated devices (real pyusb and pyserial paths).

A simulated node (channel simulator, pyusb backend with air time and a ~350 MB/s USB 3
bus, ``sp8tsim://`` switch with a 115200 Bd line model) is swept with the default radio
(N = 1024, M = 64, one discarded period) in raw (``ci16``) and on-device accumulated
(``ci32``) mode. Reported: sweeps per second and USB bytes per sweep of each mode, and as
in-run baselines the best a driver without overlap could do (air time + bus time + serial
line time of set and read-back, one after the other, with zero host and simulator cost)
and the time the channel simulator alone needs to synthesise the sweep.
``--both-nodes`` adds the per-node rate with both nodes of the pair sweeping at once.
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

from sectormap.dsp.sequences import zadoff_chu
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.node import VERIFY_MODES, Node
from sectormap.firmware_iface.sim import testbed
from sectormap.firmware_iface.sim.usb_device import USB3_BULK_RATE_BYTES_S
from sectormap.tools.session.config import positive_int

TARGET_SWEEPS_PER_S = 20.0  # issue 4: at least 20 sweeps/s per node
SET_BYTES = len(p.SWITCH_SET.format(port=1)) + 2 + len(p.SWITCH_ACK) + 2
QUERY_BYTES = len(p.SWITCH_QUERY) + 2 + 1 + 2
BENCH_THREAD_TIMEOUT_S = 300.0
BENCH_THREAD_PREFIX = "bench-sweep-node"  # name of the per-node threads of --both-nodes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper-room", help="simulated scenario")
    parser.add_argument("--sweeps", type=positive_int, default=30,
                        help="timed sweeps per mode")
    parser.add_argument("--periods", type=positive_int, default=k.DEFAULT_PERIODS, help="M")
    parser.add_argument("--length", type=positive_int, default=k.DEFAULT_SEQUENCE_LENGTH,
                        help="N")
    parser.add_argument("--baud", type=int, default=p.SWITCH_BAUDRATE,
                        help="switch line rate modelled (0: no line model)")
    parser.add_argument("--verify", choices=VERIFY_MODES, default="during",
                        help="switch read-back mode")
    parser.add_argument("--both-nodes", action="store_true",
                        help="also sweep both nodes of the pair at once (one thread each)")


def _switch_url(sim, args: argparse.Namespace) -> str:
    return sim.switch_url + ("" if args.baud else "?line=0")


def _time_mode(node: Node, fmt: str, sweeps: int) -> tuple[float, float, int]:
    node.fmt = fmt
    node.sweep()  # warm-up: caches, first frames
    before = node.transceiver.counters["bytes"]
    times = []
    t_all = time.perf_counter()
    for _ in range(sweeps):
        t0 = time.perf_counter()
        caps = node.sweep()
        times.append(time.perf_counter() - t0)
        if not all(c.good for c in caps):
            raise RuntimeError(f"bench sweep produced bad captures: {[c.flags for c in caps]}")
    total = time.perf_counter() - t_all
    per_sweep_bytes = (node.transceiver.counters["bytes"] - before) // sweeps
    return sweeps / total, statistics.median(times), per_sweep_bytes


def concurrent_rate(args: argparse.Namespace, radio: RadioConfig, fmt: str) -> float:
    """Sweeps per second per node with both simulated nodes sweeping in parallel threads.

    The nodes are closed only after both threads have ended; an exception in a thread is
    re-raised here, and a thread still running after :data:`BENCH_THREAD_TIMEOUT_S` is an
    error (its node is then left open rather than closed under it).
    """
    nodes: list[Node] = []
    rates: dict[int, float] = {}
    failures: dict[int, BaseException] = {}

    def sweep_many(node: Node) -> None:
        try:
            t0 = time.perf_counter()
            for _ in range(args.sweeps):
                node.sweep()
            rates[node.node_id] = args.sweeps / (time.perf_counter() - t0)
        except BaseException as exc:  # re-raised in the main thread below
            failures[node.node_id] = exc

    threads: list[threading.Thread] = []
    try:
        for node_id in (1, 2):
            sim = testbed.create_node(scenario=args.scenario, node=node_id,
                                      serial=f"BENCH0{node_id}", name=f"bench{node_id}",
                                      switch_baudrate=args.baud or None, replace=True)
            node = Node.open(node_id, sim.radio_args, _switch_url(sim, args),
                             verify=args.verify, fmt=fmt,
                             baudrate=args.baud or p.SWITCH_BAUDRATE)
            nodes.append(node)
            node.configure(radio, zadoff_chu(args.length))
            node.sweep()
        threads = [threading.Thread(target=sweep_many, args=(n,), daemon=True,
                                    name=f"{BENCH_THREAD_PREFIX}{n.node_id}") for n in nodes]
        for t in threads:
            t.start()
        deadline = time.monotonic() + BENCH_THREAD_TIMEOUT_S
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        if any(t.is_alive() for t in threads):
            raise RuntimeError(f"concurrent sweeps did not finish within "
                               f"{BENCH_THREAD_TIMEOUT_S} s")
        for node_id, exc in sorted(failures.items()):
            raise RuntimeError(f"node {node_id} failed while sweeping concurrently: "
                               f"{exc}") from exc
    finally:
        if not any(t.is_alive() for t in threads):
            for node in nodes:
                node.close()
        for node_id in (1, 2):
            testbed.remove_node(f"bench{node_id}")
    return min(rates.values())


def run(args: argparse.Namespace) -> dict:
    radio = RadioConfig(sequence_length=args.length, periods=args.periods)
    sim = testbed.create_node(scenario=args.scenario, serial="BENCH01", name="bench",
                              switch_baudrate=args.baud or None, replace=True)
    node = Node.open(1, sim.radio_args, _switch_url(sim, args), verify=args.verify,
                     baudrate=args.baud or p.SWITCH_BAUDRATE)
    try:
        seq = zadoff_chu(args.length)
        node.configure(radio, seq)
        raw_rate, raw_median, raw_bytes = _time_mode(node, "ci16", args.sweeps)
        acc_rate, acc_median, acc_bytes = _time_mode(node, "ci32", args.sweeps)
        counters = {key: v for key, v in node.all_counters().items() if v and (
            "sweeps" not in key and "captures" not in key and "frames" not in key
            and "bytes" not in key and "commands" not in key and "sets" not in key
            and "resyncs" not in key)}  # only the fault counters, which should all be 0
        # in-run baselines: wire time alone, and synthesis alone
        line_s = 0.0
        if args.baud:
            per_sector = SET_BYTES + (QUERY_BYTES if args.verify != "none" else 0)
            line_s = k.N_SECTORS * per_sector * 10 / args.baud
        air_s = k.N_SECTORS * radio.dwell_s
        synth = sim.firmware.synthesiser
        tx = sim.firmware.tx_period
        t0 = time.perf_counter()
        reps = 5
        for rep in range(reps):
            for sector in range(k.N_SECTORS):
                synth(radio, tx, sector, radio.periods + radio.discard_periods, rep * 10**6)
        synth_s = (time.perf_counter() - t0) / reps
    finally:
        node.close()
        testbed.remove_node("bench")
    both = {}
    if args.both_nodes:
        both = {"sweeps_per_s_per_node_both_raw": round(concurrent_rate(args, radio, "ci16"), 2),
                "sweeps_per_s_per_node_both_accumulated":
                    round(concurrent_rate(args, radio, "ci32"), 2)}
    wire_raw_s = air_s + line_s + raw_bytes / USB3_BULK_RATE_BYTES_S
    wire_acc_s = air_s + line_s + acc_bytes / USB3_BULK_RATE_BYTES_S
    return {
        "sweeps_per_s": round(raw_rate, 2),
        "sweeps_per_s_raw": round(raw_rate, 2),
        "sweeps_per_s_accumulated": round(acc_rate, 2),
        "median_sweep_ms_raw": round(raw_median * 1e3, 2),
        "median_sweep_ms_accumulated": round(acc_median * 1e3, 2),
        "usb_bytes_per_sweep_raw": raw_bytes,
        "usb_bytes_per_sweep_accumulated": acc_bytes,
        "usb_traffic_ratio": round(raw_bytes / acc_bytes, 1),
        "usb_mb_per_s_raw": round(raw_bytes * raw_rate / 1e6, 1),
        "baseline_serial_no_overlap_sweeps_per_s_raw": round(1 / wire_raw_s, 1),
        "baseline_serial_no_overlap_sweeps_per_s_accumulated": round(1 / wire_acc_s, 1),
        "baseline_synthesis_ms_per_sweep": round(synth_s * 1e3, 2),
        "serial_line_ms_per_sweep": round(line_s * 1e3, 2),
        "air_time_ms_per_sweep": round(air_s * 1e3, 2),
        "target_sweeps_per_s": TARGET_SWEEPS_PER_S,
        "meets_target": bool(min(raw_rate, acc_rate) >= TARGET_SWEEPS_PER_S),
        **both,
        "fault_counters": counters,
        "config": {"N": args.length, "M": args.periods, "sweeps": args.sweeps,
                   "scenario": args.scenario, "switch_baud": args.baud,
                   "verify": args.verify},
    }
