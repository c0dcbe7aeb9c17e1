"""Evaluation: simulator → echoes → estimator over many node pairs, with the paper's
statistics (its Figs. 5 and 6).

Statistics per pair:

* relative room-dimension error, horizontal (x extent, width) and vertical (y extent,
  length): ``|est − true| / true``;
* node-to-wall absolute error: ``|d_est − d_true|`` for each of the 4 walls of each node.

A wall the estimator could not place (NaN) counts as an infinite error: the percentiles are
honest about failures.

Chains (``chain``):

* ``"full"`` (default: what a survey runs): simulated dwells (int16 ADC samples with
  leakage, system delay, switch transient) → :func:`sectormap.dsp.process_sweep` →
  estimator.
* ``"cir"`` (fast): the simulator's noise-free band-limited CIR per sector
  (``ChannelSimulator.ideal_cir``) plus complex Gaussian noise at the post-correlation level
  of the configured radio (thermal kT·F·B at the RX over the TX power, divided by the
  processing gain N·M), then :mod:`.cir_echoes`. Leakage and its calibration residue and the
  ADC are not modelled on this path.

Scenarios besides the scene files: ``random-rooms`` and ``random-furnished`` (a new room
per pair from :mod:`sectormap.firmware_iface.sim.generate`), ``empty-room``. Seeds: pair
``i`` of an evaluation with seed ``K`` uses noise seed ``K + i`` and, for
``random-furnished``, room seed ``K + i``; the seed sets (:data:`SEED_SETS`: ``tune`` =
seeds 0–999, ``heldout`` = from 1 000 000 on) keep tuning and reporting apart.

Besides the paper's statistics the summary has ``near_wall_error_m`` (node-to-wall errors
of the walls 0.3–0.7 m from their node, from each pair's truth) and the wall errors of the
maps the estimator did not flag (``unflagged_wall_error_m``: the requirement is that no
wall of an unflagged map is off by more than :data:`UNFLAGGED_WALL_LIMIT_M`) and of those
it flagged (``flagged_wall_error_m``).

Headings (``headings``): ``None`` keeps the scene's; ``"random"`` turns each node of pair
``i`` to a uniform heading (seeded by ``seed + i``); a number turns both nodes to it (22.5°:
every wall normal on a sector boundary); ``"scene"`` keeps the scenario file's per-pair
``heading_deg`` but hides them from the estimator like the others. The estimator is then told only node 2's pose
relative to node 1 (node 1's heading unknown, :class:`NodePose`) unless
``known_headings``; the map it returns is named from its own heading, so the truth is
turned by the quarter turns that bring the true heading nearest the estimated one
(:func:`sectormap.estimator.geometry.turn_walls`) and ``heading_error_deg`` is the
difference within ±45°.

Relative pose (``relative_pose``, with ``headings`` and node 1's heading unknown):
``"unknown"`` tells the estimator nothing of node 2's pose (:class:`NodePose` all None);
``"guess"`` gives it a coarse :class:`PoseGuess` too, the truth (node 1's own frame)
perturbed by a seeded Gaussian error of :data:`GUESS_ERROR_SIGMA_M` per axis and
:data:`GUESS_ERROR_SIGMA_DEG`, stated with the guess's default σ. ``node2_position_error_m``
and ``node2_heading_error_deg`` compare the found pose with the truth in the map's naming.

``rtt_binning="floor"`` reproduces the paper's data: each path's delay is binned *down*
into its 1/f_s tap (as the WHERE2 ray tracer's CIRs are) instead of band-limited, so the
strongest tap's RTT and RTT + 1/BW bracket the true delay.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sectormap.dsp import (
    DetectorConfig,
    SequenceSpec,
    detect_echoes,
    make_correlator,
    measure_calibration,
    paper_rule,
    process_sweep,
)
from sectormap.dsp.types import CIR, SectorEchoes
from sectormap.estimator import METHODS, cir_echoes, estimate
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import (
    quarter_turns,
    turn_wall_distances,
    turn_walls,
    wrap_deg,
)
from sectormap.estimator.types import WALL_NAMES, MapQuality, NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError, RadioConfig, SectormapError
from sectormap.firmware_iface.sim.channel import pair_simulators
from sectormap.firmware_iface.sim.generate import (  # noqa: F401  (random_room: re-exported)
    NEAR_WALL_M,
    RANDOM_FURNITURE_MATERIALS,
    RANDOM_HEIGHT_M,
    RANDOM_LENGTH_M,
    RANDOM_WALL_MATERIALS,
    RANDOM_WIDTH_M,
    SEED_SETS,
    furnished_room,
    random_room,
)
from sectormap.firmware_iface.sim.scene import load_scene, scene_from_dict

log = logging.getLogger(__name__)

RTT_BINNINGS = ("none", "floor")
CHAINS = ("cir", "full")
DEFAULT_CHAIN = "full"  # the live chain: simulated ADC dwells → DSP → estimator
EXTRA_SCENARIOS = ("random-rooms", "random-furnished", "empty-room")
DETECTORS = ("builtin", "dsp")
DSP_MAX_ECHOES = 16
DEFAULT_N_TAPS = 96  # 144 m of one-way range: every room path and its pulse tail
# The paper's reference points (Figs. 5 and 6).
PAPER_REL_DIM = {"p50": 0.07, "p85": 0.15}
PAPER_WALL_ERROR_M = {"p70": 0.6, "p75": 0.7, "p95": 1.2, "max": 1.8}
# No wall of a map the estimator did not flag may be off by more than this (m).
UNFLAGGED_WALL_LIMIT_M = 1.5


@dataclass
class PairResult:
    """One pair's outcome: truth and estimate (node-1 frame, m) and the errors."""

    pair: int
    truth_walls_m: tuple[float, float, float, float]
    walls_m: tuple[float, float, float, float]
    sigma_m: tuple[float, float, float, float]
    rel_dim_error: tuple[float, float]  # (horizontal, vertical)
    wall_errors_m: list[float]  # 4 per node
    quality: int
    error: str = ""
    extras: dict = field(default_factory=dict)
    # true node-to-wall distances (m), in the order of wall_errors_m (node 1's left, right,
    # bottom, top, then node 2's); empty when the truth is unknown
    truth_wall_distances_m: list[float] = field(default_factory=list)
    # estimated − true heading of node 1 (deg, within ±45°) and its σ, when it was estimated
    heading_error_deg: float | None = None
    heading_sigma_deg: float | None = None
    # node 2's pose found (relative_pose): distance (m) and heading difference (deg, ±180)
    # from the truth in the map's naming, its σ (x m, y m, heading deg), and the position
    # error of the listed candidate nearest the truth (m)
    node2_position_error_m: float | None = None
    node2_heading_error_deg: float | None = None
    node2_pose_sigma: tuple[float, float, float] | None = None
    node2_nearest_candidate_error_m: float | None = None


def _scene_for(scenario: str, pair: int, seed: int, paths_file: str | None):
    """The scene, the pair index inside it and what the generator says about the pair
    (``random-furnished``: placement rule and trap node) for evaluation pair ``pair``."""
    if paths_file:
        return _cached_scene(paths_file), pair, {}
    if scenario == "random-rooms":
        return (scene_from_dict(random_room(seed * 100_003 + pair), f"random-room-{pair}"), 0,
                {})
    if scenario == "random-furnished":
        room = furnished_room(seed + pair)
        return room.to_scene(), 0, {"room_seed": seed + pair, "placement": room.placement,
                                    "trap_node": room.trap_node}
    if scenario == "empty-room":
        base = _cached_scene("paper-room")
        return replace(base, furniture=(), name="empty-room", _generated=[]), pair, {}
    return _cached_scene(scenario), pair, {}


_SCENES: dict = {}


def _cached_scene(name: str):
    if name not in _SCENES:
        _SCENES[name] = load_scene(name)
    return _SCENES[name]


def truth_wall_distances(scenario: str, pair: int, seed: int = 0,
                         paths_file: str | None = None) -> list[float]:
    """The true node-to-wall distances (m) of evaluation pair ``pair``: node 1's left,
    right, bottom, top, then node 2's (the order of :attr:`PairResult.wall_errors_m`)."""
    scene, index, _ = _scene_for(scenario, pair, seed, paths_file)
    nodes = (scene.external_paths.placements(index) if scene.external_paths is not None
             else scene.pair(index))
    return [float(d) for node in nodes for d in scene.room.wall_distances(node.x_m, node.y_m)]


def seed_range(seed_set: str, pairs: int) -> range:
    """The seeds (noise, and room seeds of ``random-furnished``) of ``pairs`` pairs of a
    seed set; :class:`ConfigError` when the set is unknown or has fewer seeds."""
    if seed_set not in SEED_SETS:
        raise ConfigError(f"seed_set must be one of {tuple(SEED_SETS)}, got {seed_set!r}",
                          key="seed_set", value=seed_set)
    seeds = SEED_SETS[seed_set]
    if pairs > len(seeds):
        raise ConfigError(f"seed set {seed_set!r} has {len(seeds)} seeds "
                          f"({seeds.start}..{seeds.stop - 1}), {pairs} pairs asked",
                          key="pairs", value=pairs)
    return range(seeds.start, seeds.start + pairs)


def seed_set_of(seeds: range) -> str:
    """The seed set holding every seed of ``seeds``, else ``"custom"``."""
    for name, r in SEED_SETS.items():
        if seeds.start >= r.start and seeds.stop <= r.stop:
            return name
    return "custom"


def scenario_pair_count(scenario: str, paths_file: str | None = None) -> int | None:
    """Pairs available in a scenario (None: unlimited, generated)."""
    if paths_file:
        return _cached_scene(paths_file).pair_count
    if scenario in ("random-rooms", "random-furnished"):
        return None
    if scenario == "empty-room":
        return _cached_scene("paper-room").pair_count
    return _cached_scene(scenario).pair_count


def noise_power_per_tap(sim, radio: RadioConfig) -> float:
    """Post-correlation noise power per CIR tap relative to TX power (|tap|² units):
    kT·F·B / P_tx / (N · M)."""
    tx_mw = 10 ** (radio.tx_power_dbm / 10)
    return sim.noise_power_mw / tx_mw / (radio.sequence_length * radio.periods)


def _dsp_echoes(cirs: np.ndarray, noise: float, node_id: int, sweep_id: int,
                sectors: tuple[int, ...], radio: RadioConfig) -> list[SectorEchoes]:
    """The DSP package's detector (``sectormap.dsp.detect_echoes``) on fast-chain CIRs."""
    fs = radio.sample_rate_hz
    n = radio.sequence_length
    seq = SequenceSpec("zc", n, k.DEFAULT_ZC_ROOT)
    pulse = _pulse(seq, fs)
    cir = CIR(node_id=node_id, sweep_id=sweep_id, sectors=sectors, sample_rate_hz=fs,
              taps=cirs.astype(np.complex64), delay_s=np.arange(n) / fs,
              noise_power=np.full(len(sectors), noise), flags=tuple(0 for _ in sectors))
    cfg = DetectorConfig(max_echoes=DSP_MAX_ECHOES, max_delay_s=DEFAULT_N_TAPS / fs)
    echoes, _ = detect_echoes(cir, pulse, config=cfg)
    return echoes


_PULSES: dict = {}


def _pulse(seq, fs: float) -> np.ndarray:
    key = (seq, fs)
    if key not in _PULSES:
        _PULSES[key] = make_correlator(seq, fs).pulse
    return _PULSES[key]


def node_echoes_cir(sim, method: str, rtt_binning: str, radio: RadioConfig,
                    rng: np.random.Generator, n_taps: int = DEFAULT_N_TAPS,
                    sweep_id: int = 0, sectors: tuple[int, ...] = tuple(range(k.N_SECTORS)),
                    detector: str = "dsp") -> list[SectorEchoes]:
    """The fast chain for one node: per-sector CIR + noise → echoes (see module doc).

    ``detector``: ``"dsp"`` (the DSP package's ``detect_echoes``, default) or
    ``"builtin"`` (:func:`.cir_echoes.clean_echoes`) for the band-limited robust case; the
    paper method always reads the strongest tap and floor-binned CIRs are read tap by tap."""
    noise = noise_power_per_tap(sim, radio)
    fs = radio.sample_rate_hz
    out = []
    if detector == "dsp" and method != "paper" and rtt_binning != "floor":
        n = radio.sequence_length
        rows = np.stack([sim.ideal_cir(s, n) for s in sectors])
        rows = rows + (rng.standard_normal(rows.shape) + 1j * rng.standard_normal(rows.shape)) \
            * math.sqrt(noise / 2)
        return _dsp_echoes(rows, noise, sim.node_id, sweep_id, sectors, radio)
    if rtt_binning == "floor":
        taps = np.floor(np.array([p.delay_s for p in sim.paths]) * fs).astype(int)
        keep = taps < n_taps
    for s in sectors:
        if rtt_binning == "floor":
            cir = np.zeros(n_taps, complex)
            np.add.at(cir, taps[keep], sim.path_gains[s][keep])
        else:
            cir = sim.ideal_cir(s, radio.sequence_length)
        cir = cir + (rng.standard_normal(len(cir)) + 1j * rng.standard_normal(len(cir))) \
            * math.sqrt(noise / 2)
        common = dict(node_id=sim.node_id, sweep_id=sweep_id, sector=s, sample_rate_hz=fs)
        if method == "paper":
            out.append(cir_echoes.strongest_tap_echo(cir[:n_taps], noise, **common))
        elif rtt_binning == "floor":
            out.append(cir_echoes.binned_echoes(cir, noise, **common))
        else:
            out.append(cir_echoes.clean_echoes(cir, noise, bandwidth_hz=radio.bandwidth_hz,
                                               n_taps=n_taps, **common))
    return out


def node_echoes_full(sim, method: str, radio: RadioConfig, sweep_id: int = 0, *,
                     joint_leakage: bool = True) -> list[SectorEchoes]:
    """The full chain for one node: simulated ADC dwells (leakage, system delay, switch
    transient, thermal noise, int16) → ``dsp.process_sweep`` with a calibration measured
    on the same radio with the room's paths removed (a loopback / anechoic calibration,
    system delay and gain given) → echoes; the paper method reads the DSP's strongest-peak
    rule (``dsp.paper_rule``). ``joint_leakage``: the DSP's joint fit of the leakage with
    the echoes near it (``DetectorConfig.joint_leakage``, the default); False: the
    leakage and those echoes fitted in turn, as before the joint fit existed."""
    n = radio.sequence_length
    seq = SequenceSpec("zc", n, k.DEFAULT_ZC_ROOT)
    x = seq.generate()
    cal_sim = sim.without_room()
    cal_caps = cal_sim.sweep_captures(x, sweep_id=0, start_sample=0)
    cal = measure_calibration([cal_caps], seq, system_delay_s=sim.system_delay_s,
                              system_gain=sim.adc_scale / k.ADC_FULL_SCALE_CODE)
    start = (k.N_SECTORS * (radio.discard_periods + radio.periods) * n) * (sweep_id + 1)
    caps = sim.sweep_captures(x, sweep_id=sweep_id, start_sample=start)
    detector = DetectorConfig(joint_leakage=joint_leakage)
    cir, echoes = process_sweep(caps, seq, cal, detector=detector)
    if method != "paper":
        return echoes
    out = []
    for row, (se, (rtt, _)) in enumerate(zip(echoes, paper_rule(
            cir, bandwidth_hz=radio.bandwidth_hz), strict=True)):
        tap = int(round(rtt * radio.sample_rate_hz))
        one = cir_echoes.strongest_tap_echo(
            cir.taps[row, :DEFAULT_N_TAPS], float(cir.noise_power[row]), node_id=sim.node_id,
            sweep_id=sweep_id, sector=se.sector, sample_rate_hz=radio.sample_rate_hz)
        if tap != round(one.echoes[0].rtt_s * radio.sample_rate_hz):
            log.debug("paper rule tap %d differs from the strongest of the first %d taps",
                      tap, DEFAULT_N_TAPS)
        out.append(one)
    return out


# besides a number (deg) and None (the scene's, known): "random" (seeded per pair) and
# "scene" (the scenario file's per-pair heading_deg, unknown to the estimator)
HEADING_MODES = ("random", "scene")
RELATIVE_POSE_MODES = ("unknown", "guess")
# relative_pose="guess": the guess is the truth plus a seeded error of these σ (per axis, m;
# heading, deg), a robot's rough odometry; it is stated with PoseGuess's default σ
GUESS_ERROR_SIGMA_M = 0.5
GUESS_ERROR_SIGMA_DEG = 20.0
GUESS_SEED_TAG = 0x6E55  # guess errors of pair i: Generator([seed + i, this])
HEADING_SEED_TAG = 0x4EAD  # random headings of pair i: Generator([seed + i, this])


def pair_headings(headings: str | float | None, seed: int) -> tuple[float, float] | None:
    """The two nodes' headings (deg, room frame) of a pair with noise seed ``seed``:
    ``None`` or ``"scene"`` (the scene's: ``None``), uniform in [0, 360) each
    (``"random"``) or both ``headings``."""
    if headings is None or headings == "scene":
        return None
    if headings == "random":
        rng = np.random.default_rng([seed, HEADING_SEED_TAG])
        return (float(rng.uniform(0.0, 360.0)), float(rng.uniform(0.0, 360.0)))
    return (float(headings), float(headings))


def body_frame_poses(truth_poses: Sequence[tuple[int, float, float, float]]
                     ) -> list[NodePose]:
    """The poses a robot knows when the room's orientation is unknown: node 1 at the origin
    of its own frame, heading None; node 2's position and heading relative to node 1."""
    (_, x1, y1, h1) = truth_poses[0]
    c, s = math.cos(math.radians(-h1)), math.sin(math.radians(-h1))
    out = [NodePose(truth_poses[0][0], 0.0, 0.0, None)]
    for nid, x, y, h in truth_poses[1:]:
        dx, dy = x - x1, y - y1
        out.append(NodePose(nid, c * dx - s * dy, s * dx + c * dy,
                            float(wrap_deg(h - h1))))
    return out


def pose_guess_for(body_node2: NodePose, seed: int) -> PoseGuess:
    """The coarse guess of node 2's pose of the pair with noise seed ``seed``: its true pose
    in node 1's own frame (``body_node2``) plus a seeded error of
    :data:`GUESS_ERROR_SIGMA_M` per axis and :data:`GUESS_ERROR_SIGMA_DEG`."""
    rng = np.random.default_rng([seed, GUESS_SEED_TAG])
    ex, ey = rng.normal(0.0, GUESS_ERROR_SIGMA_M, 2)
    eh = rng.normal(0.0, GUESS_ERROR_SIGMA_DEG)
    return PoseGuess(body_node2.node_id, body_node2.x_m + float(ex), body_node2.y_m + float(ey),
                     float(wrap_deg(body_node2.heading_deg + float(eh))))


def evaluate_pair(scenario: str, pair: int, method: str, *, rtt_binning: str = "none",
                  seed: int = 0, paths_file: str | None = None, chain: str = DEFAULT_CHAIN,
                  radio: RadioConfig | None = None, detector: str = "dsp",
                  joint_leakage: bool = True, headings: str | float | None = None,
                  known_headings: bool = False, relative_pose: str | None = None
                  ) -> PairResult:
    """Simulate, detect and estimate one pair; errors against the simulator's truth
    (module doc for ``headings``, ``known_headings`` and ``relative_pose``)."""
    radio = radio or RadioConfig()
    scene, index, info = _scene_for(scenario, pair, seed, paths_file)
    turned = pair_headings(headings, seed + pair)
    sims = pair_simulators(scene, radio, index, seed=seed + pair, headings_deg=turned)
    truth = sims[0].truth
    poses = [NodePose(nid, x, y, h) for nid, x, y, h in truth.poses]
    unknown = headings is not None and not known_headings
    guess = None
    if unknown:
        poses = body_frame_poses(truth.poses)
        if relative_pose is not None:
            if relative_pose == "guess":
                guess = pose_guess_for(poses[1], seed + pair)
            poses = [poses[0], NodePose(poses[1].node_id, None, None, None)]
    if headings is not None:  # as the simulator turned them (the scene's with "scene")
        info = {**info, "headings_deg": [float(p[3]) for p in truth.poses]}
    rng = np.random.default_rng([seed, pair, 0xE7])
    echoes: list[SectorEchoes] = []
    for sim in sims:
        if chain == "full":
            echoes += node_echoes_full(sim, method, radio, joint_leakage=joint_leakage)
        else:
            echoes += node_echoes_cir(sim, method, rtt_binning, radio, rng, detector=detector)
    tw = truth.walls_node1_m
    true_dims = (tw[1] - tw[0], tw[3] - tw[2])
    true_distances = [float(d) for sim in sims for d in sim.truth.wall_distances_m]
    try:
        m = estimate(echoes, poses, method, carrier_hz=radio.carrier_hz,
                     bandwidth_hz=radio.bandwidth_hz, pose_guess=guess)
    except EstimatorError as exc:
        failed = math.inf if relative_pose is not None else None
        return PairResult(pair, tw, (math.nan,) * 4, (math.nan,) * 4, (math.inf, math.inf),
                          [math.inf] * 8, -1, str(exc), dict(info), true_distances,
                          node2_position_error_m=failed, node2_heading_error_deg=failed)
    heading_error = heading_sigma = None
    node2: dict = {}
    truth_node_distances = [sim.truth.wall_distances_m for sim in sims]
    if unknown:
        # the map is named from the estimated heading: turn the truth to match it
        h_est = next(p.heading_deg for p in m.poses if p.node_id == 1)
        h_true = truth.poses[0][3]
        turns = quarter_turns(h_true, h_est)
        heading_error = float(wrap_deg(h_est - (h_true - 90.0 * turns)))
        heading_sigma = m.heading_sigma_deg.get(1)
        tw = turn_walls(tw, turns)
        true_dims = (tw[1] - tw[0], tw[3] - tw[2])
        truth_node_distances = [turn_wall_distances(d, turns) for d in truth_node_distances]
        true_distances = [float(d) for dist in truth_node_distances for d in dist]
        if relative_pose is not None:
            node2 = _node2_errors(m, truth.poses, turns)
            # every fitted candidate with its errors, for the per-pair rows
            info = {**info, "relative_pose_candidates": node2.pop("candidates")}
    dims = (m.width_m, m.length_m)
    rel = tuple(abs(d - t) / t if math.isfinite(d) else math.inf
                for d, t in zip(dims, true_dims, strict=True))
    errs = []
    for sim, true_d in zip(sims, truth_node_distances, strict=True):
        est = m.wall_distances_m.get(sim.node_id, (math.nan,) * 4)
        for e, t in zip(est, true_d, strict=True):
            errs.append(abs(e - t) if math.isfinite(e) else math.inf)
    if guess is not None:
        info = {**info, "pose_guess": [guess.x_m, guess.y_m, guess.heading_deg]}
    return PairResult(pair, tw, m.walls_m, m.sigma_m, rel, errs, int(m.quality),
                      extras={"notes": m.extras.get("notes", []), **info},
                      truth_wall_distances_m=true_distances, heading_error_deg=heading_error,
                      heading_sigma_deg=heading_sigma, **node2)


def _node2_errors(m: RoomMap, truth_poses: Sequence[tuple[int, float, float, float]],
                  turns: int) -> dict:
    """Node 2's found pose against the truth turned ``turns`` quarter turns into the map's
    naming: the :class:`PairResult` fields ``node2_*`` (m, deg)."""
    (_, x1, y1, _h1), (nid, x2, y2, h2) = truth_poses[0], truth_poses[1]
    x, y = x2 - x1, y2 - y1
    for _ in range(turns % 4):
        x, y = y, -x
    h = h2 - 90.0 * turns
    p2 = next(p for p in m.poses if p.node_id == nid)
    fitted = [dict(c, position_error_m=math.hypot(c["x_m"] - x, c["y_m"] - y),
                   heading_error_deg=float(wrap_deg(c["heading_deg"] - h)))
              for c in m.extras.get("relative_pose", {}).get("candidates", [])
              if c.get("score") is not None]
    sigma = m.pose_sigma.get(nid)
    return {"node2_position_error_m": math.hypot(p2.x_m - x, p2.y_m - y),
            "node2_heading_error_deg": float(wrap_deg(p2.heading_deg - h)),
            "node2_pose_sigma": tuple(float(v) for v in sigma) if sigma else None,
            "node2_nearest_candidate_error_m": min(
                (c["position_error_m"] for c in fitted), default=None),
            "candidates": fitted}


def map_errors(room_map: RoomMap, truth_walls_m: Sequence[float]) -> dict:
    """Errors of a map against the true walls (x_left, x_right, y_bottom, y_top, m):
    ``wall_error_m`` per wall (estimate − truth, ``None`` when unobserved), the largest
    absolute one, and the relative width and length errors (fractions, signed)."""
    walls = np.asarray(room_map.walls_m, dtype=float)
    truth = np.asarray(truth_walls_m, dtype=float)
    err = walls - truth
    tw, tl = truth[1] - truth[0], truth[3] - truth[2]
    return {"wall_error_m": {n: (float(e) if math.isfinite(e) else None)
                             for n, e in zip(WALL_NAMES, err, strict=True)},
            "max_abs_wall_error_m": float(np.nanmax(np.abs(err))) if
            np.isfinite(err).any() else None,
            "rel_width_error": float((room_map.width_m - tw) / tw)
            if math.isfinite(room_map.width_m) else None,
            "rel_length_error": float((room_map.length_m - tl) / tl)
            if math.isfinite(room_map.length_m) else None}


def percentiles(values: list[float], qs: dict[str, float]) -> dict[str, float]:
    """Named percentiles (``{"p50": 50, …}``, ``"max"`` = 100) of ``values``; inf stays inf."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {name: math.nan for name in qs}
    big = np.where(np.isfinite(a), a, _FAILED)  # interpolating to inf would give NaN
    out = {}
    for name, q in qs.items():
        v = float(np.percentile(big, q, method="linear"))
        out[name] = math.inf if v >= _FAILED / 2 else v
    return out


_FAILED = 1e300  # stands for a failed (infinite) error while percentiles are interpolated


def near_wall_errors(results: list[PairResult],
                     near_m: tuple[float, float] = NEAR_WALL_M) -> list[float]:
    """The node-to-wall errors (m) of the walls whose true distance to their node is within
    ``near_m`` (inclusive), over every pair whose truth is known."""
    lo, hi = near_m
    return [e for r in results
            for e, d in zip(r.wall_errors_m, r.truth_wall_distances_m, strict=False)
            if lo <= d <= hi]


def _error_stats(values: list[float]) -> dict:
    """Median, p95 and max of errors (inf for failures) and their count."""
    return {**percentiles(values, {"median": 50, "p95": 95, "max": 100}), "count": len(values)}


def _map_group_stats(group: list[PairResult], limit_m: float) -> dict:
    """Wall errors of a group of maps: their statistics, and walls / maps over ``limit_m``."""
    walls = [e for r in group for e in r.wall_errors_m]
    stats = _error_stats(walls)
    stats["walls"] = stats.pop("count")
    return {"pairs": len(group), **stats, "limit_m": limit_m,
            "walls_over_limit": sum(1 for e in walls if e > limit_m),
            "pairs_over_limit": sum(1 for r in group if max(r.wall_errors_m) > limit_m)}


def summarize(results: list[PairResult], method: str, scenario: str, rtt_binning: str,
              seed: int, chain: str, detector: str = "dsp", seed_set: str | None = None
              ) -> dict:
    """The statistics object printed by ``sectormap evaluate --json``."""
    rel_h = [r.rel_dim_error[0] for r in results]
    rel_v = [r.rel_dim_error[1] for r in results]
    rel = rel_h + rel_v
    wall = [e for r in results for e in r.wall_errors_m]
    # σ calibration: share of wall coordinates within 1σ and 2σ of the truth
    z = []
    for r in results:
        for est, s, t in zip(r.walls_m, r.sigma_m, r.truth_walls_m, strict=True):
            if math.isfinite(est) and math.isfinite(s) and s > 0:
                z.append(abs(est - t) / s)
    za = np.asarray(z)
    qrel = {"p50": 50, "p85": 85}
    qwall = {"p50": 50, "p70": 70, "p75": 75, "p95": 95, "max": 100}
    # maps: unflagged (quality 0, no failure), flagged (any MapQuality flag); failed pairs
    # (no map at all) are in neither and counted in failed_pairs
    unflagged = [r for r in results if not r.error and r.quality == 0]
    flagged = [r for r in results if not r.error and r.quality > 0]
    out = {
        "method": method, "scenario": scenario, "pairs": len(results),
        "rtt_binning": rtt_binning, "seed": seed, "chain": chain, "detector": detector,
        "seed_set": seed_set or seed_set_of(range(seed, seed + len(results))),
        "seeds": [seed, seed + len(results) - 1],
        "rel_dim_error": percentiles(rel, qrel),
        "rel_dim_error_horizontal": percentiles(rel_h, qrel),
        "rel_dim_error_vertical": percentiles(rel_v, qrel),
        "wall_error_m": percentiles(wall, qwall),
        "near_wall_error_m": {**_error_stats(near_wall_errors(results)),
                              "range_m": list(NEAR_WALL_M)},
        "unflagged_wall_error_m": _map_group_stats(unflagged, UNFLAGGED_WALL_LIMIT_M),
        "flagged_wall_error_m": _map_group_stats(flagged, UNFLAGGED_WALL_LIMIT_M),
        "failed_pairs": sum(1 for r in results if r.error),
        "flagged_pairs": sum(1 for r in results if r.quality > 0),
        "unobserved_walls": sum(1 for r in results for w in r.walls_m if not math.isfinite(w)),
        "sigma_coverage": {"within_1sigma": float(np.mean(za <= 1)) if za.size else math.nan,
                           "within_2sigma": float(np.mean(za <= 2)) if za.size else math.nan},
        "paper_reference": {"rel_dim_error": PAPER_REL_DIM, "wall_error_m": PAPER_WALL_ERROR_M},
    }
    heading = [abs(r.heading_error_deg) for r in results if r.heading_error_deg is not None]
    if heading:  # node 1's heading was estimated
        unflagged_h = [abs(r.heading_error_deg) for r in results
                       if r.heading_error_deg is not None
                       and not (r.quality & MapQuality.HEADING_UNCERTAIN)]
        hz = [abs(r.heading_error_deg) / r.heading_sigma_deg for r in results
              if r.heading_error_deg is not None and r.heading_sigma_deg
              and math.isfinite(r.heading_sigma_deg)]
        out["heading_error_deg"] = {
            **percentiles(heading, {"p50": 50, "p95": 95, "max": 100}),
            "count": len(heading),
            "flagged_pairs": sum(1 for r in results if r.quality > 0
                                 and r.quality & MapQuality.HEADING_UNCERTAIN),
            "unflagged_max": max(unflagged_h) if unflagged_h else math.nan,
            "within_1sigma": float(np.mean(np.asarray(hz) <= 1)) if hz else math.nan}
    if any(r.node2_position_error_m is not None for r in results):  # node 2's pose found
        out["node2_pose_error"] = node2_pose_summary(results)
    placements = sorted({r.extras["placement"] for r in results if "placement" in r.extras})
    if placements:  # generated rooms: the errors per placement rule
        out["by_placement"] = {}
        for name in placements:
            group = [r for r in results if r.extras.get("placement") == name]
            out["by_placement"][name] = {
                "pairs": len(group),
                "wall_error_m": percentiles([e for r in group for e in r.wall_errors_m],
                                            {"p50": 50, "p95": 95, "max": 100}),
                "near_wall_error_m": _error_stats(near_wall_errors(group)),
                "unflagged_pairs_over_limit": sum(
                    1 for r in group if not r.error and r.quality == 0
                    and max(r.wall_errors_m) > UNFLAGGED_WALL_LIMIT_M)}
    return out


def node2_pose_summary(results: list[PairResult]) -> dict:
    """Statistics of node 2's found pose over the pairs that had one (``relative_pose``):
    p50/p95/max of the position (m) and |heading| (deg) errors, over all pairs, over the pairs
    not flagged RELATIVE_POSE_AMBIGUOUS (``unflagged``) and of the candidate nearest the
    truth; the count of flagged pairs; the share of position errors within 2σ (σ the
    radial hypot(σx, σy))."""
    q = {"p50": 50, "p95": 95, "max": 100}
    rs = [r for r in results if r.node2_position_error_m is not None]

    def stats(group: list[PairResult]) -> dict:
        return {"pairs": len(group),
                "position_m": percentiles([r.node2_position_error_m for r in group], q),
                "heading_deg": percentiles([abs(r.node2_heading_error_deg) for r in group], q)}

    flagged = [r for r in rs if r.quality > 0 and r.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS]
    unflagged = [r for r in rs if not r.error and not (
        r.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS)]
    z = [r.node2_position_error_m / math.hypot(*r.node2_pose_sigma[:2]) for r in rs
         if r.node2_pose_sigma and math.isfinite(r.node2_position_error_m)
         and math.hypot(*r.node2_pose_sigma[:2]) > 0]
    return {**stats(rs), "ambiguous_pairs": len(flagged),
            "failed_pairs": sum(1 for r in rs if r.error),
            "unflagged": stats(unflagged),
            "nearest_candidate_position_m": percentiles(
                [r.node2_nearest_candidate_error_m if r.node2_nearest_candidate_error_m
                 is not None else math.inf for r in rs], q),
            "position_within_2sigma": float(np.mean(np.asarray(z) <= 2.0)) if z else math.nan}


def run_evaluation(scenario: str, pairs: int, method: str, *, rtt_binning: str = "none",
                   seed: int = 0, seed_set: str | None = None, paths_file: str | None = None,
                   chain: str = DEFAULT_CHAIN, radio: RadioConfig | None = None,
                   detector: str = "dsp", joint_leakage: bool | None = None,
                   headings: str | float | None = None, known_headings: bool = False,
                   relative_pose: str | None = None,
                   progress: Callable[[int, int, float], None] | None = None
                   ) -> tuple[dict, list[PairResult]]:
    """Evaluate ``pairs`` pairs; returns (summary dict, per-pair results).

    Pair ``i`` uses seed ``seed + i`` (noise; the room of ``random-furnished``). With
    ``seed_set`` (``"tune"`` or ``"heldout"``, :data:`SEED_SETS`) the seeds are the first
    ``pairs`` of that set instead, and ``seed`` must stay 0. ``joint_leakage`` (full chain
    only): None or True, the DSP's joint fit of the leakage with the echoes near it (its
    default); False, the leakage and those echoes fitted in turn."""
    if method not in METHODS:
        raise ConfigError(f"method must be one of {METHODS}, got {method!r}", key="method",
                          value=method)
    if rtt_binning not in RTT_BINNINGS:
        raise ConfigError(f"rtt_binning must be one of {RTT_BINNINGS}, got {rtt_binning!r}",
                          key="rtt_binning", value=rtt_binning)
    if chain not in CHAINS:
        raise ConfigError(f"chain must be one of {CHAINS}, got {chain!r}", key="chain",
                          value=chain)
    if chain == "full" and rtt_binning != "none":
        raise ConfigError("rtt_binning 'floor' bins path delays into taps, which only the "
                          "'cir' chain can do (the full chain's receiver is band-limited)",
                          key="rtt_binning", value=rtt_binning)
    if joint_leakage is not None and chain != "full":
        raise ConfigError(f"joint_leakage is a fit of the DSP's leakage model, which only the "
                          f"'full' chain runs (chain {chain!r})", key="joint_leakage",
                          value=joint_leakage)
    joint_leakage = chain == "full" and joint_leakage is not False
    if headings is not None and headings not in HEADING_MODES and not (
            isinstance(headings, int | float) and math.isfinite(headings)):
        raise ConfigError(f"headings must be one of {HEADING_MODES} or a number (deg), got "
                          f"{headings!r}", key="headings", value=headings)
    if known_headings and headings is None:
        raise ConfigError("known_headings says the estimator is told the headings set by "
                          "'headings'; give headings too", key="known_headings",
                          value=known_headings)
    if relative_pose is not None:
        if relative_pose not in RELATIVE_POSE_MODES:
            raise ConfigError(f"relative_pose must be one of {RELATIVE_POSE_MODES}, got "
                              f"{relative_pose!r}", key="relative_pose", value=relative_pose)
        if method != "robust":
            raise ConfigError(f"relative_pose {relative_pose!r}: the {method} method needs "
                              "node 2's pose given; an unknown relative pose is found by "
                              "method 'robust'", key="relative_pose", value=relative_pose)
        if headings is None or known_headings:
            raise ConfigError(f"relative_pose {relative_pose!r} needs headings with node 1's "
                              "heading unknown to the estimator (give headings, not "
                              "known_headings)", key="relative_pose", value=relative_pose)
    if method == "paper" and headings is not None and (
            not known_headings or headings == "random"
            or (headings != "scene" and float(headings) % 90.0 != 0.0)):
        raise ConfigError("the paper method needs known, wall-aligned headings (multiples "
                          f"of 90°); headings {headings!r}"
                          f"{'' if known_headings else ' unknown to the estimator'}",
                          key="headings", value=headings)
    if detector not in DETECTORS:
        raise ConfigError(f"detector must be one of {DETECTORS}, got {detector!r}",
                          key="detector", value=detector)
    if not (isinstance(pairs, int) and pairs >= 1):
        raise ConfigError(f"pairs must be an integer >= 1, got {pairs!r}", key="pairs",
                          value=pairs)
    if seed_set is not None:
        if seed != 0:
            raise ConfigError(f"give a seed or a seed set, not both (seed {seed}, seed set "
                              f"{seed_set!r})", key="seed", value=seed)
        seed = seed_range(seed_set, pairs).start
    elif not (isinstance(seed, int) and seed >= 0):
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}", key="seed", value=seed)
    elif seed_set_of(range(seed, seed + pairs)) == "custom" and any(
            seed < r.stop and r.start < seed + pairs for r in SEED_SETS.values()):
        log.warning("seeds %d..%d straddle the seed sets %s", seed, seed + pairs - 1,
                    {k: f"{r.start}..{r.stop - 1}" for k, r in SEED_SETS.items()})
    available = scenario_pair_count(scenario, paths_file)
    if available is not None and pairs > available:
        raise ConfigError(f"scenario {paths_file or scenario!r} has {available} pairs, "
                          f"{pairs} asked", key="pairs", value=pairs)
    results = []
    t0 = time.monotonic()
    for i in range(pairs):
        try:
            results.append(evaluate_pair(scenario, i, method, rtt_binning=rtt_binning,
                                         seed=seed, paths_file=paths_file, chain=chain,
                                         radio=radio, detector=detector,
                                         joint_leakage=joint_leakage, headings=headings,
                                         known_headings=known_headings,
                                         relative_pose=relative_pose))
        except ConfigError:
            raise
        except (SectormapError, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            # a pair the chain cannot process is counted as a failure (infinite errors),
            # and the evaluation goes on
            log.warning("pair %d failed: %s: %s", i, type(exc).__name__, exc)
            try:
                distances = truth_wall_distances(scenario, i, seed, paths_file)
            except (SectormapError, ArithmeticError, ValueError, np.linalg.LinAlgError):
                distances = []
            failed = math.inf if relative_pose is not None else None
            results.append(PairResult(i, (math.nan,) * 4, (math.nan,) * 4, (math.nan,) * 4,
                                      (math.inf, math.inf), [math.inf] * 8, -1,
                                      f"{type(exc).__name__}: {exc}",
                                      truth_wall_distances_m=distances,
                                      node2_position_error_m=failed,
                                      node2_heading_error_deg=failed))
        if progress:
            progress(i + 1, pairs, time.monotonic() - t0)
    summary = summarize(results, method, paths_file or scenario, rtt_binning, seed, chain,
                        detector if method == "robust" and rtt_binning == "none" else "builtin",
                        seed_set)
    if chain == "full":
        summary["joint_leakage"] = joint_leakage
    if headings is not None:
        summary["headings"] = headings
        summary["known_headings"] = known_headings
    if relative_pose is not None:
        summary["relative_pose"] = relative_pose
    summary["elapsed_s"] = time.monotonic() - t0
    return summary, results


def stderr_progress(done: int, total: int, elapsed_s: float) -> None:
    """Progress with ETA on stderr (the evaluate command's progress line)."""
    eta = elapsed_s / done * (total - done)
    sys.stderr.write(f"\r  {done}/{total} pairs  {elapsed_s:6.1f} s  ETA {eta:6.1f} s")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()
