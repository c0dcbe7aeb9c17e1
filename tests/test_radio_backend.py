"""A radio backend added through the radio interface alone (firmware_iface/radio.py): a
radio written here, on the simulator's signal synthesis and without the USB transceiver,
runs a session, a recording and its replay with no other change (as a SoapySDR or UHD
backend would)."""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter

import numpy as np
import pytest

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import CaptureFlags, ConfigError, RadioConfig
from sectormap.firmware_iface.radio import (
    Radio,
    RawCapture,
    open_radio,
    radio_kinds,
    register_radio,
)
from sectormap.firmware_iface.sim import testbed
from sectormap.tools.cli import main
from sectormap.tools.record.reader import RecordingReader

pytestmark = pytest.mark.usefixtures("sim_bench", "compiled_detector")  # conftest.py
TIME_BOUND_S = 600  # a hang guard: calibration and a few sweeps on a loaded machine
KIND = "synthradio"
CARRIER_STEP_HZ = 3.0  # this radio's synthesiser coerces the carrier 3 Hz up
SEQUENCE_PEAK = 16384  # I/Q codes of the uploaded sequence's peak (6 dB below full scale)


class SynthRadio(Radio):
    """A radio backend written against :class:`Radio` only. Its RF front end is the
    simulated node's channel synthesiser; its receive path goes through the node's
    simulated switch, whose selected port decides the sector the samples come from."""

    def __init__(self, args: str, **options: float) -> None:
        params = dict(kv.split("=", 1) for kv in args.split(":", 1)[1].split(",") if kv)
        sim = testbed.get_node(params["node"])
        if sim is None:
            raise ConfigError(f"{args}: no simulated node {params['node']!r}")
        self._sim = sim
        self.counters: Counter[str] = Counter()
        self._radio: RadioConfig | None = None
        self._tx: np.ndarray | None = None
        self._armed: tuple[int, int, int, str] | None = None
        self._counter = 0  # the radio's own sample clock
        self._t0 = time.time()
        self._capture_id = 0
        self._start = 0

    @property
    def serial(self) -> str:
        return f"SYNTH-{self._sim.serial}"

    @property
    def radio(self) -> RadioConfig | None:
        return self._radio

    def configure(self, radio: RadioConfig) -> None:
        self._radio = dataclasses.replace(radio, carrier_hz=radio.carrier_hz + CARRIER_STEP_HZ)

    def upload_sequence(self, sequence: np.ndarray) -> None:
        seq = np.asarray(sequence, complex)
        peak = max(np.max(np.abs(seq.real)), np.max(np.abs(seq.imag)))
        self._tx = np.rint(seq * (SEQUENCE_PEAK / peak))

    def arm(self, sector: int, *, periods: int, discard: int = 1, fmt: str = "ci16") -> None:
        self._armed = (sector, periods, discard, fmt)

    def trigger(self) -> None:
        self._start = self._counter

    def read_capture(self, timeout_s: float | None = None) -> RawCapture:
        assert self._armed is not None and self._tx is not None and self._radio is not None
        sector, periods, discard, fmt = self._armed
        self._armed = None
        n = len(self._tx)
        on_port = self._sim.switch.selected_sector()
        iq, clipped = self._sim.firmware.synthesiser(self._radio, self._tx, on_port,
                                                     periods + discard, self._start)
        if fmt == "ci32":
            iq = iq[discard * n:].astype(np.int32).reshape(periods, n, 2).sum(axis=0)
        self._counter += (periods + discard) * n
        self._capture_id += 1
        rate = self._radio.sample_rate_hz
        return RawCapture(self._capture_id, sector, fmt, periods, discard, n, self._start,
                          rate, float(k.ADC_FULL_SCALE_CODE), self._t0 + self._counter / rate,
                          iq, CaptureFlags.CLIPPED if clipped else CaptureFlags.NONE)

    def abort_quietly(self) -> None:
        self._armed = None

    def reconnect(self, timeout_s: float) -> None:
        pass

    def close(self) -> None:
        pass


def test_a_radio_kind_registers_and_opens_through_the_interface():
    register_radio(KIND, SynthRadio)
    assert {"usb", "sim", KIND} <= set(radio_kinds())
    testbed.create_node(node=1)
    with open_radio(f"{KIND}:node=node1") as radio:
        assert isinstance(radio, SynthRadio)
    with pytest.raises(ConfigError, match="unknown radio kind 'nosuch'"):
        open_radio("nosuch:x=1")


def test_a_session_records_and_replays_on_a_radio_added_through_the_interface(tmp_path,
                                                                              capsys):
    register_radio(KIND, SynthRadio)
    sims = [testbed.create_node(node=n) for n in (1, 2)]
    truth = sims[0].firmware.synthesiser.simulator(RadioConfig()).truth
    poses = {nid: (x, y, h) for nid, x, y, h in truth.poses}
    rec = tmp_path / "rec"
    argv = ["survey", "--sweeps", "3", "--no-stream", "--quiet", "--json", "--record", str(rec)]
    for sim in sims:
        # calibrated as a user calibrates a radio: `sectormap calibrate` on the node
        cal = tmp_path / f"cal{sim.node}.json"
        assert main(["calibrate", "--out", str(cal), "--node", str(sim.node),
                     "--radio", f"{KIND}:node={sim.name}", "--switch", sim.switch_url]) == 0
        x, y, h = poses[sim.node]
        argv += ["--node", f"{sim.node} radio={KIND}:node={sim.name},switch={sim.switch_url},"
                           f"pose={x},{y},{h}", "--calibration", f"{sim.node}={cal}"]
    capsys.readouterr()
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    # the map is the simulated room (4.6 m x 7.5 m): every wall within a metre
    got = out["map"]["walls_m"]  # x_left, x_right, y_bottom, y_top
    assert np.allclose(got, truth.walls_node1_m, atol=1.0), (got, truth.walls_node1_m)
    reader = RecordingReader(rec)
    # the recording holds the settings the radio applied (its coerced carrier)
    assert reader.global_info["sectormap:radio"]["carrier_hz"] == \
        k.DEFAULT_CARRIER_HZ + CARRIER_STEP_HZ
    assert sum(1 for _ in reader.sweeps()) == 6
    assert main(["replay", str(rec), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["identical"] == replayed["compared"] == 6
