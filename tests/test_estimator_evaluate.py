"""The evaluation chain: simulator → echoes → estimator, the echo fits it uses, the
statistics and the ``sectormap evaluate`` command (a few pairs only: figures come from
the command itself, see docs/estimator.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sectormap.estimator import cir_echoes
from sectormap.estimator.evaluate import (
    evaluate_pair,
    node_echoes_cir,
    percentiles,
    random_room,
    run_evaluation,
)
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.scene import load_scene, scene_from_dict

C = 299_792_458.0
FS = 100e6
N = 1024


def _paths_cir(paths: list[tuple[float, complex]]) -> np.ndarray:
    """Band-limited periodic CIR (flat band = sample rate) of (range m, amplitude) paths."""
    f = np.fft.fftfreq(N, 1 / FS)
    spec = sum(a * np.exp(-2j * np.pi * f * 2 * r / C) for r, a in paths)
    return np.fft.ifft(spec)


def test_clean_fit_recovers_a_fractional_delay_to_a_millimetre():
    se = cir_echoes.clean_echoes(_paths_cir([(3.737, 1e-3)]), 1e-14, node_id=1, sweep_id=0,
                                 sector=0, sample_rate_hz=FS, bandwidth_hz=FS, n_taps=96)
    assert len(se.echoes) == 1
    assert abs(se.echoes[0].range_m - 3.737) < 1e-3


def test_clean_separates_a_strong_near_wall_from_a_weaker_far_one():
    se = cir_echoes.clean_echoes(_paths_cir([(0.32, 1e-2), (3.75, 1e-3)]), 1e-14, node_id=1,
                                 sweep_id=0, sector=0, sample_rate_hz=FS, bandwidth_hz=FS,
                                 n_taps=96)
    ranges = sorted(e.range_m for e in se.echoes)
    assert len(ranges) == 2
    assert abs(ranges[0] - 0.32) < 0.02 and abs(ranges[1] - 3.75) < 0.02


def test_strongest_tap_reading_is_on_the_tap_grid():
    se = cir_echoes.strongest_tap_echo(_paths_cir([(3.1, 1e-3)])[:96], 1e-14, node_id=1,
                                       sweep_id=0, sector=0, sample_rate_hz=FS)
    rtt_taps = se.echoes[0].rtt_s * FS
    assert rtt_taps == pytest.approx(round(rtt_taps))
    assert abs(se.echoes[0].range_m - 3.1) <= C / (4 * FS)  # nearest tap: within half a tap


def test_floor_binning_puts_every_path_in_the_tap_at_or_below_its_delay():
    scene = load_scene("paper-room")
    sim1, _ = pair_simulators(scene, RadioConfig(), 0, seed=0)
    se = node_echoes_cir(sim1, "paper", "floor", RadioConfig(), np.random.default_rng(0))
    wall_rtt_s = 2 * sim1.truth.wall_distances_m[0] / C  # left wall, sector 4
    rtt = se[4].echoes[0].rtt_s
    assert rtt * FS == pytest.approx(round(rtt * FS))
    # the strongest tap of the left-facing sector brackets the wall: RTT <= true < RTT + 1/B
    assert rtt <= wall_rtt_s + 1e-12 < rtt + 1 / FS


def test_robust_on_the_papers_pair_is_within_half_a_metre_of_every_wall():
    r = evaluate_pair("paper-room", 0, "robust")
    assert not r.error
    assert max(r.wall_errors_m) < 0.5
    assert max(r.rel_dim_error) < 0.1


def test_random_room_is_a_valid_scene_with_a_pair_inside():
    scene = scene_from_dict(random_room(7), "random")
    a, b = scene.pair(0)
    assert scene.room.contains(a.x_m, a.y_m, 0.29) and scene.room.contains(b.x_m, b.y_m, 0.29)


def test_percentiles_keep_failures_as_infinite():
    p = percentiles([0.1, 0.2, float("inf")], {"p50": 50, "max": 100})
    assert p["p50"] == pytest.approx(0.2) and p["max"] == float("inf")


def test_bad_evaluation_settings_are_refused():
    with pytest.raises(ConfigError, match="method"):
        run_evaluation("paper-room", 1, "magic")
    with pytest.raises(ConfigError, match="pairs"):
        run_evaluation("paper-room", 100_000, "robust")
    with pytest.raises(ConfigError, match="rtt_binning"):
        run_evaluation("paper-room", 1, "paper", rtt_binning="ceil")


def test_evaluate_command_prints_one_json_object(capsys):
    from sectormap.tools.cli import main
    assert main(["evaluate", "--pairs", "2", "--method", "paper", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "paper" and out["scenario"] == "paper-room" and out["pairs"] == 2
    assert set(out["rel_dim_error"]) >= {"p50", "p85"}
    assert set(out["wall_error_m"]) >= {"p70", "p75", "p95", "max"}
    assert 0.0 <= out["rel_dim_error"]["p50"] < 1.0  # a fraction, not a percentage


def test_evaluate_command_help_works(capsys):
    from sectormap.tools.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--help"])
    assert exc.value.code == 0
    assert "--rtt-binning" in capsys.readouterr().out


def test_full_chain_through_simulated_adc_and_dsp_places_walls_within_half_a_metre():
    r = evaluate_pair("paper-room", 0, "robust", chain="full")
    assert not r.error
    assert max(r.wall_errors_m) < 0.5


def test_floor_binning_needs_the_cir_chain():
    with pytest.raises(ConfigError, match="floor"):
        run_evaluation("paper-room", 1, "paper", rtt_binning="floor", chain="full")


def test_external_paths_file_is_evaluated_like_the_built_in_scene(tmp_path):
    from sectormap.firmware_iface.sim.paths import export_paths
    scene = load_scene("paper-room")
    out = tmp_path / "paths.json"
    export_paths(scene, [0, 1], 3.5e9, out)
    summary, results = run_evaluation("paper-room", 2, "robust", paths_file=str(out))
    assert summary["pairs"] == 2 and summary["scenario"] == str(out)
    builtin = [evaluate_pair("paper-room", i, "robust") for i in (0, 1)]
    for ext, own in zip(results, builtin, strict=True):
        # the same paths and placements; the paths file's room is the nominal rectangle
        # (paper-room's right wall is turned 0.6°): truth within 5 cm, estimates too
        assert ext.truth_walls_m == pytest.approx(own.truth_walls_m, abs=0.05)
        assert max(abs(a - b) for a, b in zip(ext.walls_m, own.walls_m, strict=True)) < 0.05
