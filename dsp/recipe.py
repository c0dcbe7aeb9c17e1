"""The CIR recipe: a self-describing, JSON-ready statement of how sectormap turns the samples
of one sector dwell into its CIRs, for readers that do not run sectormap.

A recording stores :func:`cir_recipe` as ``sectormap:cir_recipe`` (``docs/formats.md``).
With it, the dwell's annotation and the node's embedded calibration, the CIR stages
``raw``, ``calibrated`` and ``leakage_removed`` can be rebuilt from the samples with
numpy alone, to float32 precision (``tests/outsider_cir.py`` does exactly that and nothing
else; ``tests/test_sigmf_outsider.py`` holds it to sectormap's own CIRs). The stage
``final`` (the CIR in the derived data) is the detector's adaptive joint fit and is
described, not made reproducible.

Every number in the recipe is taken from the constant that the DSP itself uses, so the
text cannot drift from the code without a test noticing.
"""

from __future__ import annotations

from typing import Any

from sectormap.dsp.calibration import LEAKAGE_GAIN_RATIO_LIMITS
from sectormap.dsp.correlate import (
    TAIL_START_FRACTION,
    TAIL_STOP_FRACTION,
    TAPERS,
    TAYLOR_NBAR,
    TAYLOR_SLL_DB,
)
from sectormap.dsp.leakage import LEAK_FIT_TAPER, MAX_DRIFT_SAMPLES
from sectormap.dsp.sequences import SequenceSpec

CIR_RECIPE_SCHEMA = "sectormap.cir_recipe/1"
STAGES = ("raw", "calibrated", "leakage_removed", "final")
REPRODUCIBLE_STAGES = ("raw", "calibrated", "leakage_removed")

_DFT = ("X[m] = sum_{n=0}^{N-1} x[n] * exp(-j*2*pi*m*n/N), m = 0..N-1 (numpy.fft.fft, "
        "unnormalised); its inverse idft(Y)[k] = (1/N) * sum_m Y[m] * exp(+j*2*pi*m*k/N) "
        "(numpy.fft.ifft)")
_FREQ = ("f[m] = numpy.fft.fftfreq(N)[m] in cycles per sample: m/N for m <= (N-1)//2, "
         "(m - N)/N above (for even N the bin m = N/2 is -1/2)")


def sequence_definition(spec: SequenceSpec) -> dict[str, Any]:
    """The generating formula of one sequence period with its parameters resolved (the MLS
    taps included), its sign convention and its normalisation."""
    common = {"kind": spec.kind, "N": spec.length, "index": "n = 0 .. N-1",
              "normalisation": "x is divided by sqrt(mean(|x|^2)) (unit mean power; "
                               "|x[n]| = 1 already for zc, mls and golay, so this only "
                               "rounds)"}
    if spec.kind == "zc":
        return {**common, "u": spec.root,
                "formula": "x[n] = exp(-j*pi*u*n*(n + (N mod 2))/N)",
                "sign_convention": "negative exponent: the phase of x[n] is "
                                   "-pi*u*n*(n + N mod 2)/N (n*(n+1) for odd N, n^2 for even "
                                   "N); the integer u*n*(n + N mod 2) is reduced modulo 2N "
                                   "before the exponential",
                "condition": "gcd(u, N) = 1"}
    if spec.kind == "mls":
        return {**common, "nbits": spec.nbits, "taps": list(spec.feedback_taps()),
                "formula": "x[n] = 1 - 2*b[n] with the bits b of a Fibonacci LFSR: register "
                           "s[0..nbits-1] = 1 (all ones), index i = 0; for n = 0..N-1: "
                           "b[n] = s[i]; s[i] = s[i] XOR s[(i + t) mod nbits] for every tap t "
                           "in taps (XOR accumulated into s[i] in turn); i = (i + 1) mod nbits",
                "sign_convention": "bit 0 -> +1, bit 1 -> -1 (real, imaginary part 0)",
                "equivalent": "scipy.signal.max_len_seq(nbits, taps=taps)[0]"}
    return {**common, "member": spec.member,
            "formula": "a_1 = b_1 = [1]; a_{2m} = [a_m, b_m], b_{2m} = [a_m, -b_m] (concatenation) "
                       "until length N; x = a or b (member)",
            "sign_convention": "real +-1 values, imaginary part 0",
            "note": "the periodic autocorrelations of a and b sum to 2N at lag 0 and 0 "
                    "elsewhere; sectormap sounds one member per sweep and does not combine "
                    "them in a session"}


def taper_definitions() -> dict[str, dict[str, Any]]:
    """The spectral tapers T[m] (FFT bin order, mean 1) by name (every name of
    :data:`~sectormap.dsp.correlate.TAPERS`)."""
    shift = "w /= mean(w); T[m] = w[(m + N//2) mod N] (numpy.fft.ifftshift)"
    defs: dict[str, dict[str, Any]] = {
        "none": {"formula": "T[m] = 1"},
        "hann": {"formula": "w[k] = 0.5 - 0.5*cos(2*pi*(k + 1)/(N + 1)), k = 0..N-1 "
                            f"(numpy.hanning(N + 2)[1:-1]); {shift}"},
        "taylor": {"nbar": TAYLOR_NBAR, "sll_db": TAYLOR_SLL_DB,
                   "formula": "A = arccosh(10^(sll_db/20))/pi; s2 = nbar^2/(A^2 + (nbar - "
                              "0.5)^2); for p = 1..nbar-1: F_p = (-1)^(p+1) * prod_{i=1}^"
                              "{nbar-1} (1 - p^2/s2/(A^2 + (i - 0.5)^2)) / (2 * prod_{i=1.."
                              "nbar-1, i != p} (1 - p^2/i^2)); w[k] = 1 + 2*sum_p F_p*cos(2*pi*"
                              f"p*(k - N/2 + 0.5)/N), k = 0..N-1; {shift}",
                   "equivalent": "scipy.signal.windows.taylor(N, nbar, sll_db, norm=False)"},
    }
    return {name: defs[name] for name in TAPERS}


def cir_recipe(sequence: SequenceSpec, sample_rate_hz: float) -> dict[str, Any]:
    """The recipe (JSON-ready) for CIRs of ``sequence`` sampled at ``sample_rate_hz``."""
    lo, hi = LEAKAGE_GAIN_RATIO_LIMITS
    return {
        "schema": CIR_RECIPE_SCHEMA,
        "summary": "How sectormap turns the samples of one dwell (one annotation) into its "
                   "CIR: average the kept periods, divide by full scale, correlate "
                   "circularly with the sequence in the DFT domain (with the taper), "
                   "remove the calibrated system delay and gain, subtract the re-fitted "
                   "leakage. Stages raw, calibrated and leakage_removed are deterministic "
                   "functions of the samples and this metadata; stage final is not.",
        "notation": {
            "N": "sectormap:radio.sequence_length (= every annotation's "
                 "sectormap:period_length), samples per period",
            "f_s": "core:sample_rate (Hz)",
            "dft": _DFT,
            "f": _FREQ,
            "calibration": "C = sectormap:calibration[str(sectormap:node_id)].calibration "
                           "(schema sectormap.dsp.calibration; the entry is null or absent "
                           "for an uncalibrated node)",
        },
        "sequence": sequence_definition(sequence),
        "tapers": taper_definitions(),
        "steps": [
            {"stage": "samples", "text":
             "a dwell is core:sample_count interleaved (I, Q) integer pairs starting at "
             "sample core:sample_start of the .sigmf-data (core:datatype ci16_le: int16, "
             "(D + M)*N samples with D = sectormap:discard_periods, M = sectormap:periods; "
             "ci32_le: int32, N samples holding the on-device sum of the M kept periods); "
             "s[n] = I[n] + j*Q[n]"},
            {"stage": "average", "text":
             "ci16: y[n] = (1/M) * sum_{p=0}^{M-1} s[(D + p)*N + n] (the first D periods, "
             "the switch transient, are dropped; the integer sum is exact); ci32: "
             "y[n] = s[n]/M; then y /= F with F = sectormap:full_scale"},
            {"stage": "raw", "text":
             "Y[m] = dft(y)[m] * conj(X[m]) * T[m] / N, c_raw = idft(Y), with X = dft(x) of "
             "the sequence above and T the taper (C.taper for a calibrated node, 'none' "
             "otherwise): c_raw[k] = (1/N) sum_n y[n]*conj(x[(n - k) mod N]) for T = 1, the "
             "circular cross-correlation with the received signal first, so a path of "
             "complex amplitude a (full-scale units) at integer delay d gives c_raw[d] = a "
             "(zc exactly; mls with a -a/N floor; golay with the member's sidelobes)"},
            {"stage": "calibrated", "text":
             "Y_cal[m] = Y[m] * exp(+j*2*pi*f[m]*tau_sys*f_s) / g with tau_sys = "
             "C.system_delay_s (s) and g = C.system_gain.re + j*C.system_gain.im; "
             "c_cal = idft(Y_cal). Uncalibrated node: c_cal = c_raw"},
            {"stage": "leakage_removed", "text":
             "per sector with a template in C.leakage: Y_clean = Y_cal - a*(b1 + delta*b2) "
             "with a, delta, b1, b2 as in 'leakage'; c_clean = idft(Y_clean). No calibration "
             "or no templates: c_clean = c_cal. This is the CIR the echo detector starts "
             "from (sectormap.dsp.calibrated_cirs)"},
            {"stage": "final", "text":
             "the echo detector (CLEAN-style successive subtraction with Newton fits) re-fits "
             "the leakage (a, delta) jointly with the echoes it finds (plain least squares "
             "on the same basis, re-anchored when delta moves); c_final = idft(Y_clean + "
             "leakage_model(a, delta) - leakage_model(a_joint, delta_joint)). It depends on "
             "every detection decision and is the CIR of the derived data "
             "(derived/*.npz); it is not part of the reproducible recipe"},
        ],
        "leakage": {
            "model": "per sector, the full-duplex TX->RX coupling as a sum of template "
                     "components i with delay d_i = C.leakage[..].components[i].delay_s * "
                     "f_s (samples, after the system delay is removed) and complex gain "
                     "g_i = re + j*im (calibrated tap units at calibration time); the "
                     "reference component r is the first i of largest |g_i|",
            "pulse": "P[m] = |X[m]|^2/N * T[m] (the spectrum of a unit path at zero delay in "
                     "the CIR)",
            "basis": "b1[m] = P[m] * sum_i (g_i/g_r) * exp(-j*2*pi*f[m]*d_i); "
                     "b2[m] = -j*2*pi*f[m] * b1[m] (d/d(delay) of b1, per sample)",
            "weight": "W = the taper named by weight_taper (mean 1, FFT bin order)",
            "weight_taper": LEAK_FIT_TAPER,
            "fit": "G = [[sum W|b1|^2, sum W|b1|^2*(-j*2*pi*f)], [sum W|b1|^2*(+j*2*pi*f), "
                   "sum W|b1|^2*(2*pi*f)^2]] (sums over the N bins); r0 = sum W*conj(b1)*Y_cal, "
                   "r1 = sum W*conj(b2)*Y_cal; (c0, c1) = G^-1 (r0, r1); delta = Re(c1/c0) "
                   "(0 when c0 = 0), clipped to [-max_drift, +max_drift]; a = (r0 + delta*r1) "
                   "/ Re(G00 + delta*(G01 + G10) + delta^2*G11): one Hann-weighted linear "
                   "least-squares step of the model a*(b1 + delta*b2) with a real delay shift, "
                   "closed form and deterministic",
            "fitted": "a (complex, calibrated tap units: the leakage amplitude this sweep) "
                      "and delta (real, samples: its delay change from the template, to "
                      "first order)",
            "max_drift_samples": MAX_DRIFT_SAMPLES,
            "misfit": f"a sector whose |a|/|g_r| is outside [{lo:g}, {hi:g}] has every echo "
                      "flagged LEAKAGE_MISFIT | BAD_CAPTURE (its CIR is computed the same way)",
            "gain_ratio_limits": [lo, hi],
        },
        "cir": {
            "taps": "c[k], k = 0..N-1, one CIR of N complex taps per dwell",
            "tap_spacing_s": 1.0 / float(sample_rate_hz),
            "delay_axis": "tap k is the delay k/f_s (s), circular: taps near N are small "
                          "negative delays",
            "system_delay_sign": "a response recorded at delay tau_raw (s) appears in c_cal "
                                 "at tau_raw - tau_sys: tau_sys, positive for a late "
                                 "pipeline, is removed, so tap k is the over-the-air round "
                                 "trip k/f_s",
            "units_raw": "ADC full scale per unit sequence amplitude",
            "units_calibrated": "divided by g, the complex amplitude (full-scale units) of a "
                                "0 dB path: |c|^2 is the path power gain relative to the TX "
                                "power when C.gain_calibrated is true (else g = 1)",
            "noise_power": f"median of |c[k]|^2 over k = int(N*{TAIL_START_FRACTION:g}) .. "
                           f"int(N*{TAIL_STOP_FRACTION:g}) - 1, divided by ln 2",
            "precision": "sectormap computes ci16 dwells of at most 512 periods in float32 "
                         "(exact integer sums, complex64 FFTs and reference) and stores "
                         "complex64 taps: a float64 rebuild agrees to float32 rounding, "
                         "~1e-6 of the largest magnitude the computation carried (the "
                         "peak of c_cal)",
        },
        "stages": {"order": list(STAGES), "reproducible": list(REPRODUCIBLE_STAGES),
                   "adaptive": ["final"]},
    }
