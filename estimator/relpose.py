"""Node 2's pose relative to node 1 unknown (and with it the room's orientation).

Inputs: node 1 at the origin of its own frame with heading None, node 2's pose all None
(:attr:`.types.NodePose.unknown`); optionally a coarse :class:`.types.PoseGuess` of node 2's
pose in node 1's own frame. The map is given in the room's axes found from node 1's frame,
as :func:`.heading.solve_unknown_heading` gives it (node 1 at the origin, heading
``φ`` in (−90°, 0]); its poses hold node 2's found pose, ``pose_sigma`` its σ.

Stages (``docs/estimator.md``, "Unknown relative pose"):

1. **Each node alone.** :func:`.heading.solve_unknown_heading` on node 1's echoes (node 1
   at the origin) and on node 2's (node 2 at the origin of its own frame): each finds the
   room's orientation in its own frame and its four wall distances. One node's amplitudes
   often leave a rival heading 20–70° away scoring alike, so each node's refined rivals
   (:data:`SINGLE_NODE_HEADINGS`) are kept, and for node 2 every heading of the coarse
   grid too, each with the node's map there.
2. **Candidates.** For each heading of node 1 and of node 2, node 2's walls are named in
   node 1's naming in each of the four quarter turns ``q``
   (:func:`.geometry.turn_wall_distances`); node 2's position along each axis follows from
   node 1's walls and node 2's distances to them (inverse-variance mean of the two walls'
   values), its heading is its own ``φ₂ − 90°·q``. The room's two dimensions must agree: a
   start whose dimension mismatch exceeds the best one's by :data:`RELPOSE_DIM_TIE_M` is
   dropped (this resolves 90° unless the room is square). ``q`` and ``q + 2`` are the 180°
   twins about the room's centre, which monostatic echoes of a rectangle cannot tell apart:
   they are screened and fitted as a pair.
3. **Joint fit.** Every start is screened by the robust joint score (both nodes, all 16
   sectors) of the solve at its poses; the :data:`RELPOSE_FITTED_PAIRS` best twin pairs are
   fitted: the robust solve at the candidate's poses, then a least-squares refinement of
   the walls, node 1's heading and node 2's x, y and heading over both nodes' range and
   sector-amplitude residuals (:func:`refine_relative_pose`, the residuals of
   :func:`.heading.refine_heading`), re-associated :data:`RELPOSE_REFINE_ITERATIONS` times;
   its score is the robust joint score of the solve at the refined poses. Fits that
   converged within :data:`DUPLICATE_POSITION_M` / :data:`DUPLICATE_HEADING_DEG` of a
   better one are merged into it.
4. **Choice.** Candidates within :data:`RELPOSE_TIE_MARGIN` of the best score tie, and so
   does the 180° twin of each (the twins' scores differ only by the noise of their fits;
   nothing this estimator models breaks their symmetry). With a guess, the tied candidate
   nearest it (χ² of position and heading in the guess's σ) is chosen, and the tie is
   broken when every other tied candidate's χ² is :data:`GUESS_DECISIVE_CHI2` larger;
   otherwise the best score is chosen. A tie left unbroken flags
   :attr:`.types.MapQuality.RELATIVE_POSE_AMBIGUOUS`; every screened start is listed in
   ``extras["relative_pose"]`` (fitted ones with their score, σ and, with a guess, χ²).

σ of node 2's pose (x, y in m, heading in deg) and of node 1's heading: from the joint
fit's Jacobian, scaled by its reduced χ² when that exceeds 1. The walls' σ is at least the
joint fit's (with the range model floor), so node 2's position uncertainty enters it.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.optimize import least_squares

from sectormap.dsp.types import SectorEchoes
from sectormap.estimator import robust
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import turn_wall_distances, wrap_deg
from sectormap.estimator.heading import (
    HEADING_FIT_BOUND_DEG,
    HEADING_FIT_LOSS,
    HEADING_GRID_STEP_DEG,
    HEADING_PERIOD_DEG,
    HEADING_RIVAL_SEPARATION_DEG,
    HEADING_UNCERTAIN_SIGMA_DEG,
    echo_fit,
    solve_unknown_heading,
)
from sectormap.estimator.types import MapQuality, NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface import base as k

log = logging.getLogger(__name__)

# A quarter-turn naming of node 2's walls is kept while the room's dimensions it implies
# (hypot of the width and length mismatch, m) are within this of the best naming's: a
# non-square room's wrong quarter turn mismatches by √2·|width − length|.
RELPOSE_DIM_TIE_M = 1.0
RELPOSE_REFINE_ITERATIONS = 2  # joint fits of each candidate, re-associated in between
# A node alone often finds the room's orientation with a rival 20-70° away scoring alike
# (its amplitudes see one node's beams only): this many of its refined headings are tried.
SINGLE_NODE_HEADINGS = 3
# Starts (a heading of each node and a quarter turn) are screened by the robust joint score
# at the start, per twin pair (quarter turns q and q + 2); this many pairs are fitted.
RELPOSE_FITTED_PAIRS = 6
# Fitted candidates this close (m, deg: node 2's position and both headings) are one pose
# hypothesis, the better scored kept: fits from other single-node headings that converged
# near each other, which no coarse guess (σ ~1 m, 30°) could tell apart either.
DUPLICATE_POSITION_M = 1.0
DUPLICATE_HEADING_DEG = 30.0
# Node 2's position stays within this of the candidate's start in one fit (m): the start is
# from both nodes' wall distances, good to a few tenths of a metre.
POSE_FIT_BOUND_M = 0.75
# Candidates whose robust joint scores differ by less than this (units of one full-strength
# wall echo's weight, as robust.TIE_MARGIN) explain the echoes equally well.
RELPOSE_TIE_MARGIN = robust.TIE_MARGIN
# A guess breaks a tie when every other tied candidate's χ² against it (position and heading
# in the guess's σ) exceeds the chosen one's by this (likelihood ratio e^4.5 ≈ 90).
GUESS_DECISIVE_CHI2 = 9.0
# The chosen candidate this far from the guess (χ², 3 dof) says guess or map is wrong.
GUESS_FAR_CHI2 = 16.0


def _turn_poses(poses: dict[int, NodePose], turns: int) -> dict[int, NodePose]:
    """Poses (walls' frame, node 1 at the origin) in the frame turned ``turns`` × 90° CCW,
    as :func:`.geometry.turn_walls` turns walls: (x, y) → (y, −x), headings 90° less."""
    out = {}
    for n, p in poses.items():
        x, y = p.x_m, p.y_m
        for _ in range(turns % 4):
            x, y = y, -x
        out[n] = NodePose(n, x, y, p.heading_deg - HEADING_PERIOD_DEG * turns)
    return out


def refine_relative_pose(index: dict[int, dict[int, SectorEchoes]],
                         poses: dict[int, NodePose], room: RoomMap,
                         carrier_hz: float = k.DEFAULT_CARRIER_HZ, *,
                         companion_pull: bool = True
                         ) -> tuple[dict[int, NodePose], np.ndarray, np.ndarray, float]:
    """Walls, node 1's heading and node 2's x, y, heading fitted jointly to the echoes the
    robust solve ``room`` (at ``poses``, walls' frame, node 1 at the origin) associates:
    range residuals of both nodes (as :func:`.robust._refine`) and sector-amplitude
    residuals of every wall or corner seen in :data:`.heading.AMPLITUDE_MIN_SECTORS` or more
    sectors of a node (as :func:`.heading.refine_heading`), Cauchy loss.

    Returns the refined poses, σ of (node 1's heading deg, node 2's x m, y m, heading deg)
    (shape ``[4]``, inf when the fit had nothing), the walls' σ from the fit (m, shape
    ``[4]``, NaN for walls not fitted) and the fit's mean loss per residual."""
    nothing = (poses, np.full(4, math.inf), np.full(4, math.nan), math.inf)
    fit = echo_fit(index, poses, room, carrier_hz, companion_pull)
    if fit is None:
        return nothing
    free, nf = fit.free, len(fit.free)
    p1, p2 = poses[1], poses[2]

    def poses_of(x: np.ndarray) -> dict[int, NodePose]:
        return {1: NodePose(1, 0.0, 0.0, float(x[nf])),
                2: NodePose(2, float(x[nf + 1]), float(x[nf + 2]), float(x[nf + 3]))}

    def resid(x: np.ndarray) -> np.ndarray:
        return fit.residuals(x[:nf], poses_of(x), x[nf + 4:])

    start = np.array([p1.heading_deg, p2.x_m, p2.y_m, p2.heading_deg], dtype=float)
    span = np.array([HEADING_FIT_BOUND_DEG, POSE_FIT_BOUND_M, POSE_FIT_BOUND_M,
                     HEADING_FIT_BOUND_DEG])
    w_lo, w_hi = fit.wall_bounds()
    n_levels = len(fit.keys)
    lo = np.concatenate([w_lo, start - span, np.full(n_levels, -np.inf)])
    hi = np.concatenate([w_hi, start + span, np.full(n_levels, np.inf)])
    x0 = np.concatenate([np.clip(fit.walls[free], lo[:nf] + 1e-9, hi[:nf] - 1e-9), start,
                         fit.levels0])
    res = least_squares(resid, x0, loss=HEADING_FIT_LOSS, f_scale=robust.SOFT_L1_SCALE,
                        bounds=(lo, hi),
                        x_scale=np.concatenate([np.full(nf, 0.5), [2.0, 0.5, 0.5, 2.0],
                                                np.full(n_levels, 3.0)]))
    dof = max(len(res.fun) - len(x0), 1)
    chi2 = float(np.sum(res.fun ** 2) / dof)
    pose_sigma = np.full(4, math.inf)
    wall_sigma = np.full(4, math.nan)
    try:
        cov = np.linalg.pinv(res.jac.T @ res.jac) * max(1.0, chi2)
        d = np.sqrt(np.maximum(np.diag(cov), 0.0))
        pose_sigma = d[nf:nf + 4]
        wall_sigma[free] = d[:nf]
    except np.linalg.LinAlgError:
        pass
    return poses_of(res.x), pose_sigma, wall_sigma, float(2.0 * res.cost / len(res.fun))


def _candidate_starts(room1: RoomMap, room2: RoomMap, phi2_deg: float) -> list[dict]:
    """Node 2's pose in node 1's naming for each quarter turn of node 2's walls (module doc,
    stage 2) from node 1's single-node map ``room1`` and node 2's ``room2`` (node 2 at the
    origin with heading ``phi2_deg``): dicts with ``quarter_turn``, ``x_m``, ``y_m``,
    ``heading_deg`` (walls' frame of node 1) and ``dimension_mismatch_m`` (NaN where a wall
    is missing)."""
    l1, r1, b1, t1 = room1.walls_m
    s1 = room1.sigma_m
    d2 = room2.wall_distances_m[2]
    s2 = room2.sigma_m  # node 2 at the origin: its walls' σ are its distances' σ
    out = []
    for q in range(4):
        dq = turn_wall_distances(d2, q)
        sq = turn_wall_distances(s2, q)

        def axis(near: float, far: float, s_near: float, s_far: float, d_near: float,
                 d_far: float, sd_near: float, sd_far: float) -> float:
            vals, wts = [], []
            for v, var in ((near + d_near, s_near ** 2 + sd_near ** 2),
                           (far - d_far, s_far ** 2 + sd_far ** 2)):
                if math.isfinite(v) and math.isfinite(var) and var > 0:
                    vals.append(v)
                    wts.append(1.0 / var)
            return float(np.average(vals, weights=wts)) if vals else math.nan

        x2 = axis(l1, r1, s1[0], s1[1], dq[0], dq[1], sq[0], sq[1])
        y2 = axis(b1, t1, s1[2], s1[3], dq[2], dq[3], sq[2], sq[3])
        mismatch = math.hypot((r1 - l1) - (dq[0] + dq[1]), (t1 - b1) - (dq[2] + dq[3]))
        out.append({"quarter_turn": q, "x_m": x2, "y_m": y2,
                    "heading_deg": float(wrap_deg(phi2_deg - HEADING_PERIOD_DEG * q)),
                    "dimension_mismatch_m": mismatch})
    return out


def _single_node_maps(index: dict[int, dict[int, SectorEchoes]], node: int,
                      carrier_hz: float, companion_pull: bool, grid: bool = False
                      ) -> list[tuple[float, RoomMap]]:
    """One node alone at the origin of its own frame: the room's orientation found
    (:func:`.heading.solve_unknown_heading`), its kept heading and each rival it refined
    (up to :data:`SINGLE_NODE_HEADINGS`, rivals within
    :data:`.heading.HEADING_RIVAL_SEPARATION_DEG` of one already taken dropped), each with
    the node's map there: (heading in (−90°, 0], map). ``grid``: also every heading of the
    :data:`.heading.HEADING_GRID_STEP_DEG` grid farther than half a step from those."""
    pose = NodePose(node, 0.0, 0.0, None if node == 1 else 0.0)
    room = solve_unknown_heading({node: index[node]}, {node: pose}, MapQuality.NONE, [],
                                 carrier_hz, companion_pull=companion_pull)
    out = [(float(room.poses[0].heading_deg), room)]
    for c in room.extras["heading"]["candidates"]:
        h = float(c["node1_deg"])
        h -= HEADING_PERIOD_DEG * math.ceil(h / HEADING_PERIOD_DEG)
        if len(out) >= SINGLE_NODE_HEADINGS or any(
                abs(float(wrap_deg((h - o) * 4.0)) / 4.0) <= HEADING_RIVAL_SEPARATION_DEG
                for o, _ in out):
            continue
        out.append((h, robust.solve({node: index[node]}, {node: NodePose(node, 0.0, 0.0, h)},
                                    MapQuality.NONE, [], carrier_hz,
                                    companion_pull=companion_pull)))
    if grid:
        for g in np.arange(-HEADING_PERIOD_DEG, 0.0, HEADING_GRID_STEP_DEG) \
                + HEADING_GRID_STEP_DEG:
            if any(abs(float(wrap_deg((g - o) * 4.0)) / 4.0) < HEADING_GRID_STEP_DEG / 2.0
                   for o, _ in out):
                continue
            out.append((float(g), robust.solve(
                {node: index[node]}, {node: NodePose(node, 0.0, 0.0, float(g))},
                MapQuality.NONE, [], carrier_hz, companion_pull=companion_pull)))
    return out


def _guess_chi2(guess: PoseGuess, phi1_deg: float, p2: NodePose) -> float:
    """χ² of node 2's pose ``p2`` (walls' frame where node 1's heading is ``phi1_deg``)
    against the guess (node 1's own frame), position and heading in the guess's σ."""
    c, s = math.cos(math.radians(-phi1_deg)), math.sin(math.radians(-phi1_deg))
    xb, yb = c * p2.x_m - s * p2.y_m, s * p2.x_m + c * p2.y_m
    dh = float(wrap_deg(p2.heading_deg - phi1_deg - guess.heading_deg))
    return ((xb - guess.x_m) ** 2 + (yb - guess.y_m) ** 2) / guess.sigma_m ** 2 \
        + (dh / guess.sigma_deg) ** 2


def check_guess(guess: PoseGuess) -> None:
    """Raise :class:`EstimatorError` for a guess that is no usable pose with positive σ."""
    if not isinstance(guess, PoseGuess):
        raise EstimatorError(f"pose_guess must be a PoseGuess, got {type(guess).__name__}")
    for name in ("x_m", "y_m", "heading_deg", "sigma_m", "sigma_deg"):
        v = getattr(guess, name)
        if not (isinstance(v, int | float) and math.isfinite(v)):
            raise EstimatorError(f"pose_guess {name} must be finite, got {v!r}")
    if guess.sigma_m <= 0 or guess.sigma_deg <= 0:
        raise EstimatorError(f"pose_guess σ must be > 0, got {guess.sigma_m!r} m, "
                             f"{guess.sigma_deg!r}°")


def _fit_candidate(c: dict, poses: dict[int, NodePose],
                   index: dict[int, dict[int, SectorEchoes]], quality: MapQuality,
                   notes: list[str], carrier_hz: float, companion_pull: bool,
                   pose_guess: PoseGuess | None) -> None:
    """Stage 3 for one start (module doc): the joint fit from ``poses``, node 1's heading
    brought back into (−90°, 0], and the robust solve there; ``c`` gains the fitted pose,
    its σ (node 1's heading, node 2's x, y, heading), score, fit loss and, with a guess,
    its χ² against it."""
    kw = dict(carrier_hz=carrier_hz, companion_pull=companion_pull)
    sig = np.full(4, math.inf)
    wsig = np.full(4, math.nan)
    loss = math.inf
    for _ in range(RELPOSE_REFINE_ITERATIONS):
        room = robust.solve(index, poses, quality, list(notes), carrier_hz,
                            companion_pull=companion_pull)
        poses, sig, wsig, loss = refine_relative_pose(index, poses, room, **kw)
    turns = math.ceil(poses[1].heading_deg / HEADING_PERIOD_DEG)
    if turns:  # node 1's heading back into (−90°, 0]: the same room, renamed
        poses = _turn_poses(poses, turns)
        for _ in range(turns % 4):  # σ follow the coordinates they belong to
            sig = sig[[0, 2, 1, 3]]
            wsig = wsig[[2, 3, 1, 0]]
    poses[2] = NodePose(2, poses[2].x_m, poses[2].y_m,
                        float(wrap_deg(poses[2].heading_deg)))
    room = robust.solve(index, poses, quality, list(notes), carrier_hz,
                        companion_pull=companion_pull)
    c.update(score=float(room.extras["joint_top"][0][0]), fit_loss=loss,
             x_m=poses[2].x_m, y_m=poses[2].y_m, heading_deg=poses[2].heading_deg,
             node1_heading_deg=poses[1].heading_deg,
             sigma=[float(v) for v in sig], _room=room, _poses=poses, _wall_sigma=wsig)
    if pose_guess is not None:
        c["guess_chi2"] = _guess_chi2(pose_guess, poses[1].heading_deg, poses[2])


def solve_unknown_relative_pose(index: dict[int, dict[int, SectorEchoes]],
                                body: dict[int, NodePose], quality: MapQuality,
                                notes: list[str], carrier_hz: float = k.DEFAULT_CARRIER_HZ, *,
                                companion_pull: bool = True,
                                pose_guess: PoseGuess | None = None) -> RoomMap:
    """The robust map with node 2's pose relative to node 1 found (module doc). ``body``:
    node 1 (heading None) and node 2 (pose all None); ``index``: both nodes' echoes."""
    if set(body) != {1, 2} or not body[2].unknown or body[1].heading_deg is not None:
        raise EstimatorError("an unknown relative pose needs node 1 (heading None) and "
                             "node 2 (pose all None), with echoes of both")
    if pose_guess is not None:
        check_guess(pose_guess)
        if pose_guess.node_id != 2:
            raise EstimatorError(f"pose_guess is for node 2, got node {pose_guess.node_id}")
    # node 2's own heading is the less reliable (its solve is the one whose walls are turned
    # into node 1's naming): its whole coarse grid is tried besides its refined headings
    singles = {n: _single_node_maps(index, n, carrier_hz, companion_pull, grid=n == 2)
               for n in (1, 2)}
    candidates = []
    for i, (h1, room1) in enumerate(singles[1]):
        for j, (h2, room2) in enumerate(singles[2]):
            for c in _candidate_starts(room1, room2, h2):
                candidates.append(dict(c, node1_start_deg=h1, node2_start_deg=h2, starts=(i, j),
                                       kept=False, score=None, fit_loss=None))
    finite = [c["dimension_mismatch_m"] for c in candidates
              if math.isfinite(c["dimension_mismatch_m"])]
    best_mismatch = min(finite) if finite else math.nan
    out_notes = list(notes)

    def start_poses(c: dict) -> dict[int, NodePose]:
        return {1: NodePose(1, 0.0, 0.0, c["node1_start_deg"]),
                2: NodePose(2, c["x_m"], c["y_m"], c["heading_deg"])}

    # screening: the robust joint score at each start that passes the dimension test, the
    # best twin pairs fitted
    pairs: dict[tuple, list[dict]] = {}
    for c in candidates:
        if not (math.isfinite(c["x_m"]) and math.isfinite(c["y_m"])):
            continue
        if finite and math.isfinite(c["dimension_mismatch_m"]) and \
                c["dimension_mismatch_m"] > best_mismatch + RELPOSE_DIM_TIE_M:
            continue
        try:
            room = robust.solve(index, start_poses(c), quality, list(notes), carrier_hz,
                                companion_pull=companion_pull)
        except EstimatorError as exc:  # no wall supported from there: not a candidate
            log.debug("relative pose: start %s q%d dropped: %s", c["starts"],
                      c["quarter_turn"], exc)
            continue
        c["start_score"] = float(room.extras["joint_top"][0][0])
        pairs.setdefault((c["starts"], c["quarter_turn"] % 2), []).append(c)
    if not pairs:
        raise EstimatorError("relative pose: no quarter-turn naming of node 2's walls places "
                             "node 2 (the single-node solves left an axis unseen)")
    ranked = sorted(pairs.values(), key=lambda g: -max(c["start_score"] for c in g))
    for group in ranked[:RELPOSE_FITTED_PAIRS]:
        for c in group:
            c["kept"] = True
    for c in candidates:
        if c["kept"]:
            try:
                _fit_candidate(c, start_poses(c), index, quality, notes, carrier_hz,
                               companion_pull, pose_guess)
            except EstimatorError as exc:  # the fit left no wall supported
                c["kept"] = False
                out_notes.append(f"relative pose: start {c['starts']} quarter turn "
                                 f"{c['quarter_turn']} dropped: {exc}")
    if not any(c["score"] is not None for c in candidates):
        raise EstimatorError("relative pose: no candidate pose of node 2 could be fitted")
    # fits that converged to the same poses are one candidate (the better scored)
    fitted = sorted((c for c in candidates if c["score"] is not None), key=lambda c: -c["score"])
    for i, c in enumerate(fitted):
        for o in fitted[:i]:
            if o.get("duplicate_of") is None and math.hypot(
                    c["x_m"] - o["x_m"], c["y_m"] - o["y_m"]) <= DUPLICATE_POSITION_M and abs(
                    float(wrap_deg(c["heading_deg"] - o["heading_deg"]))) \
                    <= DUPLICATE_HEADING_DEG and abs(float(wrap_deg(
                    c["node1_heading_deg"] - o["node1_heading_deg"]))) <= DUPLICATE_HEADING_DEG:
                c["duplicate_of"] = (o["starts"], o["quarter_turn"])
                c["_dup"] = o
                break
    solved = [c for c in candidates if c["score"] is not None and c.get("duplicate_of") is None]
    best = max(c["score"] for c in solved)
    near = {id(c) for c in solved if c["score"] >= best - RELPOSE_TIE_MARGIN}

    def kept_as(c: dict) -> dict:
        """The fitted candidate a duplicate was merged into."""
        while c.get("_dup") is not None:
            c = c["_dup"]
        return c

    # the 180° twin of a candidate explains the echoes as well as it does whatever the two
    # fits' scores say (their difference is the fits' noise): it ties with it. Twins are
    # the fits from one start with quarter turns q and q + 2, each as kept after merging.
    by_key = {(c["starts"], c["quarter_turn"]): c for c in fitted}
    tied_ids = set(near)
    for c in fitted:
        twin = by_key.get((c["starts"], (c["quarter_turn"] + 2) % 4))
        if id(kept_as(c)) in near and twin is not None:
            tied_ids.add(id(kept_as(twin)))
    tied = [c for c in solved if id(c) in tied_ids]
    if pose_guess is not None:
        tied.sort(key=lambda c: c["guess_chi2"])
        chosen = tied[0]
        ambiguous = any(c["guess_chi2"] - chosen["guess_chi2"] < GUESS_DECISIVE_CHI2
                        for c in tied[1:])
        if chosen["guess_chi2"] > GUESS_FAR_CHI2:
            out_notes.append(f"relative pose: the chosen pose is χ² {chosen['guess_chi2']:.1f} "
                             "from the guess")
    else:
        tied.sort(key=lambda c: -c["score"])
        chosen = tied[0]
        ambiguous = len(tied) > 1
    for c in candidates:
        c["tied"] = any(c is t for t in tied)
        c["chosen"] = c is chosen
    room, poses, sig, wsig = chosen["_room"], chosen["_poses"], np.array(chosen["sigma"]), \
        chosen["_wall_sigma"]
    quality = room.quality
    if ambiguous:
        quality |= MapQuality.RELATIVE_POSE_AMBIGUOUS
        out_notes.append("relative pose: " + ", ".join(
            f"quarter turn {c['quarter_turn']} (score {c['score']:.2f})" for c in tied)
            + " explain the echoes alike")
    if not (sig[0] <= HEADING_UNCERTAIN_SIGMA_DEG and sig[3] <= HEADING_UNCERTAIN_SIGMA_DEG):
        quality |= MapQuality.HEADING_UNCERTAIN
        out_notes.append(f"heading: σ {sig[0]:.1f}° (node 1), {sig[3]:.1f}° (node 2) of the "
                         "joint fit")
    sigma = np.array(room.sigma_m, dtype=float)
    joint = np.hypot(wsig, robust.RANGE_MODEL_SIGMA_M)
    sigma = np.where(np.isfinite(joint), np.maximum(sigma, joint), sigma)
    listed = [{key: (round(v, 4) if isinstance(v, float) else v) for key, v in c.items()
               if not key.startswith("_")} for c in candidates if "start_score" in c]
    extras = dict(room.extras, notes=list(room.extras.get("notes", [])) + out_notes,
                  relative_pose={"candidates": listed, "ambiguous": bool(ambiguous),
                                 "guess": None if pose_guess is None else {
                                     "x_m": pose_guess.x_m, "y_m": pose_guess.y_m,
                                     "heading_deg": pose_guess.heading_deg,
                                     "sigma_m": pose_guess.sigma_m,
                                     "sigma_deg": pose_guess.sigma_deg},
                                 "single_node_headings_deg": [
                                     [h for h, _ in singles[n]] for n in (1, 2)]})
    log.debug("relative pose: chose quarter turn %d of %d tied", chosen["quarter_turn"],
              len(tied))
    return RoomMap(walls_m=room.walls_m, sigma_m=tuple(float(s) for s in sigma),
                   poses=(poses[1], poses[2]), wall_distances_m=room.wall_distances_m,
                   method="robust", sweeps=room.sweeps, quality=quality, extras=extras,
                   heading_sigma_deg={1: float(sig[0]), 2: float(sig[3])},
                   pose_sigma={2: (float(sig[1]), float(sig[2]), float(sig[3]))})
