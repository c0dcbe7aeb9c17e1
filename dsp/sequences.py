"""Sounding sequences: periodic Zadoff–Chu, maximum-length sequences, Golay pairs.

A :class:`SequenceSpec` names one period of a sounding sequence completely, so that a
recording can store ``spec.to_dict()`` and anyone can regenerate the exact samples with
``SequenceSpec.from_dict(d).generate()``. Every generator returns one period as complex128,
shape ``[N]``, scaled to unit mean power (``mean(|x|**2) == 1``).

Definitions (n = 0 … N−1):

* ``zc`` — Zadoff–Chu of root ``u`` (gcd(u, N) = 1):
  ``x[n] = exp(−jπ u n (n + (N mod 2)) / N)``. Constant amplitude, ideal periodic
  autocorrelation (zero at every non-zero lag), flat spectrum.
* ``mls`` — maximum-length sequence of ``nbits`` (N = 2**nbits − 1) from
  :func:`scipy.signal.max_len_seq` with its default taps (or ``taps``) and all-ones initial
  state; bits b map to ``x[n] = 1 − 2 b[n]``. Periodic autocorrelation N at lag 0 and −1
  elsewhere.
* ``golay`` — member ``a`` or ``b`` of the binary Golay complementary pair of length
  N = 2**k built by the recursion ``a₁ = b₁ = [1]``, ``a_{2m} = [a_m, b_m]``,
  ``b_{2m} = [a_m, −b_m]``. The periodic autocorrelations of the two members sum to
  ``2N`` at lag 0 and 0 elsewhere, so sounding a sector once with each member and adding
  the two CIRs (:func:`sectormap.dsp.correlate.combine_complementary`) gives a
  sidelobe-free response.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.signal import max_len_seq

from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError

SEQUENCE_KINDS = ("zc", "mls", "golay")
SPEC_SCHEMA = "sectormap.sequence/1"


@dataclass(frozen=True)
class SequenceSpec:
    """The complete definition of one sounding-sequence period.

    ``kind``: ``"zc"``, ``"mls"`` or ``"golay"``; ``length``: N in samples; ``root``: the
    Zadoff–Chu root (zc only); ``taps``: MLS feedback taps as for
    :func:`scipy.signal.max_len_seq` (mls only, empty = scipy's defaults); ``member``:
    ``"a"`` or ``"b"`` (golay only).
    """

    kind: str = "zc"
    length: int = k.DEFAULT_SEQUENCE_LENGTH
    root: int = k.DEFAULT_ZC_ROOT
    taps: tuple[int, ...] = ()
    member: str = "a"

    def __post_init__(self) -> None:
        if self.kind not in SEQUENCE_KINDS:
            raise ConfigError(f"sequence.kind must be one of {SEQUENCE_KINDS}, got {self.kind!r}",
                              key="kind", value=self.kind)
        if not (isinstance(self.length, int) and not isinstance(self.length, bool)
                and self.length >= 2):
            raise ConfigError(f"sequence.length must be an integer >= 2, got {self.length!r}",
                              key="length", value=self.length)
        if self.kind == "zc":
            if not (isinstance(self.root, int) and 1 <= self.root < self.length
                    and math.gcd(self.root, self.length) == 1):
                raise ConfigError(
                    f"Zadoff-Chu root must be an integer in [1, N) coprime with N={self.length}, "
                    f"got {self.root!r}", key="root", value=self.root)
        elif self.kind == "mls":
            nbits = (self.length + 1).bit_length() - 1
            if (1 << nbits) - 1 != self.length or nbits < 2:
                raise ConfigError(f"MLS length must be 2**nbits - 1 (3, 7, 15, …, 1023), got "
                                  f"{self.length}", key="length", value=self.length)
        elif self.kind == "golay":
            if self.length & (self.length - 1):
                raise ConfigError(f"Golay length must be a power of two, got {self.length}",
                                  key="length", value=self.length)
            if self.member not in ("a", "b"):
                raise ConfigError(f"Golay member must be 'a' or 'b', got {self.member!r}",
                                  key="member", value=self.member)

    @property
    def nbits(self) -> int:
        """Register length of an MLS (log2(N + 1)); 0 for other kinds."""
        return (self.length + 1).bit_length() - 1 if self.kind == "mls" else 0

    def feedback_taps(self) -> tuple[int, ...]:
        """The MLS feedback taps :meth:`generate` uses: ``taps``, or when it is empty the
        default of :func:`scipy.signal.max_len_seq` for ``nbits`` (sorted, descending);
        ``()`` for other kinds. A recording states them so that no table is needed to
        regenerate the sequence."""
        if self.kind != "mls":
            return ()
        if self.taps:
            return tuple(sorted({int(t) for t in self.taps}, reverse=True))
        # scipy keeps its default taps in a private table; the sequence is checked against
        # a regeneration from them so that a change there cannot go unnoticed
        from scipy.signal._max_len_seq import _mls_taps
        taps = tuple(sorted((int(t) for t in _mls_taps[self.nbits]), reverse=True))
        bits = lfsr_bits(self.nbits, taps)
        if not np.array_equal(1.0 - 2.0 * bits, self.generate().real):
            raise ConfigError(f"scipy's default MLS taps for nbits={self.nbits} do not "
                              f"regenerate the sequence", key="taps", value=taps)
        return taps

    def generate(self) -> np.ndarray:
        """One period, complex128 ``[N]``, unit mean power. A fresh (writable) copy."""
        return _generate_cached(self).copy()

    def spectrum(self) -> np.ndarray:
        """DFT of one period, complex128 ``[N]`` (numpy's unnormalised forward FFT)."""
        return np.fft.fft(_generate_cached(self))

    def complement(self) -> SequenceSpec:
        """The other member of a Golay pair (ConfigError for other kinds)."""
        if self.kind != "golay":
            raise ConfigError(f"only Golay sequences have a complement, not {self.kind!r}",
                              key="kind", value=self.kind)
        return SequenceSpec(kind="golay", length=self.length,
                            member="b" if self.member == "a" else "a")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description naming the sequence exactly."""
        d: dict[str, Any] = {"schema": SPEC_SCHEMA, "kind": self.kind, "length": self.length}
        if self.kind == "zc":
            d["root"] = self.root
        elif self.kind == "mls":
            d["taps"] = list(self.taps)
        else:
            d["member"] = self.member
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SequenceSpec:
        """Inverse of :meth:`to_dict`; ConfigError on an unknown schema or bad field."""
        if not isinstance(d, dict):
            raise ConfigError(f"sequence description must be a mapping, got {type(d).__name__}",
                              key="sequence", value=d)
        schema = d.get("schema", SPEC_SCHEMA)
        if schema != SPEC_SCHEMA:
            raise ConfigError(f"unknown sequence schema {schema!r} (expected {SPEC_SCHEMA!r})",
                              key="schema", value=schema)
        kind = d.get("kind")
        try:
            if kind == "zc":
                return cls(kind="zc", length=int(d["length"]), root=int(d["root"]))
            if kind == "mls":
                return cls(kind="mls", length=int(d["length"]),
                           taps=tuple(int(t) for t in d.get("taps", ())))
            if kind == "golay":
                return cls(kind="golay", length=int(d["length"]), member=str(d["member"]))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"bad sequence description {d!r}: {exc}", key="sequence",
                              value=d) from exc
        raise ConfigError(f"sequence.kind must be one of {SEQUENCE_KINDS}, got {kind!r}",
                          key="kind", value=kind)


def zadoff_chu(length: int = k.DEFAULT_SEQUENCE_LENGTH, root: int = k.DEFAULT_ZC_ROOT
               ) -> np.ndarray:
    """Periodic Zadoff–Chu sequence, complex128 ``[length]``, |x| = 1 (see module doc)."""
    return SequenceSpec("zc", length, root).generate()


def mls(nbits: int, taps: tuple[int, ...] = ()) -> np.ndarray:
    """±1 maximum-length sequence of period 2**nbits − 1 as complex128 (see module doc)."""
    return SequenceSpec("mls", (1 << nbits) - 1, taps=tuple(taps)).generate()


def golay_pair(length: int) -> tuple[np.ndarray, np.ndarray]:
    """The Golay complementary pair (a, b), each complex128 ``[length]``, ±1 values."""
    return (SequenceSpec("golay", length, member="a").generate(),
            SequenceSpec("golay", length, member="b").generate())


def lfsr_bits(nbits: int, taps: tuple[int, ...]) -> np.ndarray:
    """One period of the Fibonacci LFSR of :func:`scipy.signal.max_len_seq` (all-ones initial
    state), as int8 bits ``[2**nbits − 1]``: with register ``s[0 … nbits−1]`` and index
    ``i = 0``, every output bit is ``b = s[i]``, then ``s[i] = b ⊕ s[(i + t) mod nbits]``
    over every tap t, and ``i = (i + 1) mod nbits``."""
    s = [1] * nbits
    out = np.empty((1 << nbits) - 1, np.int8)
    i = 0
    for n in range(out.size):
        b = s[i]
        out[n] = b
        for t in taps:
            b ^= s[(i + t) % nbits]
        s[i] = b
        i = (i + 1) % nbits
    return out


@lru_cache(maxsize=32)
def _generate_cached(spec: SequenceSpec) -> np.ndarray:
    n_len = spec.length
    if spec.kind == "zc":
        n = np.arange(n_len, dtype=np.int64)
        # reduce the phase index modulo 2N in integers so large N keeps full precision
        idx = (spec.root * n * (n + (n_len % 2))) % (2 * n_len)
        x = np.exp(-1j * np.pi * idx / n_len)
    elif spec.kind == "mls":
        bits, _ = max_len_seq(spec.nbits, taps=list(spec.taps) if spec.taps else None)
        x = (1.0 - 2.0 * bits.astype(np.float64)).astype(np.complex128)
    else:
        a = np.ones(1)
        b = np.ones(1)
        while a.size < n_len:
            a, b = np.concatenate([a, b]), np.concatenate([a, -b])
        x = (a if spec.member == "a" else b).astype(np.complex128)
    x = x / np.sqrt(np.mean(np.abs(x) ** 2))
    x.setflags(write=False)
    return x
