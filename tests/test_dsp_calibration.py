"""Calibration on the channel simulator: leakage removal with drift, system delay and gain,
the calibration file, and refusal of a calibration made for something else."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from sectormap.dsp import (
    Calibration,
    EchoFlags,
    SequenceSpec,
    calibrated_cirs,
    load_calibration,
    measure_calibration,
    process_sweep,
)
from sectormap.dsp.errors import CalibrationError
from sectormap.firmware_iface.base import SPEED_OF_LIGHT_M_S as C
from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.paths import scene_from_paths

pytestmark = pytest.mark.usefixtures("compiled_detector")

RADIO = RadioConfig()
N = RADIO.sequence_length
DWELL = (RADIO.discard_periods + RADIO.periods) * N
SPEC = SequenceSpec("zc", N, 1)
TX = SPEC.generate()
WALL_M = 3.0
LATER = 10 * int(RADIO.sample_rate_hz)  # a sweep 10 s after the calibration


def one_wall_scene(gain: float, distance_m: float = WALL_M):
    """A paths file: node 1 sees one wall echo at ``distance_m`` straight ahead (sector 0)."""
    return scene_from_paths({
        "schema": "sectormap.paths/1", "name": "one-wall", "carrier_hz": RADIO.carrier_hz,
        "room": {"width_m": 10.0, "length_m": 10.0, "height_m": 3.0},
        "pairs": [{"nodes": [
            {"x_m": 5.0, "y_m": 5.0, "z_m": 1.5, "heading_deg": 0.0, "paths": [
                {"delay_s": 2 * distance_m / C, "gain_re": gain, "gain_im": 0.0,
                 "azimuth_deg": 0.0, "elevation_deg": 0.0, "order": 1, "kind": "wall"}]},
            {"x_m": 6.0, "y_m": 5.0, "z_m": 1.5, "paths": []}]}]})


@pytest.fixture(scope="module")
def wall_sim():
    """Sector 0's wall echo set 30 dB below sector 0's leakage (power, relative to TX)."""
    probe = ChannelSimulator(one_wall_scene(1e-3), radio=RADIO, seed=3)
    ratio = abs(probe.leakage_coupling[0]) ** 2 / abs(probe.path_gains[0, 0]) ** 2
    gain = 1e-3 * math.sqrt(ratio / 10 ** 3.0)
    return ChannelSimulator(one_wall_scene(gain), radio=RADIO, seed=3)


@pytest.fixture(scope="module")
def calibration(wall_sim):
    twin = wall_sim.without_room()
    sweeps = [twin.sweep_captures(TX, i, i * 8 * DWELL) for i in range(2)]
    return measure_calibration(sweeps, SPEC, device="sim:node=1",
                               system_gain=wall_sim.adc_scale / 32767.0)


@pytest.fixture(scope="module")
def later_sweep(wall_sim):
    return wall_sim.sweep_captures(TX, 7, LATER)


def test_premise_leakage_is_30_db_above_the_echo_and_has_drifted(wall_sim, later_sweep):
    leak_db = 20 * math.log10(abs(wall_sim.leakage_coupling[0]))
    echo_db = 20 * math.log10(abs(wall_sim.path_gains[0, 0]))
    assert leak_db - echo_db == pytest.approx(30.0, abs=0.01)
    g0 = wall_sim.leakage_gain(0, 0)
    g1 = wall_sim.leakage_gain(0, later_sweep[0].sample_offset)
    assert abs(np.angle(g1 / g0, deg=True)) > 5.0  # the template must be re-fitted


def test_loopback_calibration_measures_the_system_delay(calibration, wall_sim):
    assert calibration.system_delay_method == "loopback"
    assert abs(calibration.system_delay_s - wall_sim.system_delay_s) < 1e-12  # 0.15 mm
    for t in calibration.leakage:
        assert t.delays_s[0] == pytest.approx(wall_sim.leakage_delay_s, abs=1e-12)


def test_leakage_30_db_above_the_echo_is_removed_below_the_noise_floor(
        calibration, wall_sim, later_sweep):
    cir, echoes = process_sweep(later_sweep, SPEC, calibration)
    raw, _ = process_sweep(later_sweep, SPEC, None)
    region = np.r_[N - 8:N, 0:16]  # −80 ns … +150 ns around the leakage and the echo
    for row, sector in enumerate(cir.sectors):
        noise = cir.noise_power[row]
        ideal = wall_sim.ideal_cir(sector, N)
        residual = np.mean(np.abs(cir.taps[row, region] - ideal[region]) ** 2)
        # residual = noise + leakage residue: residue below the noise means < 2× noise
        assert 10 * np.log10(residual / noise) < 3.0, f"sector {sector}"
        assert 10 * np.log10(np.mean(np.abs(raw.taps[row, region]) ** 2) / noise) > 90.0
    wall = [e for e in echoes[0].echoes if abs(e.range_m - WALL_M) < 0.5]
    assert len(wall) == 1 and abs(wall[0].range_m - WALL_M) < 0.01
    assert all(abs(e.range_m) > 0.5 for se in echoes for e in se.echoes)  # no leakage echo


def test_system_gain_makes_taps_power_gain_relative_to_tx(calibration, wall_sim, later_sweep):
    _, echoes = process_sweep(later_sweep, SPEC, calibration)
    wall = max(echoes[0].echoes, key=lambda e: abs(e.amplitude))
    true_db = 20 * math.log10(abs(wall_sim.path_gains[0, 0]))
    assert 20 * math.log10(abs(wall.amplitude)) == pytest.approx(true_db, abs=0.05)
    assert echoes[0].noise_floor_db < true_db - 60.0


def test_known_reflector_calibration_matches_loopback(wall_sim):
    strong = ChannelSimulator(one_wall_scene(2e-3, 6.0), radio=RADIO, seed=3)  # 10 dB < leak
    sweeps = [strong.sweep_captures(TX, i, i * 8 * DWELL) for i in range(2)]
    cal = measure_calibration(sweeps, SPEC, reflector=(0, 2 * 6.0 / C))
    assert cal.system_delay_method == "reflector"
    assert abs(cal.system_delay_s - strong.system_delay_s) < 20e-12  # 3 mm


def test_calibration_file_round_trips_and_processes_identically(calibration, later_sweep,
                                                                tmp_path):
    path = tmp_path / "node1.cal.json"
    calibration.save(path)
    doc = json.loads(path.read_text())
    assert doc["schema"] == "sectormap.dsp.calibration" and doc["version"] == 2
    assert doc["sequence"] == SPEC.to_dict() and doc["gain_calibrated"] is True
    loaded = load_calibration(path)
    assert loaded.to_dict() == calibration.to_dict()
    a_cir, a_echoes = process_sweep(later_sweep, SPEC, calibration)
    b_cir, b_echoes = process_sweep(later_sweep, SPEC, loaded)
    assert np.array_equal(a_cir.taps, b_cir.taps) and a_echoes == b_echoes


def test_calibration_for_another_rate_sequence_or_device_is_refused(calibration,
                                                                    later_sweep):
    other_seq = SequenceSpec("zc", N, 3)
    with pytest.raises(CalibrationError) as err:
        process_sweep(later_sweep, other_seq, calibration)
    assert "'root': 1" in str(err.value) and "'root': 3" in str(err.value)
    slow = [dataclasses.replace(c, sample_rate_hz=50e6) for c in later_sweep]
    with pytest.raises(CalibrationError, match=r"1e\+08 Hz.*5e\+07 Hz"):
        calibrated_cirs(slow, SPEC, calibration)
    with pytest.raises(CalibrationError, match="sim:node=1.*usb:serial=XYZ"):
        calibration.check(device="usb:serial=XYZ")


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(version=3), "version 3"),
    (lambda d: d.update(schema="other"), "schema"),
    (lambda d: d.pop("system_delay_s"), "system_delay_s"),
    (lambda d: d.update(system_delay_s=float("nan")), "non-finite"),
    (lambda d: d["leakage"].append(dict(d["leakage"][0])), "twice"),
    (lambda d: d["sequence"].update(root=2), "root"),
])
def test_damaged_or_newer_calibration_file_is_refused(calibration, tmp_path, edit, match):
    d = calibration.to_dict()
    edit(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=match):
        load_calibration(path)


def test_unreadable_calibration_file_is_refused(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not JSON"):
        load_calibration(tmp_path / "x.json")


def test_capture_of_another_sequence_is_flagged_not_trusted(wall_sim, calibration):
    other = SequenceSpec("zc", N, 5).generate()
    caps = wall_sim.sweep_captures(other, 9, LATER)
    _, echoes = process_sweep(caps, SPEC, calibration)
    for se in echoes:
        assert se.flags & EchoFlags.LEAKAGE_MISFIT and se.flags & EchoFlags.BAD_CAPTURE
        assert all(e.flags & EchoFlags.BAD_CAPTURE for e in se.echoes)


def test_sector_without_template_is_refused(calibration, later_sweep):
    partial = dataclasses.replace(calibration, leakage=calibration.leakage[:4], _cache={})
    with pytest.raises(CalibrationError, match="sector 4"):
        process_sweep(later_sweep, SPEC, partial)


def test_calibration_without_captures_is_refused():
    with pytest.raises(CalibrationError):
        measure_calibration([], SPEC)
    assert isinstance(Calibration(device="", sample_rate_hz=1e8, sequence=SPEC).to_dict(), dict)


def test_reanchoring_one_sweeps_leakage_leaves_the_calibration_model_untouched(calibration):
    sectors = tuple(range(8))
    cached = calibration.leakage_model(sectors)
    before = [a.copy() for a in (cached.b1, cached.b2, cached.gram, cached.gram_flat,
                                 cached.gram_inv, cached.gram_inv_flat)]
    # a sweep whose leakage moved by 4e-3 samples (beyond the re-anchor step of 2e-3)
    m = calibration.leakage_model(sectors)
    n = m.shape.shape[-1]
    f = np.fft.fftfreq(n)
    moved = m.shape * np.exp(-2j * np.pi * f * (m.anchor + 4e-3)[:, None]) * m.c1[:, None]
    resid = moved - m.spectra()
    m.fit_subtract(resid, np.arange(8))
    m.reanchor(resid, np.arange(8))
    assert np.all(np.abs(m.anchor - m.tau0) > 1e-3)  # the premise: this copy re-anchored
    again = calibration.leakage_model(sectors)
    for a, b in zip(before, (again.b1, again.b2, again.gram, again.gram_flat, again.gram_inv,
                             again.gram_inv_flat), strict=True):
        assert np.array_equal(a, b)


def test_first_leakage_fit_of_complex64_spectra_matches_the_double_precision_fit(
        calibration, later_sweep):
    """calibrated_cirs fits the leakage of complex64 spectra (projections in double,
    updates in single precision); the result must be the fit of the same spectrum held in
    complex128 to well below the noise."""
    import scipy.fft as sfft

    from sectormap.dsp.correlate import noise_power_from_tail, stack_averages
    corr = calibration.correlator()
    sectors = tuple(c.sector for c in later_sweep)
    y, _, _ = stack_averages(later_sweep, N, dtype=np.complex64)
    spec64 = sfft.fft(y, axis=-1) * corr.reference64
    resid128, double, misfit128 = calibration.apply(spec64.astype(np.complex128), sectors)
    resid64, single, misfit = calibration.apply(spec64.copy(), sectors)
    assert resid64.dtype == np.complex64 and not misfit.any() and not misfit128.any()
    # same complex leakage gain (to 10⁻⁶, i.e. 10⁻⁵ dB) and delay (to 10⁻⁹ sample)
    assert np.all(np.abs(single.c1 - double.c1) <= 1e-6 * np.abs(double.c1))
    assert np.all(np.abs(single.tau - double.tau) < 1e-9)
    # what is left after the subtraction agrees 30 dB below the noise floor in every tap
    # (float32 rounding of a leakage ~100 dB above the noise; it moves the floor by
    # under 0.005 dB)
    taps64 = sfft.ifft(resid64.astype(np.complex128), axis=-1)
    taps128 = sfft.ifft(resid128, axis=-1)
    noise = noise_power_from_tail(taps128)
    worst_db = 10 * np.log10((np.abs(taps64 - taps128) ** 2).max(axis=-1) / noise)
    assert np.all(worst_db < -30.0)
