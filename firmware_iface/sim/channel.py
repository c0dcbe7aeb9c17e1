"""The loopback radio's channel: from one period of the sounding sequence to the int16
samples of one sector dwell.

Signal chain for sector k of a node (all exact in the frequency domain, since the input
is periodic with period N and every path is shorter than N / f_s):

    X[n]  = FFT(x) · sqrt(P_tx)                       x scaled to unit mean power
    H_k[n] = Σ_p g_p · sqrt(G_tx(dep_p) · G_k(arr_p)) · exp(-j 2π f_n τ_p)      (paths)
           + c_k(t) · exp(-j 2π f_n τ_leak)                                     (leakage)
    Y_k[n] = X[n] · H_k[n] · exp(-j 2π f_n τ_sys) · W[n]                        (pipeline
                                                  delay, RX filter W over ±B/2)
    y(t)  = IFFT(Y_k), repeated for every period, + complex thermal noise kT·F·B
    codes = clip(round(y · sqrt(G_rx / P_fs) · 32767), int16)

``f_n`` is the baseband frequency of FFT bin n, so a fractional delay is an exact
band-limited delay. The TX sends the sequence continuously, so in steady state the
received signal is periodic and the circular synthesis is exact; an echo longer than
N / f_s aliases onto the next period, as it does on the hardware (the sequence's
unambiguous range). When f_s > B the noise is filtered by the same RX filter. The first period after a sector change carries the switch transient
(the RF switch settles over :data:`SWITCH_SETTLE_S`), which is why the DSP discards it.
The leakage coefficient ``c_k(t)`` drifts slowly in gain and phase with the device's sample
clock ``t = start_sample / f_s``, so a calibration must be re-fitted to follow it.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from sectormap.firmware_iface.base import (
    ADC_FULL_SCALE_CODE,
    ADC_FULL_SCALE_DBM,
    BOLTZMANN_J_PER_K,
    DEFAULT_LEAKAGE_DELAY_S,
    DEFAULT_LEAKAGE_ISOLATION_DB,
    DEFAULT_SYSTEM_DELAY_S,
    N_SECTORS,
    REFERENCE_TEMPERATURE_K,
    SPEED_OF_LIGHT_M_S,
    Capture,
    CaptureFlags,
    ConfigError,
    RadioConfig,
)
from sectormap.firmware_iface.sim.antenna import OmniAntenna, SectorAntennas, wrap_deg
from sectormap.firmware_iface.sim.errors import SceneError
from sectormap.firmware_iface.sim.propagation import DEFAULT_MAX_ORDER, trace_paths
from sectormap.firmware_iface.sim.scene import NodePlacement, Scene

log = logging.getLogger(__name__)

SWITCH_SETTLE_S = 150e-9  # SP8T settling: samples before this are a transient
LEAKAGE_SECTOR_SPREAD_DB = 3.0  # per-sector spread of the TX->RX coupling
LEAKAGE_DRIFT_DB = 0.3  # slow gain wander of the leakage (peak)
LEAKAGE_DRIFT_PERIOD_S = 23.0
LEAKAGE_PHASE_DRIFT_DEG_PER_S = 2.0


@dataclass(frozen=True)
class DwellResult:
    """Samples of one sector dwell: ``iq`` int16 ``[n_periods * N, 2]`` (I, Q)."""

    iq: np.ndarray = field(repr=False)
    clipped: bool
    clip_count: int

    @property
    def flags(self) -> CaptureFlags:
        return CaptureFlags.CLIPPED if self.clipped else CaptureFlags.NONE


@dataclass(frozen=True)
class Truth:
    """Ground truth of a simulated node, for tests and evaluation.

    ``walls_node1_m``: (x_left, x_right, y_bottom, y_top) in node 1's frame (node 1 at the
    origin, axes of the room frame); ``poses``: every node of the pair in node 1's frame as
    (node_id, x_m, y_m, heading_deg); ``wall_distances_m``: this node's perpendicular
    distances to (left, right, bottom, top); ``placement``: this node in the room frame.
    """

    node_id: int
    walls_node1_m: tuple[float, float, float, float]
    poses: tuple[tuple[int, float, float, float], ...]
    wall_distances_m: tuple[float, float, float, float]
    placement: NodePlacement
    room_size_m: tuple[float, float]


class ChannelSimulator:
    """The simulated radio channel of one node of one pair placement of a scene.

    ``pair`` picks the placement (``scene.pair(pair)``), ``node`` (1 or 2) the node in it.
    ``seed`` makes noise and leakage deterministic: the same seed, sector and
    ``start_sample`` always give the same samples, whatever the call order.
    ``headings_deg`` (node 1's, node 2's; deg CCW from the room's +x) turns the pair's nodes
    in place instead of the scene's headings (the truth's poses follow).
    """

    def __init__(self, scene: Scene, radio: RadioConfig | None = None, pair: int = 0,
                 node: int = 1, seed: int = 0, *,
                 leakage_isolation_db: float = DEFAULT_LEAKAGE_ISOLATION_DB,
                 leakage_delay_s: float = DEFAULT_LEAKAGE_DELAY_S,
                 system_delay_s: float = DEFAULT_SYSTEM_DELAY_S,
                 max_order: int = DEFAULT_MAX_ORDER,
                 sectors: SectorAntennas | None = None, tx_antenna: OmniAntenna | None = None,
                 noise: bool = True,
                 headings_deg: tuple[float, float] | None = None) -> None:
        if node not in (1, 2):
            raise ConfigError(f"node must be 1 or 2, got {node!r}", key="node", value=node)
        self.scene = scene
        self.radio = radio or RadioConfig()
        self.node_id = node
        self.pair_index = pair
        self.seed = int(seed)
        self.noise_enabled = noise
        placements = self._placements(scene, pair)
        if headings_deg is not None:
            placements = _with_headings(placements, headings_deg)
        self.placement = placements[node - 1]
        if sectors is None and scene.antenna is not None:
            sectors = SectorAntennas(scene.antenna.sector_peak_gain_dbi,
                                     scene.antenna.sector_beamwidth_deg,
                                     scene.antenna.sector_elevation_beamwidth_deg,
                                     scene.antenna.sidelobe_db)
        if tx_antenna is None and scene.antenna is not None:
            tx_antenna = OmniAntenna(scene.antenna.tx_null_fill_db)
        self.sectors = sectors or SectorAntennas()
        self.tx_antenna = tx_antenna or OmniAntenna()
        self.system_delay_s = float(system_delay_s)
        self.leakage_delay_s = float(leakage_delay_s)
        self.leakage_isolation_db = float(leakage_isolation_db)

        if scene.external_paths is not None:
            carrier = scene.external_paths.carrier_hz
            if abs(carrier - self.radio.carrier_hz) > 1e-6 * self.radio.carrier_hz:
                raise SceneError(f"{scene.source}: the paths were traced at carrier_hz = "
                                 f"{carrier:g}, the radio runs at {self.radio.carrier_hz:g}; "
                                 "trace at the radio's carrier", key="carrier_hz", value=carrier)
            self.paths = scene.external_paths.node_paths(pair, node)
        else:
            _warn_outside_material_range(scene, self.radio.carrier_hz)
            self.paths = trace_paths(scene, self.placement, self.radio.carrier_hz, max_order)
        self.truth = self._truth(placements)

        r = self.radio
        n = r.sequence_length
        self.freq_hz = np.fft.fftfreq(n, 1.0 / r.sample_rate_hz)
        self.band_mask = (np.abs(self.freq_hz) <= r.bandwidth_hz / 2 * (1 + 1e-9)).astype(float)
        self.path_gains = self._sector_path_gains()  # [8, P] complex, antennas applied
        delays = np.array([p.delay_s for p in self.paths])
        steer = np.exp(-2j * np.pi * self.freq_hz[None, :] * delays[:, None]) \
            if len(delays) else np.zeros((0, n), complex)
        self.h_paths = self.path_gains @ steer  # [8, N]: path response, no system delay

        coupling_rng = np.random.default_rng([self.seed, node, 0xC0])
        spread = 10 ** (coupling_rng.normal(0, LEAKAGE_SECTOR_SPREAD_DB / 2, N_SECTORS) / 20)
        phase = coupling_rng.uniform(0, 2 * np.pi, N_SECTORS)
        self.leakage_coupling = 10 ** (-self.leakage_isolation_db / 20) * spread * np.exp(1j * phase)
        self._leak_phase0 = coupling_rng.uniform(0, 2 * np.pi)
        self.h_leak = np.exp(-2j * np.pi * self.freq_hz * self.leakage_delay_s)  # [N]
        self.sys_phase = np.exp(-2j * np.pi * self.freq_hz * self.system_delay_s) * self.band_mask

        tx_mw = 10 ** (r.tx_power_dbm / 10)
        self._rx_volts_to_codes = math.sqrt(10 ** (r.rx_gain_db / 10) / 10 ** (ADC_FULL_SCALE_DBM / 10)
                                            ) * ADC_FULL_SCALE_CODE
        self.adc_scale = math.sqrt(tx_mw) * self._rx_volts_to_codes
        self.noise_power_mw = (BOLTZMANN_J_PER_K * REFERENCE_TEMPERATURE_K
                               * 10 ** (r.noise_figure_db / 10) * r.bandwidth_hz * 1e3)
        self._settle_samples = int(math.ceil(SWITCH_SETTLE_S * r.sample_rate_hz))
        # noise over the whole sampled band at density kTF; the RX filter keeps the bins in
        # band (when f_s == B there is nothing to filter)
        self._noise_needs_filter = bool(np.any(self.band_mask == 0.0))
        self._noise_sigma_codes = math.sqrt(
            BOLTZMANN_J_PER_K * REFERENCE_TEMPERATURE_K * 10 ** (r.noise_figure_db / 10)
            * (r.sample_rate_hz if self._noise_needs_filter else r.bandwidth_hz) * 1e3 / 2
        ) * self._rx_volts_to_codes
        self._cache_key: bytes | None = None
        self._cache_x: np.ndarray | None = None

    @property
    def noise_sigma_codes(self) -> float:
        """Standard deviation (ADC codes) of each of I and Q of the generated white noise,
        before the RX filter (equal to the in-band noise when f_s == B)."""
        return self._noise_sigma_codes

    def without_room(self) -> ChannelSimulator:
        """The same node, radio, seed and leakage with no propagation paths: the setup of a
        calibration measurement (leakage, system delay, noise and ADC only), as with the
        antennas on an absorber."""
        twin = copy.copy(self)
        twin.paths = []
        twin.path_gains = np.zeros((N_SECTORS, 0), complex)
        twin.h_paths = np.zeros_like(self.h_paths)
        twin._cache_key = None
        return twin

    def sweep_captures(self, tx_period: np.ndarray, sweep_id: int, start_sample: int,
                       sectors: tuple[int, ...] = tuple(range(N_SECTORS))) -> list[Capture]:
        """One sweep of ci16 :class:`Capture` values straight from the channel model (the
        node's simulated devices and protocol are bypassed; for DSP studies and
        benchmarks): a dwell of ``discard_periods + periods`` periods per sector in
        ``sectors``, each following the last from device sample ``start_sample``, stamped
        on the device clock (``timestamp_s`` = end of the dwell / sample rate)."""
        radio = self.radio
        n = radio.sequence_length
        per = radio.discard_periods + radio.periods
        caps = []
        for i, sector in enumerate(sectors):
            start = start_sample + i * per * n
            res = self.dwell(tx_period, sector, per, start_sample=start)
            caps.append(Capture(
                node_id=self.node_id, sector=sector, sweep_id=sweep_id,
                capture_id=sweep_id * len(sectors) + i, sample_offset=start,
                timestamp_s=(start + per * n) / radio.sample_rate_hz,
                sample_rate_hz=radio.sample_rate_hz, format="ci16", period_length=n,
                periods=radio.periods, discard_periods=radio.discard_periods,
                full_scale=float(ADC_FULL_SCALE_CODE), samples=res.iq, flags=res.flags))
        return caps

    # --- construction helpers ------------------------------------------------------------
    @staticmethod
    def _placements(scene: Scene, pair: int) -> tuple[NodePlacement, NodePlacement]:
        if scene.external_paths is not None:
            return scene.external_paths.placements(pair)
        return scene.pair(pair)

    def _truth(self, placements: tuple[NodePlacement, NodePlacement]) -> Truth:
        room = self.scene.room
        p1 = placements[0]
        d1 = room.wall_distances(p1.x_m, p1.y_m)
        walls = (-d1[0], d1[1], -d1[2], d1[3])
        poses = tuple((i + 1, p.x_m - p1.x_m, p.y_m - p1.y_m, p.heading_deg)
                      for i, p in enumerate(placements))
        me = self.placement
        return Truth(self.node_id, walls, poses, room.wall_distances(me.x_m, me.y_m), me,
                     (walls[1] - walls[0], walls[3] - walls[2]))

    def _sector_path_gains(self) -> np.ndarray:
        if not self.paths:
            return np.zeros((N_SECTORS, 0), complex)
        heading = self.placement.heading_deg
        g = np.array([p.gain for p in self.paths])
        az = wrap_deg(np.array([p.azimuth_deg for p in self.paths]) - heading)
        el = np.array([p.elevation_deg for p in self.paths])
        dep_el = np.array([p.departure_elevation_deg for p in self.paths])
        rx_db = self.sectors.all_gains_dbi(az, el)  # [8, P]
        tx_db = self.tx_antenna.gain_dbi(dep_el)[None, :]
        return g[None, :] * 10 ** ((rx_db + tx_db) / 20)

    # --- the radio interface -------------------------------------------------------------
    def leakage_gain(self, sector: int, start_sample: int) -> complex:
        """Leakage coefficient of ``sector`` at device sample ``start_sample`` (drifting)."""
        t = start_sample / self.radio.sample_rate_hz
        drift_db = LEAKAGE_DRIFT_DB * math.sin(2 * math.pi * t / LEAKAGE_DRIFT_PERIOD_S
                                               + self._leak_phase0)
        phase = math.radians(LEAKAGE_PHASE_DRIFT_DEG_PER_S) * t
        return complex(self.leakage_coupling[sector] * 10 ** (drift_db / 20) * np.exp(1j * phase))

    def _tx_spectrum(self, tx_period: np.ndarray) -> np.ndarray:
        x = np.asarray(tx_period)
        n = self.radio.sequence_length
        if x.shape != (n,):
            raise ConfigError(f"tx_period must have shape ({n},) (the sequence length), got "
                              f"{x.shape}", key="tx_period", value=x.shape)
        key = x.tobytes()
        if key != self._cache_key:
            x = x.astype(np.complex128)
            power = float(np.mean(np.abs(x) ** 2))
            if not math.isfinite(power) or power <= 0:
                raise ConfigError("tx_period has no power (all zero or not finite)",
                                  key="tx_period", value=power)
            self._cache_x = np.fft.fft(x / math.sqrt(power))
            self._cache_key = key
        return self._cache_x

    def rx_period(self, tx_period: np.ndarray, sector: int, start_sample: int = 0) -> np.ndarray:
        """Noise-free received period of ``sector`` in ADC codes (complex128, ``[N]``),
        leakage and system delay included, before quantisation."""
        if not (isinstance(sector, int | np.integer) and 0 <= sector < N_SECTORS):
            raise ConfigError(f"sector must be 0..{N_SECTORS - 1}, got {sector!r}",
                              key="sector", value=sector)
        spectrum = self._tx_spectrum(tx_period)
        h = self.h_paths[sector] + self.leakage_gain(sector, start_sample) * self.h_leak
        return np.fft.ifft(spectrum * h * self.sys_phase) * self.adc_scale

    def dwell(self, tx_period: np.ndarray, sector: int, n_periods: int,
              start_sample: int = 0) -> DwellResult:
        """Samples of one dwell of ``n_periods`` periods on ``sector`` starting at device
        sample ``start_sample`` (see module doc). Returns int16 ``[n_periods * N, 2]``."""
        if not (isinstance(n_periods, int | np.integer) and n_periods >= 1):
            raise ConfigError(f"n_periods must be an integer >= 1, got {n_periods!r}",
                              key="n_periods", value=n_periods)
        y = self.rx_period(tx_period, sector, start_sample).astype(np.complex64)
        n = y.size
        total = n * int(n_periods)
        out = np.empty((total, 2), dtype=np.float32)
        if self.noise_enabled:
            rng = np.random.Generator(np.random.PCG64([self.seed, self.node_id, sector,
                                                       int(start_sample)]))
            rng.standard_normal(out.shape, dtype=np.float32, out=out)
            out *= np.float32(self._noise_sigma_codes)
            if self._noise_needs_filter:
                self._band_limit(out, n, int(n_periods))
        else:
            out[:] = 0.0
        view = out.reshape(n_periods, n, 2)
        view[..., 0] += y.real
        view[..., 1] += y.imag
        # switch transient: the RF path opens gradually over the settling time
        s = min(self._settle_samples, total)
        ramp = np.linspace(0.0, 1.0, s, endpoint=False, dtype=np.float32) ** 2
        out[:s] *= ramp[:, None]
        np.rint(out, out=out)
        clip_count = int(np.count_nonzero((out > ADC_FULL_SCALE_CODE) | (out < -ADC_FULL_SCALE_CODE - 1)))
        np.clip(out, -ADC_FULL_SCALE_CODE - 1, ADC_FULL_SCALE_CODE, out=out)
        return DwellResult(out.astype(np.int16), clip_count > 0, clip_count)

    def _band_limit(self, out: np.ndarray, n: int, n_periods: int) -> None:
        """Apply the RX filter to noise ``out`` float32 ``[n_periods * n, 2]`` in place,
        period block by period block (exact power spectrum within each block)."""
        z = out.view(np.complex64).reshape(n_periods, n)
        spectrum = np.fft.fft(z, axis=1)
        spectrum *= self.band_mask[None, :]
        z[:] = np.fft.ifft(spectrum, axis=1)

    def ideal_cir(self, sector: int, n_taps: int) -> np.ndarray:
        """Noise-free band-limited CIR of ``sector``: complex128 ``[n_taps]``, tap m at
        round-trip delay m / f_s, ``|tap|**2`` the path power gain relative to TX power
        (antenna gains included), without leakage and system delay."""
        if not (isinstance(sector, int | np.integer) and 0 <= sector < N_SECTORS):
            raise ConfigError(f"sector must be 0..{N_SECTORS - 1}, got {sector!r}",
                              key="sector", value=sector)
        n = self.radio.sequence_length
        if not 1 <= n_taps <= n:
            raise ConfigError(f"n_taps must be 1..{n}, got {n_taps!r}", key="n_taps", value=n_taps)
        return np.fft.ifft(self.h_paths[sector] * self.band_mask)[:n_taps]

    def path_delays_m(self, kinds: tuple[str, ...] | None = None) -> list[tuple[str, float]]:
        """(label, one-way range c·τ/2 in m) of the paths, optionally of some kinds only."""
        return [(p.label, p.delay_s * SPEED_OF_LIGHT_M_S / 2) for p in self.paths
                if kinds is None or p.kind in kinds]


def _warn_outside_material_range(scene: Scene, carrier_hz: float) -> None:
    """Log once per material whose ITU-R P.2040 fit does not cover the carrier."""
    used = {m.name: m for m in scene.room.materials.values()}
    used.update({d.material.name: d.material for d in scene.room.doors})
    used.update({b.material.name: b.material for b in scene.furniture})
    f_ghz = carrier_hz / 1e9
    for m in used.values():
        lo, hi = m.range_ghz
        if not lo <= f_ghz <= hi and m.name not in _WARNED_MATERIALS:
            _WARNED_MATERIALS.add(m.name)
            log.warning("material %r: its ITU-R P.2040 fit covers %g-%g GHz, not %g GHz; "
                        "reflection coefficients are extrapolated", m.name, lo, hi, f_ghz)


_WARNED_MATERIALS: set[str] = set()


def _with_headings(placements: tuple[NodePlacement, NodePlacement],
                   headings_deg: tuple[float, float]) -> tuple[NodePlacement, NodePlacement]:
    """The placements turned to ``headings_deg`` (deg, CCW from the room's +x; one per
    node), positions unchanged; :class:`ConfigError` for a value that is not finite."""
    if len(headings_deg) != 2:
        raise ConfigError(f"headings_deg must have one heading per node (2), got "
                          f"{headings_deg!r}", key="headings_deg", value=headings_deg)
    for h in headings_deg:
        if not (isinstance(h, int | float | np.floating) and math.isfinite(h)):
            raise ConfigError(f"headings_deg must be finite numbers, got {headings_deg!r}",
                              key="headings_deg", value=headings_deg)
    return (dataclasses.replace(placements[0], heading_deg=float(headings_deg[0])),
            dataclasses.replace(placements[1], heading_deg=float(headings_deg[1])))


def pair_simulators(scene: Scene, radio: RadioConfig | None = None, pair: int = 0,
                    seed: int = 0, **kwargs) -> tuple[ChannelSimulator, ChannelSimulator]:
    """The two nodes' simulators of one pair placement (node 1 and node 2); ``kwargs`` go
    to :class:`ChannelSimulator` (e.g. ``headings_deg`` to turn the nodes)."""
    if not isinstance(scene, Scene):
        raise SceneError("scene must be a Scene (see load_scene)", key="scene", value=scene)
    return (ChannelSimulator(scene, radio, pair, 1, seed, **kwargs),
            ChannelSimulator(scene, radio, pair, 2, seed, **kwargs))
