"""``method="robust"`` (the default): both nodes and all sixteen sectors solved jointly.

Stages (docs/estimator.md explains each):

1. **Echo table.** Every detected echo of every sector becomes an observation with its
   one-way range ``r = c·RTT/2``, range σ (the DSP's sub-sample σ and a model floor for
   unresolved wall+floor paths) and *implied reflectivity*: the amplitude divided by the
   free-space two-way spreading of a specular reflector at that range and by the modelled
   sector gain (≈ |Γ| for a wall echo, ≈ |Γ|² for a corner or flutter echo).
2. **Floor and ceiling rejection.** Floor and ceiling echoes come from straight below and
   above, so nearly every sector of a node sees them at the same range with similar power;
   an echo whose range recurs in most sectors is dropped unless it stands out by
   :data:`VERTICAL_STANDOUT_DB` in its own sector (a wall at that range).
3. **Candidates.** Each echo in a sector that sees a wall's normal proposes that wall's
   coordinate; a candidate is scored by the reflectivity-weighted support of every node
   (two-node consistency: furniture near one node does not line up in the other's view;
   flutter echoes at the room extent do not either).
4. **Joint choice.** The best few candidates per wall are combined; each combination is
   scored by wall support plus corner echoes at ``sqrt(da² + db²)`` (in whichever sectors
   see the corner's azimuth) and flutter echoes at the room extent.
5. **Refinement.** ``scipy.optimize.least_squares`` with a soft-L1 loss over all
   associated echoes; per-wall σ from the Jacobian, scaled by the residual spread when it
   exceeds the stated σ, plus the model floor.
6. **Ambiguity.** A wall only one node sees, that won a near-tie against another position,
   or behind which a node sees a stronger unexplained echo gets a σ that covers the
   alternative, and the map is flagged AMBIGUOUS (:func:`_ambiguity`).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from sectormap.dsp.types import SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import (
    CORNERS,
    WALL_NORMAL_DEG,
    heading_unknown,
    node_wall_distances,
    relative_pose_unknown,
    sector_azimuth_deg,
    sector_gain_db,
    wall_from_distance,
)
from sectormap.estimator.inputs import index_echoes
from sectormap.estimator.types import MapQuality, NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface import base as k

# --- tuning constants of the robust estimator (physical meaning in the comments) ---------
RANGE_MODEL_SIGMA_M = 0.10  # unresolved wall+floor / wall+ceiling paths bias a wall echo
RANGE_MODEL_SIGMA_PER_M = 0.03  # ... and more paths crowd a farther echo (σ grows with range)
# Unresolved wall+floor / wall+ceiling companions pull a fitted echo late; the pull grows
# with range as the companions' extra delay shrinks and their elevation gain rises.
RANGE_BIAS_PER_M = 0.015  # late pull per metre of range beyond RANGE_BIAS_START_M
RANGE_BIAS_START_M = 1.0
RANGE_BIAS_MAX_M = 0.08
MIN_RANGE_SIGMA_M = 0.02  # below this a stated σ is not believed (pulse-shape mismatch)
MIN_WALL_RANGE_M = 0.15  # a node's body keeps it at least this far from any wall
VIEW_MIN_GAIN_DB = -13.0  # a sector "sees" an arrival within this of its boresight gain
VERTICAL_RANGE_TOL_M = 0.25  # floor/ceiling echoes of one node agree to this across sectors
VERTICAL_MIN_SECTOR_FRACTION = 0.6  # ... and appear in at least this share of its sectors
VERTICAL_STANDOUT_DB = 6.0  # a wall at the floor's range stands out this much in its sector
VERTICAL_REFERENCE_PERCENTILE = 0.0  # ... above this percentile of the cluster's sectors
MAX_REFLECTIVITY = 1.0  # |Γ| of a passive specular reflector cannot exceed 1
WEIGHT_EXPONENT = 0.75  # echo weight = reflectivity ** this (compresses strong reflectors)
CANDIDATE_MERGE_M = 0.3  # candidates closer than this are one candidate
CANDIDATES_PER_WALL = 8
AXIS_PAIRS_KEPT = 5  # best (near, far) wall pairs per axis carried into the joint choice
CORNER_WEIGHT = 0.5  # corner evidence relative to wall evidence in the joint choice
FLUTTER_WEIGHT = 1.0
# A strong echo beyond a hypothesised wall, in a sector facing it, that no predicted
# multiple-bounce path explains, says the wall is farther: it costs this much per unit weight.
UNEXPLAINED_WEIGHT = 1.0
# A strong echo in front of a hypothesised wall is furniture or the wall itself: a mild cost.
UNEXPLAINED_BEFORE_WEIGHT = 1.0
# The refined fit takes a wall's echoes only from sectors within this of boresight gain at
# the wall's normal (a sector 45° off sees it at its beam edge, behind oblique paths).
FIT_WALL_MIN_GAIN_DB = -6.0
EDGE_CLAIM_SIGMA = 0.05  # ... but within this many σ of the wall it is the wall's, not a corner's
# A wall one node alone sees may be the front face of a piece standing against it: metal
# shelving and cabinets 0.3-0.65 m deep stand 2-5 cm off walls, so its σ gets this added.
SINGLE_VIEW_SIGMA_M = 0.3
# Two room hypotheses whose scores differ by less than this (in units of one full-strength
# wall echo's weight: |Γ| = 1 at boresight is 1.0) are a near-tie when they put a wall more
# than TIE_SEPARATION_M apart (beyond the candidates' merge distance and σ).
TIE_MARGIN = 0.3
TIE_SEPARATION_M = 0.5
# An echo beyond a fitted wall, in a sector facing it, that no flutter or corner of the room
# explains and that is at least this share of the wall's own echo's weight contradicts the
# wall (walls are the room's outer boundary; an unexplained strong surface lies farther).
CONTRADICTION_RATIO = 1.0
# ... and a corner of the room explains such an echo only from a direction its sector sees
# no worse than this (dB) below the wall's normal
EXPLAIN_TOL_DB = 6.0
SOFT_L1_SCALE = 2.0  # residual (in σ) beyond which the loss grows linearly
ASSOCIATION_GATE_SIGMA = 3.0
REFINE_ITERATIONS = 3
INCONSISTENT_CHI2 = 9.0  # reduced χ² above this flags the map INCONSISTENT


@dataclass
class EchoTable:
    """All echoes of one estimate as flat arrays (length = number of echoes)."""

    node: np.ndarray  # int node id
    sector: np.ndarray  # int sector
    sector_az_deg: np.ndarray  # boresight azimuth of the sector (node-1 frame)
    range_m: np.ndarray
    sigma_m: np.ndarray  # total range σ used in fits
    amp: np.ndarray  # |amplitude|, √(power gain relative to TX)
    power_db: np.ndarray
    vertical: np.ndarray  # bool: rejected as floor/ceiling

    def __len__(self) -> int:
        return len(self.range_m)


def build_table(index: dict[int, dict[int, SectorEchoes]], poses: dict[int, NodePose],
                companion_pull: bool = True) -> EchoTable:
    """Flatten the echoes into an :class:`EchoTable` and mark floor/ceiling echoes;
    with ``companion_pull`` correct the late pull of unresolved companions
    (:func:`_correct_companion_pull`)."""
    rows = []
    for node_id, sectors in index.items():
        for s, se in sectors.items():
            az = sector_azimuth_deg(poses[node_id], s)
            for e in se.echoes:
                r = e.rtt_s * k.SPEED_OF_LIGHT_M_S / 2.0
                sig = max(e.sigma_s * k.SPEED_OF_LIGHT_M_S / 2.0, MIN_RANGE_SIGMA_M)
                rows.append((node_id, s, az, r, math.hypot(sig, model_sigma_m(r)),
                             abs(e.amplitude)))
    if not rows:
        z = np.zeros(0)
        return EchoTable(z.astype(int), z.astype(int), z, z, z, z, z, z.astype(bool))
    a = np.array(rows, dtype=float)
    amp = a[:, 5]
    power_db = 20.0 * np.log10(np.maximum(amp, 1e-30))
    table = EchoTable(a[:, 0].astype(int), a[:, 1].astype(int), a[:, 2], a[:, 3], a[:, 4],
                      amp, power_db, np.zeros(len(a), dtype=bool))
    _mark_vertical(table, index)
    if companion_pull:
        _correct_companion_pull(table)
    return table


def _correct_companion_pull(t: EchoTable) -> None:
    """Move every echo of a node that sees a floor or ceiling echo earlier by
    :func:`range_bias_m`: where the floor and ceiling reflect, each wall and corner echo has
    wall+floor and wall+ceiling companions 0.1–0.5 m behind it that a band-limited fit
    cannot separate and that pull it late. A node without floor or ceiling echoes (an
    idealised detector, a room without them) is left as it is."""
    for node_id in np.unique(t.node):
        sel = t.node == node_id
        if np.any(t.vertical[sel]):
            t.range_m[sel] -= np.array([range_bias_m(float(r)) for r in t.range_m[sel]])


def range_bias_m(range_m: float) -> float:
    """Expected late pull (m) of a fitted echo at ``range_m`` by its unresolved companions."""
    return min(RANGE_BIAS_PER_M * max(range_m - RANGE_BIAS_START_M, 0.0), RANGE_BIAS_MAX_M)


def model_sigma_m(range_m: float) -> float:
    """Model σ (m) of an echo's range from unresolved neighbouring paths at ``range_m``."""
    return RANGE_MODEL_SIGMA_M + RANGE_MODEL_SIGMA_PER_M * range_m


def _mark_vertical(t: EchoTable, index: dict[int, dict[int, SectorEchoes]]) -> None:
    """Mark echoes whose range recurs in most sectors of their node (floor, ceiling).

    For each echo: the node's echoes within :data:`VERTICAL_RANGE_TOL_M` of it (its range
    cluster); when they span enough sectors, the echo is vertical unless it stands out by
    :data:`VERTICAL_STANDOUT_DB` above the reference (a percentile over the cluster's
    sectors of each sector's strongest echo). All echoes of a node at once, as arrays
    ``[echo, echo]`` and ``[echo, sector]``.
    """
    for node_id, sectors in index.items():
        n_sect = len(sectors)
        need = max(3, math.ceil(VERTICAL_MIN_SECTOR_FRACTION * n_sect))
        idx = np.flatnonzero(t.node == node_id)
        if len(idx) == 0:
            continue
        r = t.range_m[idx]
        near = np.abs(r[:, None] - r[None, :]) <= VERTICAL_RANGE_TOL_M  # [i, j]
        power = np.where(near, t.power_db[idx][None, :], -np.inf)
        sect = t.sector[idx]
        present = np.unique(sect)
        # the strongest echo of each sector in each echo's range cluster (-inf: none)
        per_sector = np.stack([power[:, sect == s].max(axis=1) for s in present], axis=1)
        seen = per_sector > -np.inf
        cand = np.flatnonzero(seen.sum(axis=1) >= need)
        if len(cand) == 0:
            continue
        if VERTICAL_REFERENCE_PERCENTILE == 0.0:  # the 0th percentile is the minimum
            ref_db = np.where(seen[cand], per_sector[cand], np.inf).min(axis=1)
        else:
            ref_db = np.array([float(np.percentile(per_sector[i][seen[i]],
                                                   VERTICAL_REFERENCE_PERCENTILE))
                               for i in cand])
        t.vertical[idx[cand[t.power_db[idx[cand]] < ref_db + VERTICAL_STANDOUT_DB]]] = True


def _reflectivity(t: EchoTable, sel: np.ndarray, gain_db: np.ndarray,
                  wavelength_m: float, bounces: int) -> np.ndarray:
    """Implied reflectivity (|Γ| per bounce, capped at 1) of echoes ``sel`` whose sectors
    have relative gain ``gain_db`` (dB, 0 at boresight) toward the arrival: amplitude ×
    (4π · 2r / λ) / sector amplitude gain."""
    g_db = gain_db + k.DEFAULT_SECTOR_PEAK_GAIN_DBI
    g_amp = 10.0 ** (g_db / 20.0)
    spread = 4.0 * math.pi * 2.0 * np.maximum(t.range_m[sel], MIN_WALL_RANGE_M) / wavelength_m
    refl = t.amp[sel] * spread / g_amp
    return np.minimum(refl ** (1.0 / bounces), MAX_REFLECTIVITY)


def _view_mask(t: EchoTable, node_id: int, gain_db: np.ndarray) -> np.ndarray:
    """Echoes of ``node_id`` in sectors whose relative gain toward an arrival (``gain_db``,
    one per table row) is enough to see it, floor/ceiling excluded."""
    return (t.node == node_id) & (gain_db >= VIEW_MIN_GAIN_DB) & ~t.vertical


@dataclass
class _View:
    """The echoes one node offers for one feature direction, with their weights."""

    range_m: np.ndarray
    sigma_m: np.ndarray
    weight: np.ndarray
    rows: np.ndarray  # indices into the table
    gain_db: np.ndarray  # relative gain of each row's sector toward the feature (dB)


def _view(t: EchoTable, node_id: int, az_deg: float, wavelength_m: float,
          bounces: int) -> _View:
    gain_db = sector_gain_db(az_deg - t.sector_az_deg)  # every row, once
    sel = np.flatnonzero(_view_mask(t, node_id, gain_db))
    if len(sel) == 0:
        z = np.zeros(0)
        return _View(z, z, z, sel, z)
    g_sel = gain_db[sel]
    g_lin = 10.0 ** (g_sel / 10.0)
    w = _reflectivity(t, sel, g_sel, wavelength_m, bounces) ** WEIGHT_EXPONENT * np.sqrt(g_lin)
    return _View(t.range_m[sel], t.sigma_m[sel], w, sel, g_sel)


def _explains(az_deg: float | None, sector_az_deg: float, wall_gain_db: float) -> bool:
    """Whether a path arriving from ``az_deg`` (None: along the wall's normal) can be an
    echo that a sector (boresight ``sector_az_deg``, gain ``wall_gain_db`` toward the
    wall's normal) received beyond the wall: the sector sees that direction no worse than
    :data:`EXPLAIN_TOL_DB` below the normal (a corner 46° off the boresight of the sector
    that faces the wall, -12 dB there, does not explain that sector's strong echo)."""
    if az_deg is None:
        return True
    return float(sector_gain_db(az_deg - sector_az_deg)) >= wall_gain_db - EXPLAIN_TOL_DB


def _support(view: _View, predicted_m: float) -> float:
    """Best weighted Gaussian agreement of a node's echoes with a predicted range."""
    if len(view.range_m) == 0 or not (predicted_m > 0):
        return 0.0
    z = (view.range_m - predicted_m) / view.sigma_m
    return float((view.weight * np.exp(-0.5 * z * z)).max())


def _merge(values: list[tuple[float, float]], tol: float, keep: int) -> list[float]:
    """Greedy non-maximum suppression of (value, score) pairs; best ``keep`` values."""
    out: list[tuple[float, float]] = []
    for v, s in sorted(values, key=lambda p: -p[1]):
        if all(abs(v - o) > tol for o, _ in out):
            out.append((v, s))
        if len(out) >= keep:
            break
    return [v for v, _ in out]


def estimate_robust(sector_echoes: Iterable[SectorEchoes], poses: Iterable[NodePose],
                    carrier_hz: float = k.DEFAULT_CARRIER_HZ, *, companion_pull: bool = True,
                    pose_guess: PoseGuess | None = None) -> RoomMap:
    """The joint robust estimate of the four walls from one sweep (or more) of each node.

    ``sector_echoes``: SectorEchoes of each node (one per sector); ``poses``: node poses in
    node 1's frame. Returns a :class:`RoomMap` with per-wall 1-σ; walls nothing supports are
    NaN and flagged WALL_UNOBSERVED. ``companion_pull`` (default True, for echoes of a
    band-limited receiver): echoes of a node that sees the floor or ceiling are moved earlier
    by :func:`range_bias_m`; False for echo lists of an ideal detector (exact path delays).
    Node 1's heading None: the poses are in node 1's own frame and the room's orientation is
    found too (:func:`.heading.solve_unknown_heading`). Node 2's pose all None as well: its
    pose relative to node 1 is found (:func:`.relpose.solve_unknown_relative_pose`);
    ``pose_guess`` (:class:`.types.PoseGuess`, node 1's own frame) then only chooses among
    candidate poses the echoes cannot tell apart, and is refused otherwise.
    """
    poses = list(poses)
    index, by_id, quality, notes = index_echoes(sector_echoes, poses)
    if relative_pose_unknown(poses):
        if 2 not in by_id:
            raise EstimatorError("node 2's pose is unknown and it sent no usable echoes: "
                                 "its pose cannot be found")
        from sectormap.estimator.relpose import solve_unknown_relative_pose
        return solve_unknown_relative_pose(index, by_id, quality, notes, carrier_hz,
                                           companion_pull=companion_pull,
                                           pose_guess=pose_guess)
    if pose_guess is not None:
        raise EstimatorError("pose_guess chooses among candidate poses of node 2 when its "
                             "pose is unknown (all None); node 2's pose was given")
    if heading_unknown(poses):  # the room's orientation is to be found (heading.py)
        from sectormap.estimator.heading import solve_unknown_heading
        return solve_unknown_heading(index, by_id, quality, notes, carrier_hz,
                                     companion_pull=companion_pull)
    return solve(index, by_id, quality, notes, carrier_hz, companion_pull=companion_pull)


def _setup(index: dict[int, dict[int, SectorEchoes]], by_id: dict[int, NodePose],
           carrier_hz: float, companion_pull: bool
           ) -> tuple[EchoTable, list[int], tuple[float, float, float, float],
                      Callable[[int, float, int], _View]]:
    """What :func:`solve` and :func:`refine_hypothesis` start from: the echo table, the node
    ids in order, the wall limits (m: x_left ≤, x_right ≥, y_bottom ≤, y_top ≥; a wall must
    be beyond every node by MIN_WALL_RANGE_M, constraint 2 of the paper) and
    ``view(node, azimuth_deg, bounces)``: :func:`_view` of that table, each computed once."""
    wavelength_m = k.SPEED_OF_LIGHT_M_S / carrier_hz
    t = build_table(index, by_id, companion_pull)
    nodes = sorted(by_id)
    xs = [by_id[n].x_m for n in nodes]
    ys = [by_id[n].y_m for n in nodes]
    limits = (min(xs) - MIN_WALL_RANGE_M, max(xs) + MIN_WALL_RANGE_M,
              min(ys) - MIN_WALL_RANGE_M, max(ys) + MIN_WALL_RANGE_M)
    views: dict[tuple[int, float, int], _View] = {}

    def view(n: int, az: float, bounces: int) -> _View:
        key = (n, az, bounces)
        if key not in views:
            views[key] = _view(t, n, az, wavelength_m, bounces)
        return views[key]
    return t, nodes, limits, view


def solve(index: dict[int, dict[int, SectorEchoes]], by_id: dict[int, NodePose],
          quality: MapQuality, notes: list[str], carrier_hz: float = k.DEFAULT_CARRIER_HZ,
          *, companion_pull: bool = True) -> RoomMap:
    """The robust estimate from already validated, indexed inputs (see :func:`estimate_robust`)."""
    t, nodes, limits, view = _setup(index, by_id, carrier_hz, companion_pull)

    wall_views = {(n, w): view(n, WALL_NORMAL_DEG[w], 1) for n in nodes for w in range(4)}

    @functools.cache
    def wall_term(w: int, coord: float) -> float:
        """Wall support: every node's best agreeing echo, reflectivity-weighted."""
        return sum(_support(wall_views[(n, w)], node_wall_distances_1(w, by_id[n], coord))
                   for n in nodes)

    candidates: list[list[float]] = []
    for w in range(4):
        vals = []
        for n in nodes:
            v = wall_views[(n, w)]
            for r in v.range_m:
                c = wall_from_distance(w, by_id[n], float(r))
                if (w in (0, 2) and c <= limits[w]) or (w in (1, 3) and c >= limits[w]):
                    vals.append((c, wall_term(w, c)))
        candidates.append(_merge(vals, CANDIDATE_MERGE_M, CANDIDATES_PER_WALL))

    # walls no sector sees directly: propose them from corner echoes and the other wall
    for w in range(4):
        if candidates[w]:
            continue
        vals = []
        for _ci, (wx, wy) in enumerate(CORNERS):
            if w not in (wx, wy):
                continue
            other = wy if w == wx else wx
            for oc in candidates[other][:1]:
                for n in nodes:
                    p = by_id[n]
                    db = abs(oc - (p.y_m if other >= 2 else p.x_m))
                    az = _corner_az(w, other, p, oc)
                    v = view(n, az, 2)
                    for r in v.range_m:
                        if r > db + MIN_WALL_RANGE_M:
                            c = wall_from_distance(w, p, math.sqrt(r * r - db * db))
                            if (w in (0, 2) and c <= limits[w]) or (w in (1, 3)
                                                                     and c >= limits[w]):
                                vals.append((c, 0.1))
        candidates[w] = _merge(vals, CANDIDATE_MERGE_M, 1)
        if candidates[w]:
            notes.append(f"wall {w}: only corner echoes see it")

    missing = [w for w in range(4) if not candidates[w]]
    for w in missing:
        quality |= MapQuality.WALL_UNOBSERVED | MapQuality.DEGRADED
        notes.append(f"wall {w}: no echo supports any position")
    if len(missing) == 4:
        raise EstimatorError("no echo in any sector supports a wall position; "
                             "cannot estimate the room")

    corner_views = {}

    def corner_view(n: int, az: float) -> _View:
        key = (n, round(az, 1))
        if key not in corner_views:
            corner_views[key] = view(n, az, 2)
        return corner_views[key]

    flutter_views = {(n, w): view(n, WALL_NORMAL_DEG[w], 2) for n in nodes for w in range(4)}

    @functools.cache
    def corner_term(wx: int, cx: float, wy: int, cy: float) -> float:
        s = 0.0
        for n in nodes:
            p = by_id[n]
            dx, dy = cx - p.x_m, cy - p.y_m
            az = math.degrees(math.atan2(dy, dx)) % 360.0
            s += CORNER_WEIGHT * _support(corner_view(n, az), math.hypot(dx, dy))
        return s

    @functools.cache
    def axis_term(wa: int, ca: float, wb: int, cb: float) -> float:
        """Flutter support of the room's extent along one axis."""
        extent = cb - ca
        s = 0.0
        for n in nodes:
            for w in (wa, wb):
                s += FLUTTER_WEIGHT * 0.5 * _support(flutter_views[(n, w)], extent)
        return s

    def joint_score(walls: tuple[float, ...]) -> float:
        s = sum(wall_term(w, walls[w]) for w in range(4) if not math.isnan(walls[w]))
        for wx, wy in CORNERS:
            if not (math.isnan(walls[wx]) or math.isnan(walls[wy])):
                s += corner_term(wx, walls[wx], wy, walls[wy])
        for wa, wb in ((0, 1), (2, 3)):
            if not (math.isnan(walls[wa]) or math.isnan(walls[wb])):
                s += axis_term(wa, walls[wa], wb, walls[wb])
        return s - unexplained_cost(walls)

    @functools.cache
    def wall_side_echoes(w: int, coord: float) -> list[tuple]:
        """Per node, for wall ``w`` at ``coord``: (pose, distance m, cost of the strongest
        echo before the wall or None, and the ranges, weights and gates of the echoes
        beyond it, or None)."""
        out = []
        for n in nodes:
            p = by_id[n]
            d = node_wall_distances_1(w, p, coord)
            v = wall_views[(n, w)]
            before = v.range_m < d - ASSOCIATION_GATE_SIGMA * v.sigma_m
            before_cost = (UNEXPLAINED_BEFORE_WEIGHT * float(np.max(v.weight[before]))
                           if UNEXPLAINED_BEFORE_WEIGHT and np.any(before) else None)
            beyond = v.range_m > d + ASSOCIATION_GATE_SIGMA * v.sigma_m
            # as lists: each score below looks at a handful of echoes, where plain floats
            # are several times faster than array calls (and give the same numbers)
            far = (list(zip(v.range_m[beyond].tolist(), v.weight[beyond].tolist(),
                            (ASSOCIATION_GATE_SIGMA * v.sigma_m[beyond]).tolist(),
                            strict=True)) if np.any(beyond) else None)
            out.append((p, d, before_cost, far))
        return out

    def unexplained_cost(walls: tuple[float, ...]) -> float:
        """Strong echoes beyond a hypothesised wall, in the sectors facing it, that no
        predicted flutter (extent, d + extent, 2 extent) or corner echo explains."""
        cost = 0.0
        for w in range(4):
            if math.isnan(walls[w]):
                continue
            wa, wb = (0, 1) if w < 2 else (2, 3)
            extent = walls[wb] - walls[wa]  # NaN when the opposite wall is unknown
            for p, d, before_cost, far in wall_side_echoes(w, walls[w]):
                if before_cost is not None:
                    cost += before_cost
                if far is None:
                    continue
                explained = [extent, d + extent, 2.0 * extent]
                for wx, wy in CORNERS:
                    if w in (wx, wy) and not (math.isnan(walls[wx]) or math.isnan(walls[wy])):
                        explained.append(math.hypot(walls[wx] - p.x_m, walls[wy] - p.y_m))
                ex = [e for e in explained if math.isfinite(e)]
                # the strongest echo beyond the wall farther than its gate from every
                # explained range
                strongest = -math.inf
                for r, wt, gate in far:
                    for e in ex:
                        if abs(r - e) <= gate:
                            break
                    else:
                        strongest = max(strongest, wt)
                if strongest > -math.inf:
                    cost += UNEXPLAINED_WEIGHT * strongest
        return cost

    options = [c if c else [float("nan")] for c in candidates]
    # per axis: the best few (near, far) wall pairs by wall + flutter support and the
    # unexplained-beyond cost without corners; then the full score over their products
    axis_options = []
    for wa, wb in ((0, 1), (2, 3)):
        pairs = []
        for ca, cb in itertools.product(options[wa], options[wb]):
            walls = [math.nan] * 4
            walls[wa], walls[wb] = ca, cb
            sc = sum(wall_term(w, c) for w, c in ((wa, ca), (wb, cb)) if not math.isnan(c))
            if not (math.isnan(ca) or math.isnan(cb)):
                sc += axis_term(wa, ca, wb, cb)
            pairs.append((sc - unexplained_cost(tuple(walls)), (ca, cb)))
        pairs.sort(key=lambda p: -p[0])
        axis_options.append([p[1] for p in pairs[:AXIS_PAIRS_KEPT]])
    combos = [(x[0], x[1], y[0], y[1]) for x in axis_options[0] for y in axis_options[1]]
    scored = sorted(((joint_score(c), c) for c in combos), key=lambda p: -p[0])
    walls0 = np.array(scored[0][1], dtype=float)
    walls, sigma, used, chi2, assoc = _refine(t, by_id, walls0, limits, view)
    if chi2 > INCONSISTENT_CHI2:
        quality |= MapQuality.INCONSISTENT
        notes.append(f"reduced chi2 {chi2:.1f} of the refined fit")

    def sees(n: int, w: int) -> bool:
        """Whether node ``n`` has an echo of wall ``w`` at its fitted place (within the
        association gate) in a sector facing it."""
        v = wall_views[(n, w)]
        d = node_wall_distances_1(w, by_id[n], float(walls[w]))
        return bool(np.any((np.abs(v.range_m - d) <= ASSOCIATION_GATE_SIGMA * v.sigma_m)
                           & (v.gain_db >= FIT_WALL_MIN_GAIN_DB)))

    def contradiction(w: int) -> float:
        """How far (m) behind fitted wall ``w`` the strongest contradicting echo lies: an
        echo in a sector of a node facing the wall, beyond it, that no flutter or corner of
        the fitted room explains, at least :data:`CONTRADICTION_RATIO` times as strong as
        that node's own echo of the wall (within the gate); 0 when there is none.

        Explained are the flutters of the wall's axis (node–wall–opposite wall, range the
        extent; one and two more crossings, ``d + extent`` and ``2·extent``) and every
        corner of the room, not only the wall's own two: the beam-edge sectors facing a wall
        (45° off its normal) also see the corners of the opposite wall, whose echo beyond
        a near wall is no evidence against it — a corner only in a sector that sees its
        direction (:func:`_explains`). (The other axis's flutters are not: their ranges
        fall where a real wall behind a piece of furniture would be.)"""
        wa, wb = (0, 1) if w < 2 else (2, 3)
        extent = float(walls[wb] - walls[wa])
        worst = 0.0
        for n in nodes:
            p = by_id[n]
            v = wall_views[(n, w)]
            d = node_wall_distances_1(w, p, float(walls[w]))
            # (range, azimuth; None: along the wall's normal, as the echo)
            explained = [(extent, None), (d + extent, None), (2.0 * extent, None)]
            for wx, wy in CORNERS:
                dx, dy = walls[wx] - p.x_m, walls[wy] - p.y_m
                explained.append((math.hypot(dx, dy), math.degrees(math.atan2(dy, dx))))
            gate = ASSOCIATION_GATE_SIGMA * v.sigma_m
            far = (v.range_m > d + gate) & (v.gain_db >= FIT_WALL_MIN_GAIN_DB)
            saz = t.sector_az_deg[v.rows]
            for i in np.flatnonzero(far):
                if any(abs(v.range_m[i] - e) <= gate[i]
                       and _explains(az, float(saz[i]), float(v.gain_db[i]))
                       for e, az in explained if math.isfinite(e)):
                    far[i] = False
            if not np.any(far):
                continue
            j = np.flatnonzero(far)[int(np.argmax(v.weight[far]))]
            own = (np.abs(v.range_m - d) <= gate) & (v.gain_db >= FIT_WALL_MIN_GAIN_DB)
            own_w = float(np.max(v.weight[own])) if np.any(own) else 0.0
            if v.weight[j] >= CONTRADICTION_RATIO * own_w:
                worst = max(worst, float(v.range_m[j] - d))
        return worst

    sigma_fit = sigma.copy()
    sigma, ambiguous = _ambiguity(walls, sigma, scored, sees, nodes, notes)
    for w in range(4):
        if math.isnan(walls[w]):
            continue
        behind = contradiction(w)
        if behind > 0:
            sigma[w] = max(sigma[w], behind / 2.0)
            ambiguous = True
            notes.append(f"wall {w}: an unexplained echo {behind:.2f} m behind it")
    if ambiguous:
        quality |= MapQuality.AMBIGUOUS
    walls_t = (float(walls[0]), float(walls[1]), float(walls[2]), float(walls[3]))
    sweeps = tuple(sorted({(se.node_id, se.sweep_id) for s in index.values()
                           for se in s.values()}))
    return RoomMap(
        walls_m=walls_t, sigma_m=tuple(float(s) for s in sigma), poses=tuple(by_id[n] for n in nodes),
        wall_distances_m={n: node_wall_distances(walls_t, by_id[n]) for n in nodes},
        method="robust", sweeps=sweeps, quality=quality,
        extras={"notes": notes, "observations_used": used, "reduced_chi2": chi2,
                "candidates_m": candidates,
                "joint_top": [(round(sc, 3), [round(v, 3) for v in c]) for sc, c in scored[:3]],
                "hypothesis_m": [float(v) for v in walls0],
                # the σ the ambiguity rules set where they raised the fit's (0: not raised),
                # which refined updates of this hypothesis keep (refine_hypothesis)
                "ambiguity_sigma_m": [float(s) if s > f else 0.0
                                      for s, f in zip(sigma, sigma_fit, strict=True)],
                "vertical_rejected": int(np.count_nonzero(t.vertical))})


def refine_hypothesis(index: dict[int, dict[int, SectorEchoes]], by_id: dict[int, NodePose],
                      quality: MapQuality, notes: list[str], hypothesis: RoomMap,
                      carrier_hz: float = k.DEFAULT_CARRIER_HZ, *, companion_pull: bool = True,
                      start_m: tuple[float, float, float, float] | None = None) -> RoomMap:
    """Stage 5 alone: the refined fit of the joint choice an earlier :func:`solve` made
    (``hypothesis``: its map, whose ``extras["hypothesis_m"]`` holds the choice) to these
    echoes, without stages 3 and 4.

    ``quality`` and ``notes`` are the caller's, with whatever the earlier solve found about
    the walls (unobserved, seen only by corners): this adds only the fit's own
    (INCONSISTENT). The map's ``candidates_m`` and ``joint_top`` are the earlier solve's.
    Given the echoes that solve had, it returns the map that solve returned. ``start_m``:
    start the fit there instead (walls refined under this hypothesis before, e.g. the last
    map's: NaN where the hypothesis has no wall), and stop once its associations settle.
    """
    t, nodes, limits, view = _setup(index, by_id, carrier_hz, companion_pull)

    walls0 = np.array(hypothesis.extras["hypothesis_m"], dtype=float)
    if start_m is not None:
        start = np.array(start_m, dtype=float)
        if not np.array_equal(np.isnan(start), np.isnan(walls0)):
            raise EstimatorError("start_m must have the hypothesis's walls")
        walls, sigma, used, chi2, _ = _refine(t, by_id, start, limits, view, settle=True)
    else:
        walls, sigma, used, chi2, _ = _refine(t, by_id, walls0, limits, view)
    if chi2 > INCONSISTENT_CHI2:
        quality |= MapQuality.INCONSISTENT
        notes.append(f"reduced chi2 {chi2:.1f} of the refined fit")
    # the hypothesis is refined only while the echoes agree with those its solve had, so
    # what that solve found ambiguous (one view, a near-tie, a contradiction) still is
    floors = hypothesis.extras.get("ambiguity_sigma_m")
    if floors is not None:
        sigma = np.maximum(sigma, np.array(floors, dtype=float))
    if hypothesis.quality & MapQuality.AMBIGUOUS:
        quality |= MapQuality.AMBIGUOUS
        notes.extend(n for n in hypothesis.extras.get("notes", ()) if n.startswith("wall ")
                     and n not in notes)
    walls_t = (float(walls[0]), float(walls[1]), float(walls[2]), float(walls[3]))
    sweeps = tuple(sorted({(se.node_id, se.sweep_id) for s in index.values()
                           for se in s.values()}))
    ex = hypothesis.extras
    return RoomMap(
        walls_m=walls_t, sigma_m=tuple(float(s) for s in sigma), poses=tuple(by_id[n] for n in nodes),
        wall_distances_m={n: node_wall_distances(walls_t, by_id[n]) for n in nodes},
        method="robust", sweeps=sweeps, quality=quality,
        extras={"notes": notes, "observations_used": used, "reduced_chi2": chi2,
                "candidates_m": ex["candidates_m"], "joint_top": ex["joint_top"],
                "hypothesis_m": ex["hypothesis_m"],
                "ambiguity_sigma_m": ex.get("ambiguity_sigma_m"),
                "vertical_rejected": int(np.count_nonzero(t.vertical))})


def _ambiguity(walls: np.ndarray, sigma: np.ndarray, scored: list,
               sees: Callable[[int, int], bool],
               nodes: list[int], notes: list[str]) -> tuple[np.ndarray, bool]:
    """σ and flag of the walls the evidence does not pin down.

    * A wall of which only one node has an echo (``sees``: within the association gate,
      in a sector facing it), while another node took part: nothing cross-checks it, and the one view cannot tell a wall from the front
      face of a piece standing against it (or a far wall from a double bounce): its σ gets
      :data:`SINGLE_VIEW_SIGMA_M` added in quadrature.
    * A wall whose best competing room hypothesis (another position more than
      :data:`TIE_SEPARATION_M` away) scored within :data:`TIE_MARGIN` of the chosen one:
      the two are about equally likely, so its σ is at least that of an equal two-point
      mixture, half their separation.

    Either flags the map AMBIGUOUS (returns the new σ and whether any wall was)."""
    sigma = sigma.copy()
    ambiguous = False
    best_score, best = scored[0]
    for w in range(4):
        if math.isnan(walls[w]):
            continue
        seen_by = {n for n in nodes if sees(n, w)}
        if len(nodes) > 1 and len(seen_by) < 2:
            sigma[w] = math.hypot(sigma[w], SINGLE_VIEW_SIGMA_M)
            ambiguous = True
            notes.append(f"wall {w}: only {'one node sees' if seen_by else 'corners see'} it")
        rivals = [(best_score - sc, c[w]) for sc, c in scored[1:]
                  if abs(c[w] - best[w]) > TIE_SEPARATION_M]
        if rivals:
            gap, alt = min(rivals)
            if gap < TIE_MARGIN:
                sigma[w] = max(sigma[w], abs(alt - walls[w]) / 2.0)
                ambiguous = True
                notes.append(f"wall {w}: near-tie with {alt:.2f} m (score gap {gap:.2f})")
    return sigma, ambiguous


def node_wall_distances_1(wall: int, pose: NodePose, coord: float) -> float:
    """Distance (m) of the node at ``pose`` to wall ``wall`` placed at ``coord``."""
    if wall == 0:
        return pose.x_m - coord
    if wall == 1:
        return coord - pose.x_m
    if wall == 2:
        return pose.y_m - coord
    return coord - pose.y_m


def _corner_az(w: int, other: int, p: NodePose, other_coord: float) -> float:
    """Azimuth of the diagonal toward the corner of walls ``w`` and ``other`` (approximate:
    the unknown wall is placed at the other wall's distance)."""
    wx, wy = (w, other) if w < 2 else (other, w)
    sx = -1.0 if wx == 0 else 1.0
    sy = -1.0 if wy == 2 else 1.0
    return math.degrees(math.atan2(sy, sx)) % 360.0


def _features(walls: np.ndarray, p: NodePose) -> list[tuple[str, int, float, float, int]]:
    """(kind, index, range, azimuth, bounces) of the wall and corner echoes at ``p``."""
    out = []
    for w in range(4):
        if not math.isnan(walls[w]):
            out.append(("wall", w, node_wall_distances_1(w, p, walls[w]), WALL_NORMAL_DEG[w], 1))
    for ci, (wx, wy) in enumerate(CORNERS):
        if math.isnan(walls[wx]) or math.isnan(walls[wy]):
            continue
        dx, dy = walls[wx] - p.x_m, walls[wy] - p.y_m
        out.append(("corner", ci, math.hypot(dx, dy),
                    math.degrees(math.atan2(dy, dx)) % 360.0, 2))
    return out


def _associate(by_id: dict[int, NodePose], walls: np.ndarray,
               view: Callable[[int, float, int], _View]
               ) -> list[tuple[int, str, int, float, int]]:
    """Each echo to at most one predicted feature: the nearest within the gate.

    ``view(node_id, azimuth_deg, bounces)``: the node's echoes toward a feature
    (:func:`_view`). Returns rows (table index, kind, feature index, weight, node id).
    """
    best: dict[int, tuple[float, tuple]] = {}
    for n, p in by_id.items():
        for kind, idx, r_pred, az, bounces in _features(walls, p):
            v = view(n, az, bounces)
            for row, r, s, w, g in zip(v.rows, v.range_m, v.sigma_m, v.weight, v.gain_db,
                                       strict=True):
                z = abs(r - r_pred) / s
                if z > ASSOCIATION_GATE_SIGMA or w <= 0:
                    continue
                # a wall echo counts for more than a corner echo of the same strength
                wf = w * (1.0 if kind == "wall" else CORNER_WEIGHT)
                if kind == "wall" and g < FIT_WALL_MIN_GAIN_DB:
                    if z > EDGE_CLAIM_SIGMA:
                        continue
                    z = -1.0  # claimed: nothing else takes it
                if row not in best or z < best[row][0]:
                    best[row] = (z, (int(row), kind, idx, float(wf), n, float(g)))
    # a wall's echo in a beam-edge sector is claimed by the wall when it agrees with it
    # closely (not left to a corner) but not fitted
    return [v[1][:5] for v in best.values()
            if not (v[1][1] == "wall" and v[1][5] < FIT_WALL_MIN_GAIN_DB)]


def _predict(walls: np.ndarray, p: NodePose, kind: str, idx: int) -> float:
    if kind == "wall":
        return node_wall_distances_1(idx, p, walls[idx])
    wx, wy = CORNERS[idx]
    return math.hypot(walls[wx] - p.x_m, walls[wy] - p.y_m)


SETTLED_WEIGHT_RTOL = 1e-3  # _refine(settle=True): weights this close are the same problem


def _settled(assoc: list[tuple], previous: list[tuple] | None) -> bool:
    """Whether two associations (:func:`_associate`) pair the same echoes with the same
    features, with weights within :data:`SETTLED_WEIGHT_RTOL`."""
    if previous is None or len(assoc) != len(previous):
        return False
    for (r1, k1, i1, w1, n1), (r2, k2, i2, w2, n2) in zip(assoc, previous, strict=True):
        if (r1, k1, i1, n1) != (r2, k2, i2, n2) or abs(w1 - w2) > SETTLED_WEIGHT_RTOL * w2:
            return False
    return True


def _refine(t: EchoTable, by_id: dict[int, NodePose], walls0: np.ndarray,
            limits: tuple[float, float, float, float],
            view: Callable[[int, float, int], _View], *, settle: bool = False
            ) -> tuple[np.ndarray, np.ndarray, int, float, list]:
    """Soft-L1 least squares on the associated echoes; returns walls, σ, count, reduced χ²
    and the last association (rows of :func:`_associate`).

    ``view``: the echoes of a node toward a feature, as for :func:`_associate`. ``settle``:
    stop early when the walls fitted associate the same echoes with the same features as the
    walls they were fitted from, every weight within :data:`SETTLED_WEIGHT_RTOL` (another
    fit would start at its own solution of all but the same problem)."""
    walls = walls0.copy()
    free = np.flatnonzero(~np.isnan(walls))
    sigma = np.full(4, np.nan)
    chi2 = 0.0
    used = 0
    previous = None
    assoc: list = []
    for _ in range(REFINE_ITERATIONS):
        assoc = _associate(by_id, walls, view)
        if not assoc or (settle and _settled(assoc, previous)):
            break
        previous = assoc
        rows = np.array([a[0] for a in assoc])
        wts = np.array([a[3] for a in assoc])
        wts = wts / max(float(np.max(wts)), 1e-12)
        sig = t.sigma_m[rows]
        obs = t.range_m[rows]

        # each distinct (node, feature) is predicted once per evaluation, then gathered
        feats = sorted({(a[4], a[1], a[2]) for a in assoc})
        feat_of = {f: i for i, f in enumerate(feats)}
        where = np.array([feat_of[(a[4], a[1], a[2])] for a in assoc])
        sqrt_wts = np.sqrt(wts)

        def resid(x: np.ndarray, feats=feats, where=where, obs=obs, sig=sig,
                  sqrt_wts=sqrt_wts) -> np.ndarray:
            ww = walls.copy()
            ww[free] = x
            pred = np.array([_predict(ww, by_id[n], kind, i) for n, kind, i in feats])
            return sqrt_wts * (obs - pred[where]) / sig

        lo = np.array([-np.inf, limits[1], -np.inf, limits[3]])[free]
        hi = np.array([limits[0], np.inf, limits[2], np.inf])[free]
        x0 = np.clip(walls[free], lo + 1e-9, hi - 1e-9)
        res = least_squares(resid, x0, loss="soft_l1", f_scale=SOFT_L1_SCALE,
                            bounds=(lo, hi), x_scale=0.5)
        walls[free] = res.x
        used = len(assoc)
        m = len(assoc)
        dof = max(m - len(free), 1)
        r = res.fun
        chi2 = float(np.sum(r * r) / dof)
        jac = res.jac
        jtj = jac.T @ jac
        observed = np.abs(jac).sum(axis=0) > 0
        cov = np.full((len(free), len(free)), np.nan)
        if np.all(observed):
            try:
                cov = np.linalg.inv(jtj)
            except np.linalg.LinAlgError:
                pass
        else:
            sub = np.flatnonzero(observed)
            try:
                cov[np.ix_(sub, sub)] = np.linalg.inv(jtj[np.ix_(sub, sub)])
            except np.linalg.LinAlgError:
                pass
        scale = max(1.0, chi2)
        s_free = np.sqrt(np.maximum(np.diag(cov), 0.0) * scale)
        sigma[free] = np.hypot(s_free, RANGE_MODEL_SIGMA_M)
    return walls, sigma, used, chi2, assoc
