"""``bench sweep --both-nodes``: its threads end before the nodes close, and their errors
are not lost."""

from __future__ import annotations

import argparse
import threading

import pytest

from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.errors import DeviceTimeoutError
from sectormap.firmware_iface.node import Node
from sectormap.tools.bench import sweep as bench_sweep

TIME_BOUND_S = 30  # tests/conftest.py time_bound
pytestmark = pytest.mark.usefixtures("sim_bench")  # tests/conftest.py

ARGS = argparse.Namespace(scenario="noise", sweeps=3, periods=2, length=256, baud=0,
                          verify="during")
RADIO = RadioConfig(sequence_length=ARGS.length, periods=ARGS.periods)


def test_concurrent_rate_of_two_noise_nodes_is_positive():
    assert bench_sweep.concurrent_rate(ARGS, RADIO, "ci32") > 0


def test_a_sweep_failing_in_a_bench_thread_is_raised_and_nodes_close_after_the_threads(
        monkeypatch):
    real_sweep = Node.sweep
    closed_while_sweeping: list[bool] = []
    sweeping = threading.Event()

    def sweep(self):
        if threading.current_thread() is threading.main_thread():
            return real_sweep(self)  # the warm-up sweep
        sweeping.set()
        if self.node_id == 2:
            raise DeviceTimeoutError("node 2 lost its transceiver", device="bench2")
        return real_sweep(self)

    real_close = Node.close

    def close(self):
        closed_while_sweeping.append(any(
            t.name.startswith(bench_sweep.BENCH_THREAD_PREFIX) and t.is_alive()
            for t in threading.enumerate()))
        real_close(self)
    monkeypatch.setattr(Node, "sweep", sweep)
    monkeypatch.setattr(Node, "close", close)
    with pytest.raises(RuntimeError, match="node 2 failed while sweeping concurrently: "
                                           "node 2 lost its transceiver"):
        bench_sweep.concurrent_rate(ARGS, RADIO, "ci16")
    assert sweeping.is_set()
    assert closed_while_sweeping == [False, False]  # both closed, after the threads ended
