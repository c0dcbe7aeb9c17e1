"""SigMF that outsiders can use: the CIRs rebuilt from a recording with json + numpy only.

A short simulated survey is recorded (ci16 raw periods, and ci32 on-device sums);
``tests/outsider_cir.py`` — which imports neither sectormap nor sigmf nor scipy, checked
both in its source and in the interpreter it runs in — rebuilds every dwell's CIR stages
from the ``.sigmf-meta``/``.sigmf-data`` alone, following ``sectormap:cir_recipe``; the
stages must equal what sectormap's own DSP computes from the same recording.

Tolerance: 1e-6 (−120 dB) of the peak of the dwell's CIR before the leakage step (the
raw CIR's own peak for stage raw, the calibrated CIR's for stages calibrated and
leakage_removed). sectormap computes
ci16 dwells in float32 (exact integer period sums, then complex64 FFTs and a complex64
reference: eps 6e-8, a few ulps through an N = 1024 FFT pair) and stores complex64 taps;
the outsider computes in float64. So the two agree to float32 rounding of the largest
magnitude the computation carried, which is the calibrated CIR's peak (the leakage) — the
leakage step subtracts a term of that size, so its residual's error is relative to it
too. A wrong convention (the system delay's sign, a conjugation, the leakage's reference
component) is off by order 1 of that peak, not 1e-6.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import warnings
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import sigmf

from sectormap.dsp import (
    Calibration,
    SequenceSpec,
    calibrated_cirs,
    correlate_captures,
    make_correlator,
    spectral_taper,
)
from sectormap.dsp.recipe import REPRODUCIBLE_STAGES, cir_recipe
from sectormap.firmware_iface.base import Capture, RadioConfig
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.reader import RecordingReader
from sectormap.tools.record.writer import SessionRecorder

HERE = Path(__file__).resolve().parent
OUTSIDER = HERE / "outsider_cir.py"
CLI = [sys.executable, "-m", "sectormap.tools.cli"]
REL_TOL = 1e-6  # of the CIR's peak before the leakage step: float32 precision (module doc)
FORBIDDEN = ("sectormap", "sigmf", "scipy")

sys.path.insert(0, str(HERE))
import outsider_cir  # noqa: E402  (the outsider's own functions, for the generator checks)


def _survey(folder: Path, *extra: str) -> Path:
    rec = folder / "rec"
    run = subprocess.run(CLI + ["survey", "--sim", "--sweeps", "2", "--record", str(rec),
                                "--no-stream", "--quiet", *extra],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    return rec


@pytest.fixture(scope="module")
def rec16(tmp_path_factory) -> Path:
    return _survey(tmp_path_factory.mktemp("ci16"))


@pytest.fixture(scope="module")
def rec32(tmp_path_factory) -> Path:
    return _survey(tmp_path_factory.mktemp("ci32"), "--accumulate")


def _outsider(rec: Path, out: Path) -> dict:
    """Run the outsider isolated (-I: no PYTHONPATH, no user site, not the cwd)."""
    run = subprocess.run([sys.executable, "-I", str(OUTSIDER), str(rec), str(out)],
                         capture_output=True, text=True, timeout=300, cwd=out.parent)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def _sectormap_stages(rec: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every dwell's stages as sectormap's DSP computes them from the recording."""
    reader = RecordingReader(rec)
    g = reader.global_info
    spec = SequenceSpec.from_dict(g["sectormap:sequence"])
    out = {}
    for sweep in reader.sweeps():
        caps = list(sweep.captures)
        ref = (g["sectormap:calibration"] or {}).get(str(sweep.node_id))
        cal = Calibration.from_dict(ref["calibration"]) if ref else None
        raw = correlate_captures(caps, make_correlator(
            spec, caps[0].sample_rate_hz, taper=cal.taper if cal else "none")).taps
        calibrated = correlate_captures(caps, cal.correlator()).taps if cal else raw
        clean = calibrated_cirs(caps, spec, cal).cir.taps
        for i, c in enumerate(caps):
            out[f"{sweep.node_id}_{sweep.sweep_id}_{c.sector}"] = {
                "raw": raw[i], "calibrated": calibrated[i], "leakage_removed": clean[i]}
    return out


def _compare(rec: Path, tmp_path: Path) -> dict[str, float]:
    report = _outsider(rec, tmp_path / "outsider.npz")
    loaded = sorted(set(report["modules"]) & set(FORBIDDEN))
    assert loaded == [], f"the outsider's interpreter loaded {loaded}"
    ours = _sectormap_stages(rec)
    theirs = np.load(tmp_path / "outsider.npz")
    assert report["dwells"] == len(ours) == 32
    worst = dict.fromkeys(REPRODUCIBLE_STAGES, 0.0)
    leak_effect = np.inf
    for key, stages in ours.items():
        # the largest magnitude each stage's computation carried: the raw CIR's own peak
        # (full-scale units), the calibrated CIR's peak for the calibrated stages (÷ g)
        peaks = {"raw": np.abs(theirs[f"{key}_raw"]).max(),
                 "calibrated": np.abs(theirs[f"{key}_calibrated"]).max()}
        peaks["leakage_removed"] = peak = peaks["calibrated"]
        assert peak > 0
        for stage in REPRODUCIBLE_STAGES:
            c = theirs[f"{key}_{stage}"]
            assert c.shape == stages[stage].shape == (1024,)
            err = np.abs(stages[stage] - c).max() / peaks[stage]
            worst[stage] = max(worst[stage], float(err))
        # not vacuous: every stage changes the CIR by far more than the tolerance
        leak_effect = min(leak_effect, float(np.abs(theirs[f"{key}_calibrated"]
                                                    - theirs[f"{key}_leakage_removed"]).max()
                                             / peak))
    for stage, err in worst.items():
        assert err <= REL_TOL, f"stage {stage}: max error {err:.3g} of the peak"
    assert leak_effect > 1e3 * REL_TOL
    return worst


def test_outsider_rebuilds_the_ci16_cirs_to_float32_precision(rec16, tmp_path):
    worst = _compare(rec16, tmp_path)
    print("ci16 max relative error (of the peak before the leakage step):", worst)


def test_outsider_rebuilds_the_ci32_cirs_to_float32_precision(rec32, tmp_path):
    meta = json.loads(next(rec32.glob("node1-*.sigmf-meta")).read_text())
    assert meta["global"]["core:datatype"] == "ci32_le"
    worst = _compare(rec32, tmp_path)
    print("ci32 max relative error (of the peak before the leakage step):", worst)


def test_a_wrong_system_delay_sign_is_far_outside_the_tolerance(rec16):
    """The comparison can fail: the recipe with the system delay's sign flipped."""
    meta_path = next(rec16.glob("node1-*.sigmf-meta"))
    g = json.loads(meta_path.read_text())["global"]
    cal = g["sectormap:calibration"]["1"]["calibration"]
    assert cal["system_delay_s"] > 0
    sweep = next(RecordingReader(rec16).sweeps(node_id=1))
    ours = correlate_captures(list(sweep.captures),
                              Calibration.from_dict(cal).correlator()).taps[0]
    flipped = json.loads(json.dumps(g))
    flipped["sectormap:calibration"]["1"]["calibration"]["system_delay_s"] *= -1
    meta = json.loads(meta_path.read_text())
    meta["global"] = flipped
    other = rec16.parent / "flipped"
    other.mkdir(exist_ok=True)
    (other / meta_path.name).write_text(json.dumps(meta))
    data = meta_path.with_suffix(".sigmf-data")
    (other / data.name).symlink_to(data)
    theirs = outsider_cir.segment_cirs(other / meta_path.name)
    c = theirs[(1, sweep.sweep_id, sweep.captures[0].sector)]["calibrated"]
    assert np.abs(ours - c).max() / np.abs(ours).max() > 0.5


def test_the_outsider_imports_json_and_numpy_only():
    tree = ast.parse(OUTSIDER.read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots.add((node.module or "").split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "id", "") == "__import__":
            raise AssertionError("the outsider must not import dynamically")
    assert roots <= {"__future__", "json", "math", "sys", "pathlib", "numpy"}, roots


@pytest.mark.parametrize("spec", [
    SequenceSpec("zc", 1024, 1), SequenceSpec("zc", 1023, 5), SequenceSpec("zc", 139, 7),
    SequenceSpec("mls", 7), SequenceSpec("mls", 1023), SequenceSpec("mls", 255, taps=(1, 6, 7)),
    SequenceSpec("golay", 256, member="a"), SequenceSpec("golay", 256, member="b"),
], ids=lambda s: f"{s.kind}{s.length}")
def test_the_recipes_sequence_formula_regenerates_every_kind(spec):
    d = cir_recipe(spec, 100e6)["sequence"]
    x = outsider_cir.sequence(d)
    np.testing.assert_allclose(x, spec.generate(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["none", "hann", "taylor"])
@pytest.mark.parametrize("n", [1024, 255])
def test_the_recipes_taper_formulas_match_the_dsp(name, n):
    tapers = cir_recipe(SequenceSpec("zc", 1024, 1), 100e6)["tapers"]
    np.testing.assert_allclose(outsider_cir.taper(name, n, tapers), spectral_taper(n, name),
                               rtol=1e-12, atol=1e-12)


def test_the_recorded_files_pass_sigmf_validation_with_the_antenna_extension(rec16):
    """sigmf's own validator (the core schema; an undeclared namespace is an error here),
    and the antenna extension 1.0.0's required global field and the types of the fields
    used (transcribed from SigMF's extensions/antenna-schema.json, which the sigmf package
    does not ship)."""
    antenna_schema = {"type": "object", "required": ["global", "annotations"], "properties": {
        "global": {"type": "object", "required": ["antenna:model"], "properties": {
            "antenna:model": {"type": "string"}, "antenna:type": {"type": "string"},
            "antenna:gain": {"type": "number"},
            "antenna:horizontal_beam_width": {"type": "number"},
            "antenna:vertical_beam_width": {"type": "number"}}},
        "annotations": {"type": "array", "items": {"type": "object", "properties": {
            "antenna:azimuth_angle": {"type": "number"},
            "antenna:elevation_angle": {"type": "number"},
            "antenna:polarization": {"type": "string"}}}}}}
    antenna_globals = {"antenna:model", "antenna:type", "antenna:low_frequency",
                       "antenna:high_frequency", "antenna:gain",
                       "antenna:horizontal_gain_pattern", "antenna:vertical_gain_pattern",
                       "antenna:horizontal_beam_width", "antenna:vertical_beam_width",
                       "antenna:cross_polar_discrimination",
                       "antenna:voltage_standing_wave_ratio", "antenna:cable_loss",
                       "antenna:steerable", "antenna:mobile", "antenna:hagl"}
    metas = sorted(rec16.glob("*.sigmf-meta"))
    assert len(metas) == 2
    for meta_path in metas:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "undeclared extension" is only a warning
            handle = sigmf.sigmffile.fromfile(str(meta_path))  # checks core:sha512 too
            handle.validate()
        meta = json.loads(meta_path.read_text())
        g = meta["global"]
        declared = {e["name"]: e for e in g["core:extensions"]}
        assert declared["antenna"]["version"] == "1.0.0"
        jsonschema.validate(meta, antenna_schema)
        assert {key for key in g if key.startswith("antenna:")} <= antenna_globals
        assert g["sectormap:cir_recipe"]["schema"] == "sectormap.cir_recipe/1"
    # and the check is not vacuous: without antenna:model the extension's schema refuses
    del meta["global"]["antenna:model"]
    with pytest.raises(jsonschema.ValidationError, match="antenna:model"):
        jsonschema.validate(meta, antenna_schema)


def test_the_recipe_validates_against_the_published_schema(rec16):
    schema = json.loads((HERE.parent / "docs" / "sigmf-sectormap.schema.json").read_text())
    g = json.loads(next(rec16.glob("node1-*.sigmf-meta")).read_text())["global"]
    assert g["sectormap:schema_version"] == "1.3"
    jsonschema.validate(g, {**schema, "$ref": "#/$defs/global"})
    recipe = json.loads(json.dumps(g["sectormap:cir_recipe"]))
    del recipe["leakage"]["max_drift_samples"]
    with pytest.raises(jsonschema.ValidationError, match="max_drift_samples"):
        jsonschema.validate(recipe, {**schema, "$ref": "#/$defs/cir_recipe"})


def _small_recording(path: Path, sequence: dict | None) -> None:
    n, m, d = 64, 2, 1
    radio = RadioConfig(sequence_length=n, periods=m, discard_periods=d)
    rng = np.random.default_rng(7)
    caps = [Capture(node_id=1, sector=s, sweep_id=0, capture_id=s, sample_offset=s * (d + m) * n,
                    timestamp_s=1.7e9 + s * 1e-3, sample_rate_hz=radio.sample_rate_hz,
                    format="ci16", period_length=n, periods=m, discard_periods=d,
                    full_scale=32767.0,
                    samples=rng.integers(-2000, 2000, ((d + m) * n, 2)).astype(np.int16))
            for s in range(8)]
    with SessionRecorder(path, radio=radio, sequence=sequence) as rec:
        rec.write_sweep(caps)


def test_older_recordings_without_a_recipe_still_read(tmp_path):
    rec = tmp_path / "rec"
    _small_recording(rec, {"kind": "zc", "length": 64, "root": 1})
    before = [c.samples for s in RecordingReader(rec).sweeps() for c in s.captures]
    meta_path = rec / "node1-000.sigmf-meta"
    meta = json.loads(meta_path.read_text())
    assert "sectormap:cir_recipe" in meta["global"]
    del meta["global"]["sectormap:cir_recipe"]
    meta["global"]["sectormap:schema_version"] = "1.2"
    meta_path.write_text(json.dumps(meta))
    (rec / "session.sigmf-collection").unlink()  # its hash names the 1.3 metadata
    after = [c.samples for s in RecordingReader(rec).sweeps() for c in s.captures]
    assert len(after) == len(before) == 8
    for a, b in zip(after, before, strict=True):
        np.testing.assert_array_equal(a, b)
    meta["global"]["sectormap:cir_recipe"] = "see docs"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="sectormap:cir_recipe must be an object"):
        RecordingReader(rec)


def test_a_recording_without_a_sequence_has_no_recipe_and_a_bad_sequence_is_refused(
        tmp_path):
    _small_recording(tmp_path / "none", None)
    g = json.loads((tmp_path / "none" / "node1-000.sigmf-meta").read_text())["global"]
    assert "sectormap:cir_recipe" not in g
    with pytest.raises(RecordingError, match="not a sequence the DSP can regenerate"):
        _small_recording(tmp_path / "bad", {"kind": "zc", "length": 64, "root": 2})
    assert not (tmp_path / "bad").exists()
