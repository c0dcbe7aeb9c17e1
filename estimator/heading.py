"""The room's orientation when no node knows how it is turned (node 1's heading unknown).

The poses are given in node 1's own frame (node 1 at the origin facing +x, node 2's
position and heading relative to it). The walls' frame is that frame turned by node 1's
heading ``φ`` in it; a rectangle looks the same after every 90° turn, so ``φ`` is sought in
(−90°, 0] and the room's axis in node 1's frame is ``θ = −φ`` in [0°, 90°): the wall whose
normal points along node 1's frame turned by θ is ``x_right``.

What fixes ``φ`` (``docs/estimator.md``, "Unknown heading"):

* **Sector amplitudes.** An echo from a wall (or a corner) is received in two or three
  adjacent sectors with the ratio of their gains toward its direction; with 45° beams the
  ratio of two neighbours changes by about 0.5 dB per degree. Each wall and corner echo the
  fit associates is an amplitude residual ``P_s − G(az − boresight_s) − c`` (dB) with one
  free level ``c`` per feature, its σ :data:`AMPLITUDE_SIGMA_DB` (unresolved paths).
* **Range geometry.** Node 2's position in the walls' frame turns with ``φ``: the two nodes'
  ranges to one wall differ by the projection of their baseline on its normal.

Stages: the robust solve (:func:`.robust.solve`) at every :data:`HEADING_GRID_STEP_DEG`
over the 90° period, the :data:`HEADING_CANDIDATES` best by its joint score refined by a
least-squares fit of walls and ``φ`` to both kinds of residual (re-associated
:data:`HEADING_REFINE_ITERATIONS` times), the refined heading with the smallest σ kept,
and the map solved there. σ(φ) comes from the fit's
Jacobian (scaled by its residual spread); the walls' σ gain the change of the map over
±σ(φ). HEADING_UNCERTAIN flags a σ(φ) above :data:`HEADING_UNCERTAIN_SIGMA_DEG` or a rival
heading more than :data:`HEADING_RIVAL_SEPARATION_DEG` away whose solve scored better or
within :data:`.robust.TIE_MARGIN` of the kept one's.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from sectormap.dsp.types import SectorEchoes
from sectormap.estimator import robust
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import (
    CORNERS,
    WALL_NORMAL_DEG,
    body_to_wall_frame,
    sector_gain_db,
    wrap_deg,
)
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.firmware_iface import base as k

HEADING_PERIOD_DEG = 90.0  # a rectangle is the same room after a quarter turn
HEADING_GRID_STEP_DEG = 7.5  # coarse search step: the refinement converges from ±3.75°
HEADING_CANDIDATES = 3  # best coarse headings refined
HEADING_REFINE_ITERATIONS = 2  # fits of each, the echoes re-associated at the last heading
# σ of a sector's echo power about the pattern's prediction (dB): paths from other
# directions at nearly the same range (corners, furniture) change each sector's fit
# differently; in an empty room the two sectors' ratio is within 1.1 dB half the time, with
# tails of 4-6 dB and outliers of tens of dB (another echo taken), hence a Cauchy loss
AMPLITUDE_SIGMA_DB = 2.0
HEADING_FIT_LOSS = "cauchy"  # redescending: an outlier's pull on the heading vanishes
AMPLITUDE_MIN_SECTORS = 2  # a feature's level is free, so one sector says nothing
HEADING_FIT_BOUND_DEG = 10.0  # the fine fit stays within this of its coarse start
HEADING_UNCERTAIN_SIGMA_DEG = 3.0  # σ(φ) above this flags HEADING_UNCERTAIN
HEADING_RIVAL_SEPARATION_DEG = 5.0  # a near-tie this far away flags it too


def _feature_azimuth_deg(walls: np.ndarray, pose: NodePose, kind: str, idx: int) -> float:
    """Arrival azimuth (deg, walls' frame) of a wall or corner echo at ``pose``."""
    if kind == "wall":
        return WALL_NORMAL_DEG[idx]
    wx, wy = CORNERS[idx]
    return math.degrees(math.atan2(walls[wy] - pose.y_m, walls[wx] - pose.x_m))


def _solve_at(index: dict[int, dict[int, SectorEchoes]], body: dict[int, NodePose],
              phi_deg: float, quality: MapQuality, notes: list[str], carrier_hz: float,
              companion_pull: bool) -> RoomMap:
    """The robust solve with node 1's heading ``phi_deg`` in the walls' frame."""
    return robust.solve(index, body_to_wall_frame(body, phi_deg), quality, list(notes),
                        carrier_hz, companion_pull=companion_pull)


def _score(room: RoomMap) -> float:
    return float(room.extras["joint_top"][0][0])


def _amplitude_groups(t: robust.EchoTable, walls: np.ndarray, poses: dict[int, NodePose]
                      ) -> dict[tuple[int, str, int], dict[int, int]]:
    """Per (node, kind, feature index): the table row of each sector's echo of that wall or
    corner — in every sector whose modelled gain toward it is at least
    :data:`.robust.VIEW_MIN_GAIN_DB` (the beam-edge sectors carry the most bearing: their
    gain changes fastest), the echo nearest its predicted range within the association gate,
    floor and ceiling echoes excluded; an echo two features could take goes to the nearer."""
    best: dict[int, tuple[float, tuple[int, str, int]]] = {}
    for n, p in poses.items():
        mine = (t.node == n) & ~t.vertical
        for kind, idx, r_pred, az, _b in robust._features(walls, p):
            gain = sector_gain_db(az - t.sector_az_deg)
            z = np.abs(t.range_m - r_pred) / t.sigma_m
            ok = mine & (gain >= robust.VIEW_MIN_GAIN_DB) & (z <= robust.ASSOCIATION_GATE_SIGMA)
            for s in np.unique(t.sector[ok]):
                rows = np.flatnonzero(ok & (t.sector == s))
                r = int(rows[np.argmin(z[rows])])
                if r not in best or z[r] < best[r][0]:
                    best[r] = (float(z[r]), (n, kind, idx))
    groups: dict[tuple[int, str, int], dict[int, int]] = {}
    for r, (_z, key) in best.items():
        g = groups.setdefault(key, {})
        s = int(t.sector[r])
        if s not in g:  # one echo per sector: two rows of one sector cannot both be it
            g[s] = r
    return groups


class EchoFit:
    """The residuals of a joint fit of walls and poses to the echoes a robust solve
    associates (``docs/estimator.md``, "Unknown heading", formulation): range residuals as
    in :func:`.robust._refine` and the sector-amplitude residuals of every wall or corner
    seen in :data:`AMPLITUDE_MIN_SECTORS` or more sectors of a node, one free level (dB)
    per such feature. Built by :func:`echo_fit`; shared by :func:`refine_heading` and
    :func:`.relpose.refine_relative_pose`, which differ in which poses they free."""

    def __init__(self, t: robust.EchoTable, walls: np.ndarray, limits: tuple,
                 assoc: list[tuple], poses: dict[int, NodePose]) -> None:
        self.t, self.walls, self.limits, self.assoc = t, walls, limits, assoc
        self.free = np.flatnonzero(~np.isnan(walls))  # the walls fitted
        self.rows = np.array([a[0] for a in assoc])
        self.sqrt_w = np.sqrt(np.array([a[3] for a in assoc]) / max(a[3] for a in assoc))
        groups = _amplitude_groups(t, walls, poses)
        self.keys = [key for key, g in groups.items() if len(g) >= AMPLITUDE_MIN_SECTORS]
        amp_rows = [(gi, s, r) for gi, key in enumerate(self.keys)
                    for s, r in groups[key].items()]
        self.a_gi = np.array([a[0] for a in amp_rows], dtype=int)
        self.a_sector = np.array([a[1] for a in amp_rows], dtype=float)
        self.a_power = t.power_db[np.array([a[2] for a in amp_rows], dtype=int)] \
            if amp_rows else np.zeros(0)
        # each feature's level starts at the mean power of its sectors' echoes (dB)
        self.levels0 = [float(np.mean([t.power_db[r] for r in groups[key].values()]))
                        for key in self.keys]

    def wall_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (m) of the fitted walls: each beyond the nodes, as the robust fit has."""
        lim = self.limits
        return (np.array([-np.inf, lim[1], -np.inf, lim[3]])[self.free],
                np.array([lim[0], np.inf, lim[2], np.inf])[self.free])

    def residuals(self, walls_free: np.ndarray, poses: dict[int, NodePose],
                  levels: np.ndarray) -> np.ndarray:
        """Range residuals (σ units, weighted) then amplitude residuals (σ units) for the
        fitted walls ``walls_free`` (m), ``poses`` (walls' frame) and feature ``levels``
        (dB, one per :attr:`keys`)."""
        ww = self.walls.copy()
        ww[self.free] = walls_free
        t = self.t
        pred = np.array([robust._predict(ww, poses[n], kind, fi)
                         for _, kind, fi, _, n in self.assoc])
        out = [self.sqrt_w * (t.range_m[self.rows] - pred) / t.sigma_m[self.rows]]
        if len(self.a_gi):
            keys = self.keys
            az = np.array([_feature_azimuth_deg(ww, poses[keys[gi][0]], keys[gi][1],
                                                keys[gi][2]) for gi in self.a_gi])
            head = np.array([poses[keys[gi][0]].heading_deg for gi in self.a_gi])
            gain = sector_gain_db(az - head - self.a_sector * k.SECTOR_SPACING_DEG)
            out.append((self.a_power - gain - levels[self.a_gi]) / AMPLITUDE_SIGMA_DB)
        return np.concatenate(out)


def echo_fit(index: dict[int, dict[int, SectorEchoes]], poses: dict[int, NodePose],
             room: RoomMap, carrier_hz: float, companion_pull: bool) -> EchoFit | None:
    """The :class:`EchoFit` of the robust map ``room`` solved at ``poses`` (walls' frame);
    None when it associates no echo or has no wall to fit."""
    t, _nodes, limits, view = robust._setup(index, poses, carrier_hz, companion_pull)
    walls = np.array(room.walls_m, dtype=float)
    assoc = robust._associate(poses, walls, view)
    if not assoc or np.isnan(walls).all():
        return None
    return EchoFit(t, walls, limits, assoc, poses)


def refine_heading(index: dict[int, dict[int, SectorEchoes]], body: dict[int, NodePose],
                   room: RoomMap, phi0_deg: float, carrier_hz: float = k.DEFAULT_CARRIER_HZ,
                   *, companion_pull: bool = True) -> tuple[float, float, float]:
    """Node 1's heading (deg, walls' frame), its 1-σ and the fit's mean loss per residual,
    fitted jointly with the walls to the echoes the robust fit ``room`` (solved at
    ``phi0_deg``) associates (:class:`EchoFit`), node 2's position turning with the
    heading. Cauchy loss (:data:`HEADING_FIT_LOSS`); the heading stays within
    :data:`HEADING_FIT_BOUND_DEG` of ``phi0_deg``."""
    fit = echo_fit(index, body_to_wall_frame(body, phi0_deg), room, carrier_hz,
                   companion_pull)
    if fit is None:
        return phi0_deg, math.inf, math.inf
    nf = len(fit.free)

    def resid(x: np.ndarray) -> np.ndarray:
        return fit.residuals(x[:nf], body_to_wall_frame(body, x[nf]), x[nf + 1:])

    w_lo, w_hi = fit.wall_bounds()
    n_levels = len(fit.keys)
    lo = np.concatenate([w_lo, [phi0_deg - HEADING_FIT_BOUND_DEG], np.full(n_levels, -np.inf)])
    hi = np.concatenate([w_hi, [phi0_deg + HEADING_FIT_BOUND_DEG], np.full(n_levels, np.inf)])
    x0 = np.concatenate([np.clip(fit.walls[fit.free], lo[:nf] + 1e-9, hi[:nf] - 1e-9),
                         [phi0_deg], fit.levels0])
    res = least_squares(resid, x0, loss=HEADING_FIT_LOSS, f_scale=robust.SOFT_L1_SCALE,
                        bounds=(lo, hi), x_scale=np.concatenate([np.full(nf, 0.5), [2.0],
                                                                 np.full(n_levels, 3.0)]))
    dof = max(len(res.fun) - len(x0), 1)
    chi2 = float(np.sum(res.fun ** 2) / dof)
    try:
        cov = np.linalg.pinv(res.jac.T @ res.jac)
        sigma = math.sqrt(max(float(cov[nf, nf]), 0.0) * max(1.0, chi2))
    except np.linalg.LinAlgError:
        sigma = math.inf
    return float(res.x[nf]), sigma, float(2.0 * res.cost / len(res.fun))


def solve_unknown_heading(index: dict[int, dict[int, SectorEchoes]],
                          body: dict[int, NodePose], quality: MapQuality, notes: list[str],
                          carrier_hz: float = k.DEFAULT_CARRIER_HZ, *,
                          companion_pull: bool = True,
                          start_deg: float | None = None) -> RoomMap:
    """The robust map with node 1's heading found (module doc): ``body`` holds the poses in
    node 1's own frame (node 1's heading None). ``start_deg``: a heading (walls' frame)
    known to be near, e.g. the last estimate's: the coarse search is skipped and the fit
    starts there. The map's poses hold the found headings, ``heading_sigma_deg`` their σ."""
    if any(p.unknown for n, p in body.items() if n != 1):
        raise EstimatorError("node 2's pose is unknown: this solve needs it given relative "
                             "to node 1 (estimate_robust and the live estimator find it: "
                             "relpose.py)")
    if any(p.heading_deg is None for n, p in body.items() if n != 1):
        raise EstimatorError("only node 1's heading may be unknown; give the other nodes' "
                             "headings relative to node 1")
    body = {n: NodePose(n, p.x_m, p.y_m, 0.0 if n == 1 else p.heading_deg)
            for n, p in body.items()}
    solves: dict[float, RoomMap] = {}

    def at(phi: float) -> RoomMap:
        key = round(phi, 6)
        if key not in solves:
            solves[key] = _solve_at(index, body, phi, quality, notes, carrier_hz,
                                    companion_pull)
        return solves[key]

    if start_deg is None:
        grid = np.arange(-HEADING_PERIOD_DEG, 0.0, HEADING_GRID_STEP_DEG) \
            + HEADING_GRID_STEP_DEG
        starts = sorted(grid.tolist(), key=lambda g: -_score(at(g)))[:HEADING_CANDIDATES]
    else:
        starts = [float(start_deg)]
    refined = []
    for g in starts:
        phi = g
        for _ in range(HEADING_REFINE_ITERATIONS):  # re-associated at each better heading
            phi, sig, loss = refine_heading(index, body, at(phi), phi, carrier_hz,
                                            companion_pull=companion_pull)
        refined.append((_score(at(phi)), phi, sig, loss))
    # the fit that pins the heading best (the robust score of a heading also moves with
    # the walls the solve chose there, so it is no arbiter between close headings)
    refined.sort(key=lambda r: r[2])
    best_score, phi, sig, _loss = refined[0]
    # φ in (−90°, 0] (θ = −φ in [0°, 90°)): the same room, its walls named from there
    phi -= HEADING_PERIOD_DEG * math.ceil(phi / HEADING_PERIOD_DEG)
    room = at(phi)
    quality = room.quality
    out_notes = list(room.extras.get("notes", []))
    # the walls' σ gain what ±σ(φ) does to the map (node 2's echoes turn with φ)
    sigma = np.array(room.sigma_m, dtype=float)
    if math.isfinite(sig) and sig > 0:
        lo_map, hi_map = at(phi - sig), at(phi + sig)
        spread = np.abs(np.array(hi_map.walls_m) - np.array(lo_map.walls_m)) / 2.0
        sigma = np.where(np.isfinite(spread), np.hypot(sigma, spread), sigma)
    uncertain = not (sig <= HEADING_UNCERTAIN_SIGMA_DEG)
    if uncertain:
        out_notes.append(f"heading: σ {sig:.1f}° of the fit")
    for sc, other, _, _ in refined[1:]:
        sep = abs(float(wrap_deg((other - phi) * 4.0)) / 4.0)  # on the 90° circle
        if sep > HEADING_RIVAL_SEPARATION_DEG and sc > best_score - robust.TIE_MARGIN:
            uncertain = True
            sig = max(sig, sep / 2.0)
            out_notes.append(f"heading: near-tie with {other:.1f}° (score gap "
                             f"{best_score - sc:.2f})")
            break
    if uncertain:
        quality |= MapQuality.HEADING_UNCERTAIN
    poses = body_to_wall_frame(body, phi)
    ids = sorted(poses)
    extras = dict(room.extras, notes=out_notes,
                  heading={"node1_deg": phi, "sigma_deg": sig,
                           "candidates": [{"score": round(s, 3), "node1_deg": round(p, 2),
                                           "sigma_deg": round(g, 2), "fit_loss": round(f, 3)}
                                          for s, p, g, f in refined]})
    return RoomMap(walls_m=room.walls_m, sigma_m=tuple(float(s) for s in sigma),
                   poses=tuple(poses[n] for n in ids),
                   wall_distances_m=room.wall_distances_m, method="robust",
                   sweeps=room.sweeps, quality=quality, extras=extras,
                   heading_sigma_deg={n: float(sig) for n in ids})

