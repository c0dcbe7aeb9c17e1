"""The batched spectral detector (``DetectorConfig(compiled=False)``, the reference
implementation of the CLEAN schedule) finds what the sequential one found: on paper-room
sweeps (the bench's node and sweeps, the other node, two more placements) every sector has
the same echoes as the reference table below, ranges within 0.5 mm (RTT within 1 mm of
path) and SNR within 0.1 dB, and the same inputs give bit-identical echoes twice (with the
default, compiled detector too). The compiled detector is held to the spectral one in
``tests/test_dsp_compiled.py``.

The table was recorded with the sequential detector (commit 19fb7b0: each CLEAN stage of
every sector fitted component by component in numpy calls over small row sets) through
``process_sweep`` with the calibration measured on the free-space twin, sweeps 10 s after
it (the bench's setup, ``tools/bench_dsp.py``). Format per sector: ``range_m/snr_db`` in
RTT order. If the channel simulator changes its paper-room paths or noise, the table has
to be re-recorded from that commit.
"""

from __future__ import annotations

import pytest

from sectormap.dsp import DetectorConfig, SequenceSpec, measure_calibration, process_sweep
from sectormap.firmware_iface.base import ADC_FULL_SCALE_CODE, RadioConfig
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.scene import load_scene

RADIO = RadioConfig()
N = RADIO.sequence_length
DWELL = (RADIO.discard_periods + RADIO.periods) * N
SPEC = SequenceSpec("zc", N, 1)
TX = SPEC.generate()
RANGE_TOL_M = 0.5e-3  # 1 mm of round-trip path
SPECTRAL = DetectorConfig(compiled=False, max_delay_s=None)
# the calibration's own detector settings (measure_calibration), on the spectral path
SPECTRAL_CALIBRATION = DetectorConfig(max_echoes=12, negative_taps=0, compiled=False,
                                      max_delay_s=None)
SNR_TOL_DB = 0.1

# (pair, node, sweep index) → per sector "range_m/snr_db" of the sequential detector
REFERENCE = {
    (0, 1, 0): """
0: 0.89921/57.841 1.86334/66.039 4.12719/79.925 5.57088/65.834 6.83392/58.333
   7.95573/48.282 9.37059/58.182
1: 1.14167/72.805 2.53776/58.110 4.20180/73.393 5.71391/61.457 6.81937/58.288
   8.42565/59.959 9.41761/48.115
2: 1.06789/94.898 2.21220/76.679 3.77278/71.967 5.07703/67.294 6.68582/72.903
   8.32543/67.453 8.93338/57.431
3: 0.98407/52.322 1.26028/85.930 1.92992/59.654 4.12176/59.554 5.17120/57.010
   6.12419/64.116 6.79560/62.681 7.52984/48.840
4: 1.13114/75.264 2.22983/58.400 5.05269/59.832 5.55200/56.123 7.61214/47.626
5: 0.94243/62.940 2.12420/84.191 4.77144/59.330 6.61620/69.434 7.86539/67.007
   8.79378/53.842
6: 1.10936/61.523 2.17231/78.898 2.93343/48.409 4.44880/59.462 6.65064/74.629
   7.72124/65.861 8.73095/50.652 13.74011/40.784
7: 0.90080/53.591 1.87870/68.322 4.17829/65.850 5.41816/49.816 6.77104/66.819
   7.60562/73.187 8.63652/54.588 9.60443/43.179
""",
    (0, 1, 1): """
0: 0.89921/57.905 1.86336/66.102 4.12722/79.988 5.57088/65.896 6.83417/58.397
   7.95561/48.344 9.37050/58.246
1: 1.14174/72.851 2.53767/58.157 4.20171/73.440 5.71459/61.499 6.81975/58.333
   8.42573/60.009 9.41779/48.159
2: 1.06789/94.954 2.21220/76.736 3.77254/72.022 5.07712/67.351 6.68574/72.962
   8.32535/67.509 8.93421/57.495
3: 0.98441/52.457 1.26028/86.062 1.93053/59.795 4.11959/59.676 5.16934/57.151
   6.12542/64.252 6.79628/62.806 7.52816/48.981
4: 1.13113/75.236 2.22988/58.371 5.05262/59.802 5.55206/56.094 7.61221/47.595
5: 0.94229/62.883 2.12421/84.134 4.77212/59.270 6.61599/69.378 7.86517/66.951
   8.79357/53.788
6: 1.10911/61.828 2.17235/79.198 2.93378/48.709 4.44905/59.764 6.65065/74.930
   7.72123/66.163 8.73105/50.952 13.74191/41.099
7: 0.90103/53.478 1.87868/68.211 4.17817/65.739 5.41862/49.706 6.77087/66.708
   7.60553/73.075 8.63697/54.481 9.60494/43.082
""",
    (0, 2, 0): """
0: -0.08341/57.966 2.67256/84.805 4.09946/50.648 4.79854/79.295 5.78407/64.618
   7.29141/58.687 11.09216/46.296
1: 1.72014/53.343 2.68043/82.284 3.22361/56.369 4.30667/83.999 6.50691/72.836
   7.73368/72.119 8.74339/53.529 10.96386/57.235
2: 2.69308/75.907 2.82647/48.071 4.02388/85.671 6.24259/59.981 7.30881/77.517
   8.70015/56.066 10.93415/63.764 12.79835/38.451
3: 0.02700/39.094 1.37913/51.679 2.37529/73.505 4.29804/70.959 5.86807/62.404
   7.00385/62.963 8.23686/46.130 10.84443/46.226
4: 1.10377/66.126 2.06228/87.617 2.95721/53.030 4.79369/78.887 5.96190/64.095
   7.43035/57.834 11.34995/43.984
5: 1.05880/56.212 2.32423/75.612 3.68779/59.174 4.32121/72.215 5.59064/60.280
   7.19240/62.096 8.00881/40.580 10.95548/49.954
6: 2.66129/71.699 3.49579/50.395 3.58509/82.831 4.89066/64.561 6.29717/50.982
   6.67796/62.802 7.40294/73.019 10.80902/62.510
7: 2.74535/68.081 4.23927/65.730 5.56440/52.382 7.50118/59.843 8.24205/47.149
   10.96248/46.183
""",
    (1, 1, 0): """
0: 1.04472/58.501 1.98312/71.444 3.92273/80.603 5.59632/69.419 8.04002/52.994
   8.77772/49.972
1: 1.59801/66.655 3.31173/57.992 4.73585/68.437 6.39663/63.737 8.01435/60.668
   9.00488/48.899
2: 1.34941/69.023 2.76420/59.253 3.97798/55.228 5.17007/68.517 7.38366/63.958
   8.53937/55.054 9.63982/44.699 12.37344/45.581
3: 1.47514/76.164 2.97344/56.610 4.72313/68.537 6.29804/54.702 8.08112/52.069
4: 1.40911/84.190 2.82449/53.935 4.70340/73.403 4.77932/61.644 6.42178/53.746
   7.80293/50.086
5: 1.40856/81.139 2.27873/43.513 3.27204/65.253 4.82638/70.380 6.47929/58.206
   7.92675/57.476 9.31985/44.611
6: 1.34475/73.371 2.49908/75.214 3.30543/51.765 4.55558/67.058 6.03545/56.622
   7.56788/69.079 9.45252/53.819 10.30937/49.058
7: 1.46304/79.491 2.64011/61.698 4.41165/78.542 5.88843/72.013 7.93314/73.370
   8.85841/52.135
""",
    (2, 2, 0): """
0: 1.28379/88.345 1.93979/54.759 4.26270/60.370 5.77871/61.804 6.83159/48.475
   7.98152/48.059
1: 0.80617/67.760 1.33002/95.505 2.17301/77.624 3.52923/72.343 6.06314/65.934
   7.20731/67.535
2: 1.00151/89.341 2.16857/71.477 3.64422/67.037 7.51309/72.372 8.06801/65.581
   8.95898/57.161
3: 1.02598/80.616 2.36613/62.353 4.00386/73.029 6.14203/65.025 6.66821/64.931
   6.75423/49.830 8.25212/58.593
4: 1.32560/77.218 2.81414/62.936 3.58161/47.902 4.05428/84.842 4.96304/70.036
   7.90200/51.588 9.26674/53.971
5: 1.30612/80.418 2.51704/60.756 3.59351/51.514 4.35187/82.892 5.21387/68.286
   7.30126/64.990 8.61919/51.030
6: 1.30443/83.922 1.51327/55.997 1.91323/63.829 4.06167/72.529 4.98576/53.673
   6.45197/80.324 7.49442/76.346 13.84357/54.488
7: 1.25064/85.429 2.69945/57.386 4.12403/69.818 6.29642/69.656 7.56983/65.776
   14.17852/41.082
""",
}


def reference_echoes(key: tuple[int, int, int]) -> list[list[tuple[float, float]]]:
    rows: dict[int, list[tuple[float, float]]] = {}
    sector = -1
    for line in REFERENCE[key].strip().splitlines():
        head, _, rest = line.partition(": ")
        if rest or head.strip().isdigit():
            sector = int(head)
            rows[sector] = []
        else:
            rest = line
        for tok in rest.split():
            r, s = tok.split("/")
            rows[sector].append((float(r), float(s)))
    return [rows[s] for s in range(8)]


def sweep(pair: int, node: int, k: int):
    sim = ChannelSimulator(load_scene("paper-room"), radio=RADIO, pair=pair, node=node, seed=0)
    twin = sim.without_room()
    cal = measure_calibration([twin.sweep_captures(TX, i, i * 8 * DWELL)
                               for i in range(2)], SPEC, device=f"sim:node={node}",
                              system_gain=sim.adc_scale / ADC_FULL_SCALE_CODE,
                              detector=SPECTRAL_CALIBRATION)
    caps = sim.sweep_captures(TX, 100 + k, 10 * int(RADIO.sample_rate_hz)
                           + k * 8 * DWELL)
    return caps, cal


@pytest.mark.parametrize("key", sorted(REFERENCE))
def test_paper_room_echoes_match_the_sequential_detector(key):
    caps, cal = sweep(*key)
    _, echoes = process_sweep(caps, SPEC, cal, detector=SPECTRAL)
    ref = reference_echoes(key)
    for s, (se, want) in enumerate(zip(echoes, ref, strict=True)):
        got = [(e.range_m, e.snr_db) for e in se.echoes]
        assert len(got) == len(want), f"sector {s}: {len(got)} echoes, reference {len(want)}"
        for (r, snr), (r_ref, snr_ref) in zip(got, want, strict=True):
            assert abs(r - r_ref) <= RANGE_TOL_M, f"sector {s}: {r:.5f} m vs {r_ref:.5f} m"
            assert abs(snr - snr_ref) <= SNR_TOL_DB, f"sector {s}: {snr:.3f} vs {snr_ref:.3f}"


def test_paper_room_sweep_gives_bit_identical_echoes_twice():
    caps, cal = sweep(0, 1, 0)
    cir_a, a = process_sweep(caps, SPEC, cal)
    cir_b, b = process_sweep(caps, SPEC, cal)
    assert a == b
    assert cir_a.taps.tobytes() == cir_b.taps.tobytes()
