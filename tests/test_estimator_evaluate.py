"""The evaluation chain: simulator → echoes → estimator, the echo fits it uses, the
statistics and the ``sectormap evaluate`` command (a few pairs only: figures come from
the command itself, see docs/estimator.md)."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest

from sectormap.estimator import cir_echoes
from sectormap.estimator import evaluate as evaluation
from sectormap.estimator.evaluate import (
    PairResult,
    evaluate_pair,
    near_wall_errors,
    node_echoes_cir,
    percentiles,
    run_evaluation,
    seed_range,
    summarize,
)
from sectormap.estimator.types import MapQuality
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.firmware_iface.sim import generate
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.generate import random_room
from sectormap.firmware_iface.sim.scene import load_scene, scene_from_dict

# the default chain (and the full-chain tests) run the DSP's compiled detector
pytestmark = pytest.mark.usefixtures("compiled_detector")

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
    r = evaluate_pair("paper-room", 0, "robust", chain="cir")
    assert not r.error
    assert max(r.wall_errors_m) < 0.5
    assert max(r.rel_dim_error) < 0.1


def test_random_room_is_a_valid_scene_with_a_pair_inside():
    scene = scene_from_dict(random_room(7), "random")
    a, b = scene.pair(0)
    assert scene.room.contains(a.x_m, a.y_m, 0.29) and scene.room.contains(b.x_m, b.y_m, 0.29)


def test_random_room_lives_in_the_simulator_and_keeps_its_rooms():
    assert evaluation.random_room is generate.random_room  # re-exported, not a copy
    room = random_room(100_003 * 2 + 5)  # pair 5 of random-rooms --seed 2
    # values of the generator before it moved to the simulator
    assert room["room"]["width_m"] == pytest.approx(7.2729032714532575, abs=1e-12)
    assert room["room"]["length_m"] == pytest.approx(9.465024131498186, abs=1e-12)
    assert len(room["furniture"]) == 3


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
    assert out["chain"] == "full"  # the live chain by default
    assert set(out["near_wall_error_m"]) >= {"median", "p95", "max", "count"}
    assert set(out["unflagged_wall_error_m"]) >= {"pairs", "max", "pairs_over_limit"}
    assert set(out["sigma_coverage"]) == {"within_1sigma", "within_2sigma"}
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
    summary, results = run_evaluation("paper-room", 2, "robust", paths_file=str(out),
                                      chain="cir")
    assert summary["pairs"] == 2 and summary["scenario"] == str(out)
    builtin = [evaluate_pair("paper-room", i, "robust", chain="cir") for i in (0, 1)]
    for ext, own in zip(results, builtin, strict=True):
        # the same paths and placements; the paths file's room is the nominal rectangle
        # (paper-room's right wall is turned 0.6°): truth within 5 cm, estimates too
        assert ext.truth_walls_m == pytest.approx(own.truth_walls_m, abs=0.05)
        assert max(abs(a - b) for a, b in zip(ext.walls_m, own.walls_m, strict=True)) < 0.05


def _result(pair: int, errors: list[float], distances: list[float], quality: int = 0,
            error: str = "") -> PairResult:
    nan4 = (math.nan,) * 4
    return PairResult(pair, (-1.0, 3.0, -1.0, 4.0), (-1.0, 3.0, -1.0, 4.0), nan4, (0.0, 0.0),
                      errors, quality, error, truth_wall_distances_m=distances)


def test_near_wall_error_counts_the_walls_0_3_to_0_7_m_from_their_node():
    results = [
        # near walls: 0.30 (inclusive) -> 0.1, 0.69 -> 0.3, 0.50 -> 0.6; not 0.71, 0.25, ...
        _result(0, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
                [0.30, 2.0, 0.69, 3.0, 0.71, 0.50, 1.0, 0.25]),
        # near: 0.70 (inclusive) -> 1.0
        _result(1, [5.0, 1.0, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2],
                [1.5, 0.70, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]),
        # a pair that failed before its truth was known: not counted
        _result(2, [math.inf] * 8, [], quality=-1, error="boom"),
    ]
    assert near_wall_errors(results) == [0.1, 0.3, 0.6, 1.0]
    s = summarize(results, "robust", "test", "none", 0, "full")["near_wall_error_m"]
    assert s["count"] == 4
    assert s["median"] == pytest.approx((0.3 + 0.6) / 2)
    # linear interpolation at rank 0.95 * (4 - 1) = 2.85: 0.6 + 0.85 * (1.0 - 0.6)
    assert s["p95"] == pytest.approx(0.94)
    assert s["max"] == pytest.approx(1.0)
    assert s["range_m"] == [0.3, 0.7]


def test_a_failed_near_wall_estimate_is_an_infinite_error():
    results = [_result(0, [math.inf, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2], [0.4] + [2.0] * 7),
               _result(1, [0.2] * 8, [0.5] + [2.0] * 7)]
    s = summarize(results, "robust", "test", "none", 0, "full")["near_wall_error_m"]
    assert s["count"] == 2 and s["max"] == math.inf and s["median"] == math.inf


def test_unflagged_maps_report_their_largest_wall_error_and_flagged_ones_apart():
    results = [
        _result(0, [0.1] * 7 + [1.6], [2.0] * 8),  # unflagged, one wall off by 1.6 m
        _result(1, [0.2] * 8, [2.0] * 8),  # unflagged, fine
        _result(2, [3.0] + [0.1] * 7, [2.0] * 8, quality=int(MapQuality.INCONSISTENT)),
        _result(3, [math.inf] * 8, [2.0] * 8, quality=-1, error="no map"),  # failed: neither
    ]
    s = summarize(results, "robust", "test", "none", 0, "full")
    ok, flagged = s["unflagged_wall_error_m"], s["flagged_wall_error_m"]
    assert ok["pairs"] == 2 and ok["walls"] == 16
    assert ok["max"] == pytest.approx(1.6)
    assert ok["walls_over_limit"] == 1 and ok["pairs_over_limit"] == 1 and ok["limit_m"] == 1.5
    assert flagged["pairs"] == 1 and flagged["max"] == pytest.approx(3.0)
    assert flagged["pairs_over_limit"] == 1
    assert s["failed_pairs"] == 1 and s["flagged_pairs"] == 1


def test_the_default_chain_is_the_full_one():
    for fn in (run_evaluation, evaluate_pair):
        assert inspect.signature(fn).parameters["chain"].default == "full"


def _captured_run(monkeypatch, argv: list[str]) -> dict:
    """The keyword arguments the evaluate command passes to run_evaluation."""
    from sectormap.tools.cli import main
    from sectormap.tools.commands import evaluate as command
    seen = {}

    def fake(scenario, pairs, method, **kwargs):
        seen.update(kwargs, scenario=scenario, pairs=pairs)
        return {}, []
    monkeypatch.setattr(command, "run_evaluation", fake)
    assert main(["evaluate", "--json", "--quiet", *argv]) == 0
    return seen


def test_evaluate_command_defaults_to_the_full_chain_and_passes_seed_sets(monkeypatch, capsys):
    assert _captured_run(monkeypatch, [])["chain"] == "full"
    assert _captured_run(monkeypatch, ["--chain", "cir"])["chain"] == "cir"
    # the paper's tap-binned CIRs exist on the cir chain only
    floor = _captured_run(monkeypatch, ["--method", "paper", "--rtt-binning", "floor"])
    assert floor["chain"] == "cir"
    held = _captured_run(monkeypatch, ["--scenario", "random-furnished", "--seed-set",
                                       "heldout"])
    assert held["seed_set"] == "heldout" and held["seed"] == 0
    assert _captured_run(monkeypatch, ["--seed", "7"])["seed"] == 7
    capsys.readouterr()


def test_evaluate_command_refuses_a_seed_and_a_seed_set_together(capsys):
    from sectormap.tools.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--seed", "3", "--seed-set", "tune"])
    assert exc.value.code == 2
    assert "--seed-set" in capsys.readouterr().err


def test_seed_sets_give_disjoint_seeds_and_refuse_more_pairs_than_they_hold():
    tune, heldout = seed_range("tune", 1000), seed_range("heldout", 1000)
    assert tune == range(0, 1000) and heldout.start == 1_000_000
    assert not set(tune) & set(heldout)
    with pytest.raises(ConfigError, match="1000 seeds"):
        seed_range("tune", 1001)
    with pytest.raises(ConfigError, match="seed_set"):
        seed_range("validation", 10)
    with pytest.raises(ConfigError, match="not both"):
        run_evaluation("random-furnished", 1, "robust", seed=5, seed_set="tune")


def test_random_furnished_runs_on_the_tune_set_with_plots(tmp_path, capsys):
    from sectormap.tools.cli import main
    assert main(["evaluate", "--scenario", "random-furnished", "--seed-set", "tune",
                 "--pairs", "2", "--json", "--quiet", "--plot", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"] == "random-furnished" and out["chain"] == "full"
    assert out["seed_set"] == "tune" and out["seeds"] == [0, 1]
    assert sum(v["pairs"] for v in out["by_placement"].values()) == 2
    assert set(out["by_placement"]) == {generate.furnished_room(s).placement for s in (0, 1)}
    assert out["failed_pairs"] == 0
    assert len(out["plots"]) == 2
    for name in out["plots"]:
        assert name.endswith("-tune.png")
        with open(name, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_random_furnished_pair_is_the_generated_room_with_its_truth():
    r = evaluate_pair("random-furnished", 3, "robust", seed=10, chain="cir")
    room = generate.furnished_room(13)  # room seed = seed + pair
    scene = room.to_scene()
    expected = [d for node in scene.pair(0)
                for d in scene.room.wall_distances(node.x_m, node.y_m)]
    assert r.truth_wall_distances_m == pytest.approx(expected, abs=1e-12)
    assert r.extras["placement"] == room.placement and r.extras["room_seed"] == 13


def test_the_joint_leakage_fit_on_a_chain_without_leakage_is_refused_by_name():
    # the cir chain has no leakage to fit: asking for the joint fit there is an error, not
    # a silently ignored option
    with pytest.raises(ConfigError, match="joint_leakage.*'full' chain"):
        evaluation.run_evaluation("concrete-room", 1, "robust", chain="cir",
                                  joint_leakage=True)
