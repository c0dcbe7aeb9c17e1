"""A reader of sectormap recordings written against the metadata alone: json + numpy.

It imports neither sectormap nor sigmf (nor scipy): everything it needs comes from a
segment's ``.sigmf-meta`` (the ``sectormap:cir_recipe`` block, the annotations and the
embedded calibration) and its ``.sigmf-data``. ``tests/test_sigmf_outsider.py`` runs it as
a script in an isolated interpreter and compares its CIRs with sectormap's own.

    python -I outsider_cir.py REC OUT.npz

writes, for every dwell of every segment, the CIR stages ``raw``, ``calibrated`` and
``leakage_removed`` of the recipe (complex128 ``[N]``) as ``NODE_SWEEP_SECTOR_STAGE``
members, and prints a JSON line with the dwell count and the top-level modules loaded.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

DTYPES = {"ci16_le": np.dtype("<i2"), "ci32_le": np.dtype("<i4")}


# --- the sequence, from its formula ------------------------------------------------------
def sequence(d: dict) -> np.ndarray:
    """One period of the recorded sequence from its generating formula and parameters."""
    n_len = int(d["N"])
    n = np.arange(n_len, dtype=np.int64)
    if d["kind"] == "zc":
        idx = (int(d["u"]) * n * (n + n_len % 2)) % (2 * n_len)  # the phase index, mod 2N
        x = np.exp(-1j * np.pi * idx / n_len)
    elif d["kind"] == "mls":
        nbits, taps = int(d["nbits"]), [int(t) for t in d["taps"]]
        s, i, bits = [1] * nbits, 0, np.empty(n_len)
        for k in range(n_len):
            b = s[i]
            bits[k] = b
            for t in taps:
                b ^= s[(i + t) % nbits]
            s[i] = b
            i = (i + 1) % nbits
        x = (1.0 - 2.0 * bits).astype(complex)
    elif d["kind"] == "golay":
        a, b = np.ones(1), np.ones(1)
        while a.size < n_len:
            a, b = np.concatenate([a, b]), np.concatenate([a, -b])
        x = (a if d["member"] == "a" else b).astype(complex)
    else:
        raise ValueError(f"unknown sequence kind {d['kind']!r}")
    return x / np.sqrt(np.mean(np.abs(x) ** 2))


def taper(name: str, n: int, tapers: dict) -> np.ndarray:
    """The spectral taper ``name`` in FFT bin order, mean 1."""
    if name == "none":
        return np.ones(n)
    k = np.arange(n)
    if name == "hann":
        w = 0.5 - 0.5 * np.cos(2 * np.pi * (k + 1) / (n + 1))
    elif name == "taylor":
        nbar, sll = int(tapers["taylor"]["nbar"]), float(tapers["taylor"]["sll_db"])
        a = math.acosh(10 ** (sll / 20)) / math.pi
        s2 = nbar ** 2 / (a ** 2 + (nbar - 0.5) ** 2)
        ps = np.arange(1, nbar)
        fm = np.empty(nbar - 1)
        for j, p in enumerate(ps):
            numer = (-1) ** (p + 1) * np.prod(1 - p ** 2 / s2 / (a ** 2 + (ps - 0.5) ** 2))
            others = ps[ps != p]
            fm[j] = numer / (2 * np.prod(1 - p ** 2 / others ** 2))
        w = 1 + 2 * fm @ np.cos(2 * np.pi * ps[:, None] * (k - n / 2 + 0.5) / n)
    else:
        raise ValueError(f"unknown taper {name!r}")
    w = w / w.mean()
    return w[(k + n // 2) % n]


# --- one dwell ---------------------------------------------------------------------------
def averaged(data: np.ndarray, a: dict, datatype: str) -> np.ndarray:
    """The dwell's kept periods averaged, in full-scale units, complex128 ``[N]``."""
    n, m, d = a["sectormap:period_length"], a["sectormap:periods"], a["sectormap:discard_periods"]
    iq = data[2 * a["core:sample_start"]: 2 * (a["core:sample_start"] + a["core:sample_count"])]
    iq = iq.astype(np.int64).reshape(-1, 2)
    if datatype == "ci16_le":  # drop the discarded periods, sum the kept ones (exact)
        iq = iq[d * n:].reshape(m, n, 2).sum(axis=0)
    s = iq[:, 0] + 1j * iq[:, 1]
    return s / m / float(a["sectormap:full_scale"])


def leakage_fit(y_cal: np.ndarray, template: dict, pulse: np.ndarray, f: np.ndarray,
                weight: np.ndarray, fs: float, max_drift: float) -> np.ndarray:
    """The recipe's one-step weighted LS leakage fit: the model spectrum to subtract."""
    d = np.array([c["delay_s"] for c in template["components"]]) * fs
    g = np.array([complex(c["re"], c["im"]) for c in template["components"]])
    ref = int(np.argmax(np.abs(g)))
    b1 = pulse * ((g / g[ref])[:, None] * np.exp(-2j * np.pi * f[None, :] * d[:, None])).sum(0)
    dd = -2j * np.pi * f
    b2 = dd * b1
    p = weight * np.abs(b1) ** 2
    gram = np.array([[p.sum(), p @ dd], [p @ np.conj(dd), p @ np.abs(dd) ** 2]])
    r0 = np.sum(weight * np.conj(b1) * y_cal)
    r1 = np.sum(weight * np.conj(b2) * y_cal)
    c0, c1 = np.linalg.solve(gram, np.array([r0, r1]))
    delta = 0.0 if c0 == 0 else float(np.clip((c1 / c0).real, -max_drift, max_drift))
    den = (gram[0, 0] + delta * (gram[0, 1] + gram[1, 0]) + delta ** 2 * gram[1, 1]).real
    amp = (r0 + delta * r1) / den
    return amp * (b1 + delta * b2)


def segment_cirs(meta_path: Path) -> dict[tuple[int, int, int], dict[str, np.ndarray]]:
    """Every dwell's CIR stages of one segment, keyed (node, sweep, sector)."""
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    g = meta["global"]
    recipe = g["sectormap:cir_recipe"]
    datatype = g["core:datatype"]
    fs = float(g["core:sample_rate"])
    node = g["sectormap:node_id"]
    cal_ref = (g.get("sectormap:calibration") or {}).get(str(node))
    cal = cal_ref["calibration"] if cal_ref else None
    x = sequence(recipe["sequence"])
    n = x.size
    f = np.fft.fftfreq(n)
    t = taper(cal["taper"] if cal else "none", n, recipe["tapers"])
    xf = np.fft.fft(x)
    ref_raw = np.conj(xf) * t / n
    ref_cal = ref_raw
    templates = {}
    if cal is not None:
        gain = complex(cal["system_gain"]["re"], cal["system_gain"]["im"])
        ref_cal = ref_raw * np.exp(2j * np.pi * f * cal["system_delay_s"] * fs) / gain
        templates = {tp["sector"]: tp for tp in cal["leakage"]}
    leak = recipe["leakage"]
    weight = taper(leak["weight_taper"], n, recipe["tapers"])
    pulse = np.abs(xf) ** 2 / n * t
    raw = np.fromfile(meta_path.with_suffix(".sigmf-data"), dtype=DTYPES[datatype])
    out = {}
    for a in meta["annotations"]:
        yf = np.fft.fft(averaged(raw, a, datatype))
        y_cal = yf * ref_cal
        y_clean = y_cal
        tp = templates.get(a["sectormap:sector"])
        if tp is not None:
            y_clean = y_cal - leakage_fit(y_cal, tp, pulse, f, weight, fs,
                                          float(leak["max_drift_samples"]))
        out[(node, a["sectormap:sweep_id"], a["sectormap:sector"])] = {
            "raw": np.fft.ifft(yf * ref_raw), "calibrated": np.fft.ifft(y_cal),
            "leakage_removed": np.fft.ifft(y_clean)}
    return out


def main(argv: list[str]) -> int:
    rec, out_path = Path(argv[1]), Path(argv[2])
    arrays = {}
    for meta_path in sorted(rec.glob("*.sigmf-meta")):
        for (node, sweep, sector), stages in segment_cirs(meta_path).items():
            for stage, c in stages.items():
                arrays[f"{node}_{sweep}_{sector}_{stage}"] = c
    np.savez(out_path, **arrays)
    print(json.dumps({"dwells": len(arrays) // 3,
                      "modules": sorted({m.split(".")[0] for m in sys.modules})}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
