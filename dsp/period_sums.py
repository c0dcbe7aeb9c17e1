"""Compiled period sums of int16 captures: the extreme codes and the exact sum of every
period in one pass over the capture (numpy needs four: two extreme scans, a halving tree
and a widening reduction; see :func:`sectormap.dsp.correlate.sum_periods_ci16`)."""

from __future__ import annotations

import numpy as np
from numba import njit, uint64

from sectormap.firmware_iface.base import INT16_MAX, INT16_MIN


@njit(cache=True, error_model="numpy")
def sum_extremes(kept: np.ndarray, out: np.ndarray, acc: np.ndarray) -> tuple[int, int]:
    """``out[j] = Σ_p kept[p, j]`` exactly for int16 ``kept`` ``[P, M]`` (C-contiguous;
    ``out`` ``[M]`` float32, int32 or int64; ``acc`` an int32 scratch of ``M``), accumulated
    in int32 (exact while P ≤ 65 536); returns (largest code, smallest code). Unsigned
    indices over the flat capture, so that the loops vectorise."""
    rows, m = kept.shape
    flat = kept.reshape(rows * m)
    um = uint64(m)
    hi = np.int32(INT16_MIN)
    lo = np.int32(INT16_MAX)
    for j in range(um):
        acc[j] = 0
    for p in range(uint64(rows)):
        base = p * um
        for j in range(um):
            v = np.int32(flat[base + j])
            acc[j] += v
            hi = max(hi, v)
            lo = min(lo, v)
    for j in range(um):
        out[j] = acc[j]
    return hi, lo
