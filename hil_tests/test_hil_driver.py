"""The driver stack end to end: Node over pyusb and pyserial, on the simulated node with the
channel simulator behind it (default) or on real hardware (``--radio``/``--switch``).

Device-agnostic tests use ``device_pair`` and say something about the hardware path; tests
that need ground truth or fault injection use ``sim_node`` and skip on hardware.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sectormap.dsp.sequences import zadoff_chu
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import CaptureFlags, RadioConfig
from sectormap.firmware_iface.devices import probe
from sectormap.firmware_iface.node import Node

pytestmark = pytest.mark.usefixtures("time_bound")

RADIO = RadioConfig()  # N = 1024, M = 64, one discarded period: the real defaults
POWER_AGREEMENT_DB = 0.2  # host average vs on-device accumulation of the same channel
SHAPE_AGREEMENT = 0.99  # their normalised cross-correlation (1 = the same waveform)
NOISE_AGREEMENT_DB = 0.5  # residual vs kTBF noise after removing the simulated channel


def open_node(radio_args: str, switch_url: str, **kwargs) -> Node:
    node = Node.open(1, radio_args, switch_url, **kwargs)
    node.configure(RADIO, zadoff_chu(RADIO.sequence_length))
    return node


def to_complex(samples: np.ndarray) -> np.ndarray:
    return samples[:, 0].astype(np.float64) + 1j * samples[:, 1].astype(np.float64)


def normalised_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """|<a, b>| / (|a| |b|) of two complex waveforms ``[n]``: 1 when one is a scaled copy
    of the other, whatever their power."""
    return float(abs(np.vdot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))


def power_db(x: np.ndarray) -> float:
    return 10 * math.log10(float(np.mean(np.abs(x) ** 2)))


def test_probe_lists_the_device_with_serial_and_api_version(device_pair, hardware):
    infos = probe(sim=hardware is None)
    assert infos, "no transceiver found"
    assert all(info.serial and info.api_version for info in infos)
    assert any(info.compatible for info in infos)


def test_raw_sweep_delivers_eight_good_tagged_dwells_in_time_order(device_pair):
    with open_node(*device_pair) as node:
        caps = node.sweep()
    assert [c.sector for c in caps] == list(range(k.N_SECTORS))
    assert all(c.good and not c.flags & CaptureFlags.CLIPPED for c in caps)
    assert all(c.samples.shape == (RADIO.dwell_samples, 2) for c in caps)
    offsets = [c.sample_offset for c in caps]
    assert offsets == sorted(offsets) and len(set(offsets)) == len(offsets)
    # dwells cannot overlap: consecutive starts are at least one dwell apart
    assert min(np.diff(offsets)) >= RADIO.dwell_samples


def test_on_device_accumulation_matches_host_averaging(device_pair):
    with open_node(*device_pair) as node:
        raw = node.sweep()
        node.fmt = "ci32"
        acc = node.sweep()
    n, d, m = RADIO.sequence_length, RADIO.discard_periods, RADIO.periods
    for r, a in zip(raw, acc, strict=True):
        host_avg = to_complex(r.samples)[d * n:].reshape(m, n).mean(axis=0)
        device_avg = to_complex(a.samples) / m
        assert a.format == "ci32" and a.samples.shape == (n, 2)
        assert abs(power_db(host_avg) - power_db(device_avg)) < POWER_AGREEMENT_DB
        assert normalised_correlation(host_avg, device_avg) > SHAPE_AGREEMENT, r.sector


def test_each_capture_holds_the_channel_of_its_tagged_sector_plus_thermal_noise(sim_node):
    with open_node(sim_node.radio_args, sim_node.switch_url, fmt="ci32") as node:
        caps = node.sweep()
    sim = sim_node.firmware.synthesiser.simulator(sim_node.firmware.radio)
    tx = sim_node.firmware.tx_period
    noise_var = RADIO.periods * (sim.noise_power_mw * sim.adc_scale ** 2
                                 / 10 ** (RADIO.tx_power_dbm / 10) + 2 / 12)
    for cap in caps:
        measured = to_complex(cap.samples)
        residuals = []
        for sector in range(k.N_SECTORS):
            expected = RADIO.periods * sim.rx_period(tx, sector, cap.sample_offset)
            residuals.append(float(np.mean(np.abs(measured - expected) ** 2)))
        assert int(np.argmin(residuals)) == cap.sector
        assert abs(10 * math.log10(residuals[cap.sector] / noise_var)) < NOISE_AGREEMENT_DB


FAULTS = [
    ("control_timeout", dict(request="CAPTURE_TRIGGER", after=2)),
    ("stall", dict(request="CAPTURE_ARM", after=1, errno=16)),
    ("bulk_timeout", dict(after=3)),
    ("short_read", dict(after=2)),
    ("crc_error", dict(after=4)),
    ("sequence_gap", dict(after=5)),
    ("overflow", dict(after=6)),
    ("unplug", dict(request="CAPTURE_TRIGGER", after=4, replug_after_s=0.1)),
    ("bulk_unplug", dict(after=3, replug_after_s=0.05)),
    ("switch_no_reply", dict(command="set", after=2)),
    ("switch_garbage", dict(command="query", after=5)),
    ("switch_wrong_state", dict(command="set", after=3)),
]


@pytest.mark.parametrize("fmt", ["ci16", "ci32"])
@pytest.mark.parametrize("kind, kwargs", FAULTS, ids=[f[0] for f in FAULTS])
def test_injected_fault_ends_in_a_recovered_truthful_sweep(sim_node, kind, kwargs, fmt):
    fault = sim_node.faults.add(kind, **kwargs)
    with open_node(sim_node.radio_args, sim_node.switch_url, fmt=fmt,
                   capture_timeout_s=0.3, control_timeout_s=0.2) as node:
        caps = node.sweep()
        counters = node.all_counters()
    assert fault.fired == 1
    assert [c.sector for c in caps] == list(range(k.N_SECTORS))
    assert all(c.good for c in caps)
    faults_seen = sum(v for key, v in counters.items() if key in (
        "node.retries", "node.pipeline_fallbacks", "switch.retries", "switch.timeouts",
        "switch.garbage", "switch.mismatches"))
    assert faults_seen >= 1  # the fault was counted, not hidden
    if fmt == "ci32":  # and every capture really is its tagged sector's channel
        sim = sim_node.firmware.synthesiser.simulator(sim_node.firmware.radio)
        tx = sim_node.firmware.tx_period
        for cap in caps:
            measured = to_complex(cap.samples)
            errs = [np.mean(np.abs(measured - RADIO.periods * sim.rx_period(
                tx, s, cap.sample_offset)) ** 2) for s in range(k.N_SECTORS)]
            assert int(np.argmin(errs)) == cap.sector


@pytest.mark.hardware
def test_hardware_switch_reports_model_and_serial(hardware):
    from sectormap.firmware_iface.switch import SectorSwitch
    with SectorSwitch.open(hardware[1]) as sw:
        assert sw.model() and sw.serial_number()


def test_both_nodes_of_a_pair_sweep_concurrently_each_with_its_own_channel(hardware):
    if hardware is not None:
        pytest.skip("needs the simulator (ground truth of both nodes)")
    import threading

    from sectormap.firmware_iface.sim import testbed
    sims = [testbed.create_node(scenario="paper-room", pair=0, node=i, serial=f"HILP0{i}",
                                name=f"hilp{i}", replace=True) for i in (1, 2)]
    sims[1].faults.add("crc_error", after=1)  # a fault on node 2 only
    results: dict[int, tuple] = {}

    def sweep(sim) -> None:
        with open_node(sim.radio_args, sim.switch_url, fmt="ci32") as node:
            results[sim.node] = (node.sweep(), node.all_counters())

    threads = [threading.Thread(target=sweep, args=(s,), daemon=True) for s in sims]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    try:
        assert sorted(results) == [1, 2]
        for sim in sims:
            caps, counters = results[sim.node]
            channel = sim.firmware.synthesiser.simulator(sim.firmware.radio)
            for cap in caps:
                assert cap.good
                own = np.mean(np.abs(to_complex(cap.samples) - RADIO.periods * channel.rx_period(
                    sim.firmware.tx_period, cap.sector, cap.sample_offset)) ** 2)
                other_sim = sims[2 - sim.node].firmware
                other = other_sim.synthesiser.simulator(other_sim.radio)
                foreign = np.mean(np.abs(to_complex(cap.samples) - RADIO.periods * other.rx_period(
                    sim.firmware.tx_period, cap.sector, cap.sample_offset)) ** 2)
                assert own < foreign  # node 1's samples are node 1's room, not node 2's
        assert results[2][1]["usb.crc_errors"] == 1 and results[1][1]["usb.crc_errors"] == 0
    finally:
        for sim in sims:
            testbed.remove_node(sim.name)
