"""Sounding sequences: their defining correlation properties and their descriptions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sectormap.dsp.sequences import SequenceSpec, golay_pair, mls, zadoff_chu
from sectormap.firmware_iface.base import ConfigError


def periodic_autocorrelation(x: np.ndarray) -> np.ndarray:
    """r[k] = Σ_n x[n+k]·conj(x[n]), computed directly (no FFT) for small N."""
    n = x.size
    return np.array([np.sum(np.roll(x, -k) * np.conj(x)) for k in range(n)])


def test_zadoff_chu_has_constant_amplitude_and_zero_periodic_sidelobes():
    x = zadoff_chu(64, 5)
    assert np.allclose(np.abs(x), 1.0, atol=1e-12)
    r = periodic_autocorrelation(x)
    assert abs(r[0]) == pytest.approx(64.0, abs=1e-9)
    assert np.max(np.abs(r[1:])) < 1e-9


def test_zadoff_chu_odd_length_uses_the_odd_definition():
    x = zadoff_chu(63, 2)
    n = np.arange(63)
    expected = np.exp(-1j * np.pi * 2 * n * (n + 1) / 63)  # written out from the definition
    assert np.allclose(x, expected, atol=1e-9)
    assert np.max(np.abs(periodic_autocorrelation(x)[1:])) < 1e-9


def test_default_zadoff_chu_spectrum_is_flat():
    x = SequenceSpec().generate()
    power = np.abs(np.fft.fft(x)) ** 2 / x.size
    assert 10 * np.log10(power.max() / power.min()) < 1e-9


def test_mls_periodic_autocorrelation_is_n_at_zero_and_minus_one_elsewhere():
    x = mls(6)  # N = 63
    assert x.size == 63
    assert set(np.unique(x.real)) == {-1.0, 1.0}
    r = periodic_autocorrelation(x)
    assert r[0].real == pytest.approx(63.0)
    assert np.allclose(r[1:], -1.0, atol=1e-9)


def test_golay_pair_periodic_autocorrelations_sum_to_a_delta():
    a, b = golay_pair(32)
    r = periodic_autocorrelation(a) + periodic_autocorrelation(b)
    assert r[0].real == pytest.approx(64.0)
    assert np.max(np.abs(r[1:])) < 1e-9
    # each member alone has sidelobes, which is why both are needed
    assert np.max(np.abs(periodic_autocorrelation(a)[1:])) > 1.0


def test_golay_complement_names_the_other_member():
    spec = SequenceSpec("golay", 16, member="a")
    assert spec.complement() == SequenceSpec("golay", 16, member="b")
    with pytest.raises(ConfigError):
        SequenceSpec().complement()


@pytest.mark.parametrize("spec", [SequenceSpec(), SequenceSpec("zc", 139, 7),
                                  SequenceSpec("mls", 255), SequenceSpec("mls", 31, taps=(3,)),
                                  SequenceSpec("golay", 64, member="b")])
def test_spec_round_trips_through_its_description_and_regenerates_the_samples(spec):
    d = spec.to_dict()
    again = SequenceSpec.from_dict(d)
    assert again == spec
    assert np.array_equal(again.generate(), spec.generate())


@pytest.mark.parametrize("kwargs, key", [
    (dict(kind="zc", length=1024, root=2), "root"),  # gcd(2, 1024) != 1
    (dict(kind="zc", length=1024, root=0), "root"),
    (dict(kind="mls", length=1000), "length"),
    (dict(kind="golay", length=96), "length"),
    (dict(kind="golay", length=64, member="c"), "member"),
    (dict(kind="chirp", length=64), "kind"),
    (dict(kind="zc", length=1), "length"),
])
def test_invalid_spec_raises_config_error_naming_the_field(kwargs, key):
    with pytest.raises(ConfigError) as err:
        SequenceSpec(**kwargs)
    assert err.value.key == key
    assert repr(kwargs[key])[:6] in str(err.value) or str(kwargs[key]) in str(err.value)


def test_unknown_description_schema_is_refused():
    with pytest.raises(ConfigError):
        SequenceSpec.from_dict({"schema": "other/9", "kind": "zc", "length": 8, "root": 1})
    with pytest.raises(ConfigError):
        SequenceSpec.from_dict({"kind": "zc", "length": 8})  # no root
    with pytest.raises(ConfigError):
        SequenceSpec.from_dict(["zc", 8])  # type: ignore[arg-type]


def test_generated_sequence_has_unit_mean_power_and_is_a_fresh_copy():
    spec = SequenceSpec("mls", 127)
    x = spec.generate()
    assert np.mean(np.abs(x) ** 2) == pytest.approx(1.0)
    x[:] = 0
    assert np.mean(np.abs(spec.generate()) ** 2) == pytest.approx(1.0)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(min_value=2, max_value=400), root=st.integers(min_value=1, max_value=399))
def test_any_valid_zadoff_chu_is_cazac(n, root):
    if root >= n or math.gcd(root, n) != 1:
        with pytest.raises(ConfigError):
            SequenceSpec("zc", n, root)
        return
    x = SequenceSpec("zc", n, root).generate()
    assert np.allclose(np.abs(x), 1.0, atol=1e-9)
    spectrum = np.abs(np.fft.fft(x)) ** 2 / n
    assert np.allclose(spectrum, 1.0, atol=1e-6)
