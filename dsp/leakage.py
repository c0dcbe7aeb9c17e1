"""The full-duplex leakage component of each sector, linearised about an anchor delay.

Model spectrum of row s: ``c1·b1 + c2·b2`` with ``b1 = Q·e^{−j2πfτ_a}`` (Q the unit-peak
template shape, τ_a the anchor delay in samples) and ``b2 = −j2πf·b1``: to first order a
pulse of amplitude ``c1`` at delay ``τ_a + Re(c2/c1)``. Each fit is one weighted linear
least-squares solve with precomputed bases (no exponentials): exact to O(δ²) in the delay
change δ, and the model re-anchors itself when δ exceeds :data:`REANCHOR_SAMPLES`.

The weight is a Hann window over the band: weighted least squares stays unbiased for the
exact model, and the weighted pulse's sidelobes fall as 1/d³ instead of 1/d, so echoes
two or more taps away barely pull the fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sectormap.dsp.correlate import spectral_taper
from sectormap.dsp.fit import TWO_PI, freq_weights, phase_ramp

REANCHOR_SAMPLES = 2e-3  # re-linearise when the fitted delay moved this far (O(δ²) error)
# the joint fit of the leakage and the echoes within a few taps of it (detect.py,
# clean_flat.py): Gauss–Newton steps at most in the last fit of a row (after the refinement)
# and in those inside the CLEAN loop (each only a start for the next pick and the last fit:
# 6 steps give the same walls as 30 at 0.87× the echo time), and the delay step (samples)
# that ends them
JOINT_ITERATIONS = 30
JOINT_CLEAN_ITERATIONS = 6
JOINT_STEP_TOL = 1e-9
# a joint fit is kept only when its components stay resolvable (taps): each this far from the
# leakage (closer, a component takes up the template's own misfit), from each other (closer,
# they trade for an opposite-amplitude pair), and this close to where CLEAN put it
JOINT_MIN_LEAK_OFFSET_TAPS = 0.1
JOINT_MIN_SEPARATION_TAPS = 0.5
JOINT_MAX_MOVE_TAPS = 1.0
MAX_DRIFT_SAMPLES = 5e-3  # bound on the leakage delay change from its calibration (50 ps at
#                           100 Msps, 7.5 mm of coupling path): beyond it a near echo is
#                           being absorbed, not the leakage followed
LEAK_FIT_TAPER = "hann"  # spectral weight of every leakage fit (a spectral_taper name)


def leak_fit_weight(n: int) -> np.ndarray:
    """Spectral weight of every leakage fit, float64 ``[n]`` (Hann, mean 1)."""
    return spectral_taper(n, LEAK_FIT_TAPER)


@dataclass
class LeakageModel:
    """Leakage of ``S`` rows (see module doc). ``shape`` complex ``[S, N]``; ``anchor``,
    ``active`` ``[S]``; ``c1``, ``c2`` complex ``[S]`` the current coefficients. Mutable:
    :meth:`fit` updates the coefficients of the rows it is given. ``comp_delay`` float and
    ``comp_gain`` complex ``[S, C]`` (optional): the template as the components it was
    built from, ``shape = P·Σ_i g_i·e^{−j2πfΔ_i}`` (delays Δ_i in samples relative to the
    anchor, gain 0 pads) for the pulse P, so that the bases can be evaluated in the delay
    domain in closed form."""

    shape: np.ndarray
    anchor: np.ndarray
    active: np.ndarray
    c1: np.ndarray
    c2: np.ndarray
    b1: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    b2: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    b1w: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    b2w: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    gram_inv: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    gram_inv_flat: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    gram: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    gram_flat: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    tau0: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    comp_delay: np.ndarray | None = field(repr=False, default=None)
    comp_gain: np.ndarray | None = field(repr=False, default=None)
    _single: list = field(default_factory=list, repr=False)
    _conj: dict = field(default_factory=dict, repr=False)
    _stale: np.ndarray | None = field(default=None, repr=False)  # rows re-anchored lazily

    @classmethod
    def build(cls, shape: np.ndarray, anchor: np.ndarray, active: np.ndarray,
              c1: np.ndarray | None = None,
              components: tuple[np.ndarray, np.ndarray] | None = None) -> LeakageModel:
        """Bases for templates ``shape`` ``[S, N]`` anchored at ``anchor`` ``[S]``;
        ``components``: (``comp_delay``, ``comp_gain``) of the templates, if known."""
        s_rows = shape.shape[0]
        m = cls(np.asarray(shape, np.complex128), np.array(anchor, np.float64),
                np.array(active, bool),
                np.zeros(s_rows, complex) if c1 is None else np.array(c1, complex),
                np.zeros(s_rows, complex))
        m.tau0 = m.anchor.copy()
        if components is not None:
            m.comp_delay = np.ascontiguousarray(components[0], dtype=np.float64)
            m.comp_gain = np.ascontiguousarray(components[1], dtype=np.complex128)
            for a in (m.comp_delay, m.comp_gain):
                a.setflags(write=False)
        m._bases(np.arange(s_rows))
        return m

    def _bases(self, rows: np.ndarray) -> None:
        n = self.shape.shape[-1]
        f = freq_weights(n)[0]
        wgt = leak_fit_weight(n)
        if self.b1 is None:
            s_rows = self.shape.shape[0]
            self.b1 = np.zeros((s_rows, n), np.complex128)
            self.b2 = np.zeros((s_rows, n), np.complex128)
            self.b1w = np.zeros((s_rows, n), np.complex128)
            self.b2w = np.zeros((s_rows, n), np.complex128)
            # the Gram matrices hold |b1|² = |shape|² only: they do not depend on the anchor,
            # so they are computed once here and never on re-anchoring
            p = np.abs(self.shape) ** 2
            d = -1j * TWO_PI * f
            self.gram, self.gram_inv = _gram(p * wgt, d)
            self.gram_flat, self.gram_inv_flat = _gram(p, d)
        b1 = self.shape[rows] * np.conj(phase_ramp(self.anchor[rows], n))
        b2 = b1 * (-1j * TWO_PI * f)
        self.b1[rows], self.b2[rows] = b1, b2
        self.b1w[rows], self.b2w[rows] = wgt * np.conj(b1), wgt * np.conj(b2)
        self._conj.clear()
        self._single.clear()

    def copy(self) -> LeakageModel:
        """An independent copy (bases and their cached conversions shared read-only,
        coefficients copied; :meth:`reanchor` gives a copy its own bases first)."""
        self._fresh()
        return LeakageModel(self.shape, self.anchor.copy(), self.active.copy(), self.c1.copy(),
                            self.c2.copy(), self.b1, self.b2, self.b1w, self.b2w,
                            self.gram_inv, self.gram_inv_flat, self.gram, self.gram_flat,
                            self.tau0, self.comp_delay, self.comp_gain, self._single,
                            self._conj)

    @property
    def tau(self) -> np.ndarray:
        """Fitted delays ``[S]`` in samples (anchor + first-order shift)."""
        safe = np.where(self.c1 == 0, 1.0, self.c1)
        return self.anchor + np.where(self.c1 == 0, 0.0, (self.c2 / safe).real)

    @property
    def amp(self) -> np.ndarray:
        """Fitted complex amplitudes ``[S]`` (calibrated tap units)."""
        return self.c1

    def spectra(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Model spectra ``[len(rows), N]`` complex128 (all rows if None)."""
        self._fresh()
        r = np.arange(self.c1.size) if rows is None else rows
        return self.c1[r, None] * self.b1[r] + self.c2[r, None] * self.b2[r]

    def fit_subtract(self, resid: np.ndarray, rows: np.ndarray, *, weighted: bool = True
                     ) -> None:
        """Re-fit the leakage of ``rows`` on ``resid[rows]`` + its current model and leave
        ``resid[rows]`` = data − new model (in place; complex64 or complex128).

        ``weighted``: Hann-weighted LS (robust while nearby echoes are not yet modelled);
        ``False``: plain LS, the objective the echo fits minimise too, so alternating
        between them converges to the joint fit."""
        if rows.size == 0:
            return
        self._fresh()
        full = rows.size == resid.shape[0] and bool(np.all(rows == np.arange(rows.size)))
        sel = slice(None) if full else rows
        # the projections in double precision (the leakage stands ~110 dB above the noise),
        # the updates in the residual's own precision
        b1, b2 = (self._single_bases()[:2] if resid.dtype == np.complex64
                  else (self.b1, self.b2))
        b1, b2 = b1[sel], b2[sel]
        proj = self._projection_bases(weighted)[sel]  # [rows, 2, N] complex128
        gram_inv = (self.gram_inv if weighted else self.gram_inv_flat)[rows]
        gram = (self.gram if weighted else self.gram_flat)[rows]
        x = resid[sel]  # a view when every row is fitted: updated in place
        o1, o2 = self.c1[rows], self.c2[rows]
        g00, g01, g10, g11 = gram[:, 0, 0], gram[:, 0, 1], gram[:, 1, 0], gram[:, 1, 1]
        # (weighted) LS on data = x + old model: r = Bᴴ·W·data = Bᴴ·W·x + G·c_old, both
        # projections in one pass, in double precision (einsum casts complex64 x in place
        # of a complex128 copy of it)
        r = np.einsum("skn,sn->sk", proj, x)
        r0 = r[:, 0] + (g00 * o1 + g01 * o2)
        r1 = r[:, 1] + (g10 * o1 + g11 * o2)
        c0 = gram_inv[:, 0, 0] * r0 + gram_inv[:, 0, 1] * r1
        c1_ = gram_inv[:, 1, 0] * r0 + gram_inv[:, 1, 1] * r1
        # keep the physical model — gain, phase and a *real* delay shift δ = Re(c2/c1):
        # the free imaginary part would let the leakage absorb part of an echo 1–2 taps away
        nz = c0 != 0
        dl = np.where(nz, (c1_ / np.where(nz, c0, 1.0)).real, 0.0)
        # the coupling path drifts by picoseconds: a larger shift means the fit is pulling
        # in a near echo, so the total shift from the calibrated delay is bounded
        base = self.anchor[rows] - self.tau0[rows]
        np.clip(dl, -MAX_DRIFT_SAMPLES - base, MAX_DRIFT_SAMPLES - base, out=dl)
        num = r0 + dl * r1
        den = g00 + dl * (g01 + g10) + dl * dl * g11
        c1 = num / den.real
        c2 = c1 * dl
        d = np.empty((rows.size, 2), x.dtype)
        d[:, 0] = c1 - o1
        d[:, 1] = c2 - o2
        x -= d[:, 0, None] * b1
        x -= d[:, 1, None] * b2
        if not full:
            resid[rows] = x
        self.c1[rows], self.c2[rows] = c1, c2

    def reanchor(self, resid: np.ndarray, rows: np.ndarray) -> None:
        """Re-linearise rows whose delay moved more than :data:`REANCHOR_SAMPLES` from the
        anchor: add the model back, rebuild the bases at the new delay, re-fit."""
        self._fresh()
        shift = self.tau[rows] - self.anchor[rows]
        far = rows[np.abs(shift) > REANCHOR_SAMPLES]
        if far.size == 0:
            return
        resid[far] += self.spectra(far).astype(resid.dtype)
        self.move_anchor(far, self.tau[far])
        self.c1[far], self.c2[far] = 0.0, 0.0
        self.fit_subtract(resid, far)

    def move_anchor(self, rows: np.ndarray, anchor: np.ndarray, *, lazy: bool = False
                    ) -> None:
        """Anchor ``rows`` at the delays ``anchor`` (samples) and rebuild their bases; the
        coefficients are left as they are (the caller gives them for the new anchor).
        ``lazy``: rebuild the bases only when the model is next used (spectra, fits,
        copies): the echo detector hands back a model whose bases a caller may never need."""
        self._fresh()
        self.anchor = self.anchor.copy()
        self.anchor[rows] = anchor
        self._stale = np.asarray(rows)
        if not lazy:
            self._fresh()

    def _fresh(self) -> None:
        """Rebuild the bases of rows re-anchored lazily (:meth:`move_anchor`)."""
        rows, self._stale = self._stale, None
        if rows is None or rows.size == 0:
            return
        # own copies of every basis array before rebuilding rows: the originals are shared
        # with the calibration's cached model (and so with every later sweep)
        # (the Gram matrices do not depend on the anchor and stay shared)
        self.b1, self.b2, self.b1w, self.b2w = (
            self.b1.copy(), self.b2.copy(), self.b1w.copy(), self.b2w.copy())
        self._conj = {}
        self._single = []
        self._bases(rows)

    def _projection_bases(self, weighted: bool) -> np.ndarray:
        """The conjugate bases of the (Hann-weighted or plain) projections stacked,
        complex128 ``[S, 2, N]``; cached with the bases."""
        self._fresh()
        key = "proj_w" if weighted else "proj"
        c = self._conj.get(key)
        if c is None:
            c = (np.stack([self.b1w, self.b2w], axis=1) if weighted
                 else np.conj(np.stack([self.b1, self.b2], axis=1)))
            c.setflags(write=False)
            self._conj[key] = c
        return c

    def _single_bases(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        self._fresh()
        if not self._single:
            self._single.extend(a.astype(np.complex64)
                                for a in (self.b1, self.b2, self.b1w, self.b2w))
        return tuple(self._single)  # type: ignore[return-value]


def _gram(power: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gram matrices ``[S, 2, 2]`` of the bases (b1, b2 = d·b1) under the spectral weight
    folded into ``power`` = weight·|b1|² ``[S, N]`` (d = −j2πf ``[N]``), and their inverses."""
    g = np.empty(power.shape[:1] + (2, 2), np.complex128)
    g[:, 0, 0] = power.sum(axis=-1)
    g[:, 0, 1] = power @ d
    g[:, 1, 0] = power @ np.conj(d)
    g[:, 1, 1] = power @ (np.abs(d) ** 2)
    g_inv = np.linalg.inv(g)
    g.setflags(write=False)
    g_inv.setflags(write=False)
    return g, g_inv
