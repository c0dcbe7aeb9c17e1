"""The compiled detector's parameter record (``dsp/clean_flat.py``: ``CleanParams`` →
``KernelParams``) and its array records: every scalar named, typed and range-checked, so
that two values exchanged by mistake, or a value of the wrong type, fail loudly with a
``ConfigError`` naming the field instead of running a CLEAN with the wrong settings.

The values below are written out here for a 1024-tap CIR at the detector's defaults
(Pfa 10⁻⁴, 16 + 2 OS-CFAR cells a side, rank 24, 25 dB pick window, 2.5-tap separation…),
not taken from the detector.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from sectormap.dsp import DetectorConfig, detect_echoes, os_cfar_alpha
from sectormap.dsp.clean_flat import (
    CleanParams,
    KernelData,
    KernelLeakage,
    KernelOutput,
    KernelParams,
    clean,
)
from sectormap.firmware_iface.base import ConfigError

pytestmark = pytest.mark.usefixtures("compiled_detector")

N = 1024
PFA = 1e-4
VALID = dict(
    n_taps=N, tail_lo=512, tail_hi=896, pick_start=N - 20, pick_length=141, max_echoes=8,
    fit_window_taps=32, os_guard_cells=2, os_train_cells=16, os_rank=24, pick_passes=3,
    leak_alternations=2, local_passes=2, refine_passes=1,
    max_drift_samples=5e-3,  # 50 ps: a board coupling path
    reanchor_samples=2e-3,
    global_alpha=-math.log(PFA),  # 9.21
    os_alpha=os_cfar_alpha(32, 24, PFA),  # 8.58
    pick_within_fraction=10 ** (-25 / 10),  # 25 dB: 0.0032
    min_separation_cells=5.0,  # 2.5 taps on the half-sample grid
    leak_guard_taps=1.5, sidelobe_margin=4.0, leak_coupling_taps=3.0, refine_radius_taps=2.0,
    converged_fraction=0.1, max_newton_step_samples=0.5,
    two_pi_beta=2 * math.pi / math.sqrt(12.0),  # the flat 100 MHz band at 100 Msps
)
FLOATS = [k for k, v in VALID.items() if isinstance(v, float)]
INTS = [k for k, v in VALID.items() if isinstance(v, int)]
# pairs of float fields whose physical ranges overlap at these values, so that a range check
# cannot tell them apart: the tap distances and the sidelobe margin (all a few units), the
# small fractions and sample offsets (all a few thousandths to tenths). Keyword-only,
# by-name construction is what keeps those in place; every other swap must raise.
SAME_RANGE = {
    frozenset(p) for p in [
        ("max_drift_samples", "pick_within_fraction"),
        ("reanchor_samples", "pick_within_fraction"),
        ("pick_within_fraction", "converged_fraction"),
        ("min_separation_cells", "sidelobe_margin"),
        ("min_separation_cells", "leak_coupling_taps"),
        ("min_separation_cells", "refine_radius_taps"),
        ("leak_guard_taps", "sidelobe_margin"),
        ("leak_guard_taps", "leak_coupling_taps"),
        ("leak_guard_taps", "refine_radius_taps"),
        ("leak_guard_taps", "two_pi_beta"),
        ("sidelobe_margin", "leak_coupling_taps"),
        ("sidelobe_margin", "refine_radius_taps"),
        ("leak_coupling_taps", "refine_radius_taps"),
        ("leak_coupling_taps", "two_pi_beta"),
        ("refine_radius_taps", "two_pi_beta"),
    ]}


def swapped(a: str, b: str) -> dict:
    d = dict(VALID)
    d[a], d[b] = d[b], d[a]
    return d


def test_the_record_takes_its_fields_by_name_into_the_kernel_record():
    p = CleanParams(**VALID)
    k = p.kernel()
    assert isinstance(k, KernelParams)
    assert set(k._fields) == set(VALID)
    for name, value in VALID.items():
        assert getattr(k, name) == value, name
        assert type(getattr(k, name)) is type(value), name  # plain int / float


def test_positional_construction_is_refused():
    with pytest.raises(TypeError):
        CleanParams(*VALID.values())


def test_a_fraction_and_a_separation_exchanged_are_refused():
    # the within-25-dB power fraction (0.0032) and the 5-cell pick separation
    with pytest.raises(ConfigError) as err:
        CleanParams(**swapped("pick_within_fraction", "min_separation_cells"))
    assert err.value.key in ("pick_within_fraction", "min_separation_cells")
    assert "pick_within_fraction" in str(err.value) or "min_separation_cells" in str(err.value)


@pytest.mark.parametrize("a, b", [
    ("max_drift_samples", "reanchor_samples"),  # re-anchoring above the drift bound
    ("max_newton_step_samples", "two_pi_beta"),  # a step of 1.8 samples
    ("global_alpha", "os_alpha"),  # two thresholds of one false-alarm rate
    ("global_alpha", "sidelobe_margin"),
    ("converged_fraction", "sidelobe_margin"),  # a margin below 1
    ("leak_guard_taps", "min_separation_cells"),  # picks closer than a tap
])
def test_two_floats_exchanged_are_refused(a, b):
    with pytest.raises(ConfigError):
        CleanParams(**swapped(a, b))


def test_every_exchange_of_two_floats_of_different_ranges_is_refused():
    passed = []
    for a, b in itertools.combinations(FLOATS, 2):
        if frozenset((a, b)) in SAME_RANGE:
            continue
        try:
            CleanParams(**swapped(a, b))
        except ConfigError:
            continue
        passed.append((a, b))
    assert passed == []


@pytest.mark.parametrize("a, b", [
    ("os_guard_cells", "os_train_cells"),  # rank 24 of 2 × 2 cells
    ("os_train_cells", "os_rank"),  # the OS-CFAR scale of the threshold no longer fits
    ("fit_window_taps", "os_rank"),
    ("tail_lo", "tail_hi"),
    ("n_taps", "pick_start"),
])
def test_two_integers_exchanged_are_refused_where_their_ranges_differ(a, b):
    with pytest.raises(ConfigError):
        CleanParams(**swapped(a, b))


@pytest.mark.parametrize("name, value", [
    ("max_echoes", 8.0), ("fit_window_taps", True), ("os_rank", "24"), ("n_taps", None),
    ("sidelobe_margin", 4), ("global_alpha", "9.2"), ("two_pi_beta", 1.8 + 0j),
    ("converged_fraction", np.bool_(True)), ("max_drift_samples", math.nan),
    ("leak_guard_taps", math.inf),
])
def test_a_wrong_type_is_refused_naming_the_field(name, value):
    with pytest.raises(ConfigError) as err:
        CleanParams(**{**VALID, name: value})
    assert err.value.key == name
    assert name in str(err.value)


def test_numpy_scalars_are_accepted_and_cross_as_plain_numbers():
    p = CleanParams(**{**VALID, "max_echoes": np.int64(8), "sidelobe_margin": np.float64(4.0)})
    assert type(p.kernel().max_echoes) is int and p.kernel().max_echoes == 8
    assert type(p.kernel().sidelobe_margin) is float and p.kernel().sidelobe_margin == 4.0


@pytest.mark.parametrize("name, value", [
    ("reanchor_samples", 5e-3),  # = the drift bound: could never re-anchor
    ("max_drift_samples", 0.5),  # 5 ns of drift for a coupling path of centimetres
    ("pick_within_fraction", 1.5),  # a power fraction above 1
    ("sidelobe_margin", 0.5),
    ("two_pi_beta", 4.0),  # RMS bandwidth above Nyquist
    ("max_newton_step_samples", 0.1),  # cannot reach a peak a quarter sample off
    ("refine_radius_taps", 40.0),  # beyond the 32-tap fit window
    ("os_alpha", 9.5),  # not the OS-CFAR scale of Pfa 1e-4
    ("tail_hi", N + 1), ("fit_window_taps", 600), ("os_rank", 33), ("max_echoes", 0),
    ("pick_passes", -1),
])
def test_a_value_outside_its_physical_range_is_refused_naming_field_and_value(name, value):
    with pytest.raises(ConfigError) as err:
        CleanParams(**{**VALID, name: value})
    assert err.value.key == name
    assert err.value.value == value
    assert name in str(err.value) and repr(value) in str(err.value)


def _arrays(s_rows: int = 2, n: int = N, k: int = 8):
    data = KernelData(taps=np.zeros((s_rows, 2, n)), half=np.zeros((s_rows, 2, n)),
                      alive=np.ones(s_rows, bool), search=np.zeros(n, bool))
    comp_delay = np.zeros((s_rows, 1))
    comp_gain = np.zeros((s_rows, 1), complex)
    leak = KernelLeakage(active=np.zeros(s_rows, bool), comp_delay=comp_delay,
                         comp_gain=comp_gain, c1=np.zeros(s_rows, complex),
                         c2=np.zeros(s_rows, complex), anchor=np.zeros(s_rows),
                         tau0=np.zeros(s_rows))
    out = KernelOutput(tau=np.zeros((s_rows, k)), amp=np.zeros((s_rows, k), complex),
                       count=np.zeros(s_rows, np.int64), sigma2=np.zeros(s_rows))
    return data, leak, out


@pytest.mark.parametrize("which", ["data.taps", "leakage.c2", "out.amp", "out.count"])
def test_clean_refuses_arrays_that_do_not_fit_the_record(which):
    data, leak, out = _arrays()
    group, field = which.split(".")
    bad = {"taps": np.zeros((2, 2, N - 1)), "c2": np.zeros(2),  # real where complex
           "amp": np.zeros((2, 7), complex), "count": np.zeros(2)}[field]
    if group == "data":
        data = data._replace(**{field: bad})
    elif group == "leakage":
        leak = leak._replace(**{field: bad})
    else:
        out = out._replace(**{field: bad})
    with pytest.raises(ConfigError) as err:
        clean(data, leak, out, CleanParams(**VALID))
    assert err.value.key == which


def test_a_detector_setting_outside_the_kernels_range_is_refused_on_the_compiled_path():
    # a pick separation under one tap (picks are local maxima, always a tap apart) is no
    # setting of the compiled CLEAN: it says so instead of running
    from test_dsp_detect import FLAT, make_cir, pulse_taps
    cir = make_cir([pulse_taps(30.2, 1.0)], 1e-6)
    cfg = dataclasses.replace(DetectorConfig(), min_separation_taps=0.4)
    with pytest.raises(ConfigError) as err:
        detect_echoes(cir, FLAT, config=cfg)
    assert err.value.key == "min_separation_cells"
