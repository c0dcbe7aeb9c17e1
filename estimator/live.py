"""Incremental estimation: one sweep at a time from either node.

:class:`LiveEstimator` keeps the last few sweeps of every node, merges each sector's echoes
across them (echoes that persist over sweeps are averaged, their σ shrinks; echoes seen in
fewer than half of the sweeps are dropped as noise), and re-solves the room after each
sweep. It degrades gracefully: a node that has not reported for ``stale_after_s`` seconds
or a sector missing from every held sweep is left out and the map is flagged
(DEGRADED, SINGLE_NODE, WALL_UNOBSERVED) — never silently wrong. A sweep with invalid
values is rejected and counted; the previous map stays current.

With the robust method an update does not redo the hypothesis search (which echoes are
which walls, stages 3–4 of :mod:`.robust`) when the echoes agree with the ones the current
hypothesis was chosen on: each map is the refined fit (stage 5) of that hypothesis to all
held echoes, a fraction of a full solve. When a node's merged echoes have moved on (an echo
came or went, moved by more than :data:`AGREE_SIGMA` of its range σ or changed by more than
:data:`AGREE_DB` in amplitude), the map of that update is still refined under the current
hypothesis and the search is redone on those echoes by :meth:`LiveEstimator.prepare` —
between sweeps when the caller has time for it, otherwise at the start of the next update —
so the next map uses it. Either way the maps depend only on the sequence of updates. The
first estimate, and one after the contributing nodes or their poses change, is a full
solve.

Node 1's heading None (the room's orientation unknown; the poses in node 1's own frame, as
:class:`~.types.NodePose` says): a full solve is :func:`.heading.solve_unknown_heading` —
the first of the contributing nodes with the coarse search over the 90° period (~0.5 s),
the searches redone when echoes moved on started at the current map's heading (a few
robust solves, ~0.15 s). A refit that moves the heading by less than
:data:`HEADING_SETTLED_SIGMA` of its σ (and does not flag it HEADING_UNCERTAIN) settles it:
later searches of the same nodes are robust solves at the settled heading (as fast as with
known headings; ``heading_holds`` in the counters) until the set of nodes or their poses
changes, which searches the whole period again. A hypothesis then holds the heading
it was found at, and its refined fits run with the poses turned into the walls' frame there
(:func:`.geometry.body_to_wall_frame`): every map carries those poses, the heading's σ
(``heading_sigma_deg``), HEADING_UNCERTAIN when the full solve flagged it, and the walls'
share of σ that the heading's σ gave the full solve. The robust method only: the paper's
needs the headings.

Node 2's pose unknown too (all None; ``pose_guess``: an optional coarse guess,
:class:`~.types.PoseGuess`): node 1 alone is mapped with its heading found as above; the
first full solve with both nodes is :func:`.relpose.solve_unknown_relative_pose` (1–3 s of
CPU), and later searches of the same nodes hold the poses it found (robust solves at them,
``pose_holds``; ``pose_searches`` counts the searches). Every map with node 2 carries its
found pose, ``pose_sigma``, both headings' σ and RELATIVE_POSE_AMBIGUOUS when the search
could not choose between candidate poses (without a guess, always: the 180° twin).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Iterable

import numpy as np

from sectormap.dsp.types import Echo, EchoFlags, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.geometry import (
    body_to_wall_frame,
    heading_unknown,
    relative_pose_unknown,
    validate_poses,
    wrap_deg,
)
from sectormap.estimator.heading import solve_unknown_heading
from sectormap.estimator.inputs import LEAKAGE_RESIDUE_RTT_S, check_echo
from sectormap.estimator.paper import estimate_paper
from sectormap.estimator.relpose import solve_unknown_relative_pose
from sectormap.estimator.robust import (
    MIN_RANGE_SIGMA_M,
    model_sigma_m,
    refine_hypothesis,
    solve,
)
from sectormap.estimator.types import MapQuality, NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface import base as k

log = logging.getLogger(__name__)

DEFAULT_HISTORY_SWEEPS = 8  # sweeps per node merged into one estimate
DEFAULT_STALE_AFTER_S = 5.0  # a node silent this long is left out
MERGE_TOL_M = 0.10  # echoes of one sector within this of a cluster's mean join it
MERGE_TOL_SIGMA = 2.5  # ... or within this many of the echo's own σ, if larger
MIN_PERSISTENCE = 0.5  # share of held sweeps an echo must appear in to be used
# A node's merged echoes agree with those a hypothesis was chosen on when every sector holds
# as many echoes, each within this many of its range σ (the robust estimator's) and this
# many dB in amplitude of its counterpart.
AGREE_SIGMA = 1.0
AGREE_DB = 3.0
# Node 1's heading unknown: a search redone from the current heading that moves it by less
# than this share of its σ settles it; later searches of the same nodes hold it (a robust
# solve at that heading, ~30 ms, instead of a refit of the heading, ~0.13 s)
HEADING_SETTLED_SIGMA = 0.1


def merge_sweeps(sweeps: list[list[SectorEchoes]]) -> dict[int, SectorEchoes]:
    """Merge several sweeps of one node into one SectorEchoes per sector.

    Echoes of a sector within :data:`MERGE_TOL_M` of each other across sweeps form one
    echo: RTT the inverse-variance mean, σ the larger of the combined σ and the spread over
    sweeps divided by √n, |amplitude| the mean; clusters seen in fewer than
    :data:`MIN_PERSISTENCE` of the sweeps that observed the sector are dropped.

    Clustering is one pass over the sector's echoes in RTT order (running sums per
    cluster); the statistics of all kept clusters of one size are computed as one array
    ``[clusters, size]`` (the same reductions, row by row, as one cluster at a time).
    """
    per_sector: dict[int, list[SectorEchoes]] = {}
    for sweep in sweeps:
        for se in sweep:
            per_sector.setdefault(se.sector, []).append(se)
    tol_s = 2.0 * MERGE_TOL_M / k.SPEED_OF_LIGHT_M_S
    kept: dict[int, list[list[Echo]]] = {}
    by_size: dict[int, list[tuple[int, int]]] = {}  # cluster size -> (sector, index in kept)
    for sector, ses in per_sector.items():
        clusters = _cluster_sector(ses, tol_s)
        min_seen = MIN_PERSISTENCE * len(ses)
        # a cluster holds at most one echo per sweep: its size is the sweeps that saw it
        kept[sector] = [c for c in clusters if len(c) >= min_seen]
        for j, c in enumerate(kept[sector]):
            by_size.setdefault(len(c), []).append((sector, j))
    stats: dict[tuple[int, int], tuple[float, float, float, float]] = {}
    for size, where in by_size.items():
        for key, row in zip(where, _cluster_stats([kept[s][j] for s, j in where], size),
                            strict=True):
            stats[key] = row
    strongest_off = ~int(EchoFlags.STRONGEST)
    out = {}
    for sector, ses in per_sector.items():
        merged = []
        for j, c in enumerate(kept[sector]):
            mean, s, amp, snr = stats[(sector, j)]
            flags = 0
            for e in c:
                flags |= int(e.flags) & strongest_off
            merged.append(Echo(sector, mean, s, snr, complex(amp), EchoFlags(flags)))
        if merged:
            ib = int(np.argmax([abs(e.amplitude) for e in merged]))
            merged[ib] = Echo(sector, merged[ib].rtt_s, merged[ib].sigma_s, merged[ib].snr_db,
                              merged[ib].amplitude, merged[ib].flags | EchoFlags.STRONGEST)
        n_sweeps = len(ses)
        zero = sum(1 for se in ses if se.flags & EchoFlags.ZERO_DELAY_MAX) * 2 > n_sweeps
        flags = EchoFlags.ZERO_DELAY_MAX if zero else EchoFlags.NONE
        last = ses[-1]
        out[sector] = SectorEchoes(last.node_id, last.sweep_id, sector, tuple(merged),
                                   float(np.mean([se.noise_floor_db for se in ses])), flags)
    return out


def _cluster_sector(ses: list[SectorEchoes], tol_s: float) -> list[list[Echo]]:
    """One sector's echoes over sweeps (``ses``, one per sweep) grouped into clusters.

    In RTT order, an echo joins the nearest of the last three clusters whose mean RTT is
    within the tolerance (``tol_s`` or :data:`MERGE_TOL_SIGMA` × its σ, the larger) and
    that has no echo of the same sweep yet; otherwise it opens a cluster.
    """
    # (RTT, position) sorts as a stable sort on RTT would
    tagged = sorted((e.rtt_s, pos, i, max(tol_s, MERGE_TOL_SIGMA * e.sigma_s), e)
                    for pos, (i, e) in enumerate((i, e) for i, se in enumerate(ses)
                                                 for e in se.echoes))
    members: list[list[Echo]] = []
    sums: list[float] = []  # running RTT sums, in member order (as sum() over the members)
    sweeps_in: list[set[int]] = []
    for rtt, _pos, i, tol_e, e in tagged:
        best_j = -1
        best_d = 0.0
        n = len(members)
        for j in range(n - 3 if n > 3 else 0, n):
            d = abs(rtt - sums[j] / len(members[j]))
            if d <= tol_e and i not in sweeps_in[j] and (best_j < 0 or d < best_d):
                best_j, best_d = j, d
        if best_j < 0:
            members.append([e])
            sums.append(0 + rtt)
            sweeps_in.append({i})
        else:
            members[best_j].append(e)
            sums[best_j] += rtt
            sweeps_in[best_j].add(i)
    return members


def _cluster_stats(clusters: list[list[Echo]], size: int
                   ) -> list[tuple[float, float, float, float]]:
    """(RTT s, σ s, mean |amplitude|, SNR dB) of clusters of ``size`` echoes each.

    RTT: inverse-variance mean; σ: the combined σ, or the spread of the RTTs over √size
    when that is larger; SNR: of the mean linear SNR.
    """
    rtt = np.array([[e.rtt_s for e in c] for c in clusters], dtype=np.float64)
    sig = np.array([[max(e.sigma_s, 1e-12) for e in c] for c in clusters], dtype=np.float64)
    amp = np.array([[abs(e.amplitude) for e in c] for c in clusters], dtype=np.float64)
    snr_lin = np.array([[10 ** (e.snr_db / 10) for e in c] for c in clusters],
                       dtype=np.float64)
    w = 1.0 / sig ** 2
    w_sum = np.sum(w, axis=1)
    mean = np.sum(w * rtt, axis=1) / w_sum
    s = 1.0 / np.sqrt(w_sum)
    if size > 1:
        s = np.maximum(s, np.std(rtt, axis=1, ddof=1) / math.sqrt(size))
    amp_mean = np.mean(amp, axis=1)
    snr_db = 10 * np.log10(np.mean(snr_lin, axis=1))
    return [(float(a), float(b), float(c), float(d))
            for a, b, c, d in zip(mean, s, amp_mean, snr_db, strict=True)]


def _drop_negative(sweep: list[SectorEchoes]) -> tuple[list[SectorEchoes], list[str]]:
    """Echoes with RTT < 0 removed (leakage residue; beyond one tap: noted as suspect)."""
    out, notes = [], []
    for se in sweep:
        if any(e.rtt_s < 0.0 for e in se.echoes):
            for e in se.echoes:
                if e.rtt_s < 0.0:
                    kind = ("beyond the leakage residue" if e.rtt_s < -LEAKAGE_RESIDUE_RTT_S
                            else "leakage residue")
                    notes.append(f"node {se.node_id} sector {se.sector}: RTT {e.rtt_s!r} s "
                                 f"dropped ({kind})")
            se = dataclasses.replace(se, echoes=tuple(e for e in se.echoes if e.rtt_s >= 0.0))
        out.append(se)
    return out, notes


def _evidence(sectors: dict[int, SectorEchoes]) -> dict[int, tuple[tuple[float, float, float],
                                                                     ...]]:
    """A node's merged echoes as the agreement test compares them: per sector, in RTT order,
    (range m, range σ m as the robust estimator takes it, |amplitude|)."""
    c2 = k.SPEED_OF_LIGHT_M_S / 2.0
    out = {}
    for s, se in sectors.items():
        rows = []
        for e in sorted(se.echoes, key=lambda e: e.rtt_s):
            r = e.rtt_s * c2
            rows.append((r, math.hypot(max(e.sigma_s * c2, MIN_RANGE_SIGMA_M), model_sigma_m(r)),
                         abs(e.amplitude)))
        out[s] = tuple(rows)
    return out


def _agrees(a: dict[int, tuple[tuple[float, float, float], ...]],
            b: dict[int, tuple[tuple[float, float, float], ...]]) -> bool:
    """Whether two :func:`_evidence` of one node agree (see :data:`AGREE_SIGMA`)."""
    if a.keys() != b.keys():
        return False
    amp_ratio = 10.0 ** (AGREE_DB / 20.0)
    for s, rows in a.items():
        other = b[s]
        if len(rows) != len(other):
            return False
        for (r1, s1, a1), (r2, s2, a2) in zip(rows, other, strict=True):
            if abs(r1 - r2) > AGREE_SIGMA * min(s1, s2):
                return False
            lo, hi = min(a1, a2), max(a1, a2)
            if hi > lo * amp_ratio:
                return False
    return True


@dataclasses.dataclass
class _Hypothesis:
    """The robust joint choice a full solve made, and the echoes it was made on."""

    map: RoomMap  # the full solve's map (extras: hypothesis_m, candidates_m, joint_top)
    given: dict[int, NodePose]  # the poses the solve was given (node 1's own frame if
    #   the heading was unknown)
    poses: dict[int, NodePose]  # ... in the walls' frame: those its fits run with
    evidence: dict[int, dict]  # node -> _evidence of its merged echoes
    merged: dict[int, dict[int, SectorEchoes]]  # the merged echoes themselves
    quality: MapQuality  # what the solve added to the caller's quality (walls unobserved)
    notes: list[str]  # ... and to the caller's notes
    walls_m: tuple[float, float, float, float]  # the walls last fitted under it
    # heading unknown: the share of each wall's σ (m) the heading's σ gave the full solve
    heading_spread_m: np.ndarray | None = None


class LiveEstimator:
    """The current room map, updated one sweep at a time.

    ``poses``: the nodes' poses in node 1's frame (known, as in the paper; or node 1's
    heading None, robust method only: see the module doc); ``method``:
    ``"robust"`` (default) or ``"paper"``; ``history_sweeps``: sweeps per node merged;
    ``stale_after_s``: a node silent this long (by the ``now_s`` given to :meth:`update`,
    default ``time.monotonic()``) no longer contributes.
    """

    def __init__(self, poses: Iterable[NodePose], method: str = "robust", *,
                 history_sweeps: int = DEFAULT_HISTORY_SWEEPS,
                 stale_after_s: float = DEFAULT_STALE_AFTER_S,
                 carrier_hz: float = k.DEFAULT_CARRIER_HZ,
                 bandwidth_hz: float = k.DEFAULT_BANDWIDTH_HZ,
                 companion_pull: bool = True, pose_guess: PoseGuess | None = None) -> None:
        if method not in ("robust", "paper"):
            raise EstimatorError(f"method must be 'robust' or 'paper', got {method!r}")
        if not (isinstance(history_sweeps, int) and history_sweeps >= 1):
            raise EstimatorError(f"history_sweeps must be an integer >= 1, got "
                                 f"{history_sweeps!r}")
        if not (math.isfinite(stale_after_s) and stale_after_s > 0):
            raise EstimatorError(f"stale_after_s must be positive, got {stale_after_s!r}")
        self.poses = validate_poses(list(poses))
        self.heading_unknown = heading_unknown(self.poses)
        if self.heading_unknown and method != "robust":
            raise EstimatorError("the paper method needs the nodes' headings (wall-aligned); "
                                 "node 1's heading unknown needs method 'robust'")
        self.pose_unknown = relative_pose_unknown(self.poses)
        if pose_guess is not None and not self.pose_unknown:
            raise EstimatorError("pose_guess chooses among candidate poses of node 2 when its "
                                 "pose is unknown (all None); node 2's pose was given")
        self.pose_guess = pose_guess
        self.method = method
        self.carrier_hz = carrier_hz
        self.bandwidth_hz = bandwidth_hz
        self.companion_pull = bool(companion_pull)
        self.stale_after_s = float(stale_after_s)
        self._history: dict[int, deque[list[SectorEchoes]]] = {
            n: deque(maxlen=history_sweeps) for n in self.poses}
        # each node's merged history, dropped when a sweep of that node arrives: an update
        # re-merges only the node that swept
        self._merged: dict[int, dict[int, SectorEchoes]] = {}
        self._last_seen_s: dict[int, float] = {}
        self.current: RoomMap | None = None
        self.counters = {"sweeps": 0, "rejected_sweeps": 0, "estimates": 0,
                         "failed_estimates": 0, "negative_rtt_dropped": 0,
                         "bad_capture_sectors": 0}
        if method == "robust":
            self.counters.update(full_solves=0, refined_updates=0)
            if self.heading_unknown:  # full solves with the coarse search / from a heading
                self.counters.update(heading_searches=0, heading_refits=0, heading_holds=0)
            if self.pose_unknown:  # full solves that found node 2's pose / held it
                self.counters.update(pose_searches=0, pose_holds=0)
        self._negative_notes: list[str] = []
        self._hypothesis: _Hypothesis | None = None
        # node 1's heading settled (walls' frame), the map it was found in and its share of
        # the walls' σ: what later searches of the same nodes hold
        self._settled: tuple[float, RoomMap, np.ndarray] | None = None
        # node 2's pose found (the poses in the walls' frame), the map it was found in and
        # its share of the walls' σ: what later searches of the same nodes hold
        self._found: tuple[dict[int, NodePose], RoomMap, np.ndarray] | None = None
        # the inputs of the last estimate when its echoes no longer agreed with the
        # hypothesis: prepare() searches them
        self._pending: tuple | None = None

    def update(self, sweep: Iterable[SectorEchoes], now_s: float | None = None) -> RoomMap | None:
        """Add one sweep (SectorEchoes of one node, any subset of sectors) and re-estimate.

        Returns the new current map (or the previous one, or ``None`` before any estimate,
        when the sweep was rejected or no estimate is possible yet). Rejections and failed
        estimates are counted in :attr:`counters` and logged, not raised.
        """
        now = time.monotonic() if now_s is None else float(now_s)
        sweep = list(sweep)
        try:
            node_id = self._check_sweep(sweep)
        except EstimatorError as exc:
            self.counters["rejected_sweeps"] += 1
            log.warning("sweep rejected: %s", exc)
            return self.current
        self.counters["sweeps"] += 1
        bad = [se for se in sweep if se.flags & EchoFlags.BAD_CAPTURE]
        if bad:  # the capture behind them was not good: those sectors count as missing
            self.counters["bad_capture_sectors"] += len(bad)
            sweep = [se for se in sweep if not se.flags & EchoFlags.BAD_CAPTURE]
        sweep, dropped = _drop_negative(sweep)
        self._negative_notes = dropped
        self.counters["negative_rtt_dropped"] += len(dropped)
        self._history[node_id].append(sweep)
        self._merged.pop(node_id, None)
        self._last_seen_s[node_id] = now
        return self._estimate(now)

    def _check_sweep(self, sweep: list[SectorEchoes]) -> int:
        if not sweep:
            raise EstimatorError("empty sweep")
        ids = {se.node_id for se in sweep}
        if len(ids) != 1:
            raise EstimatorError(f"a sweep must come from one node, got nodes {sorted(ids)}")
        node_id = ids.pop()
        if node_id not in self.poses:
            raise EstimatorError(f"sweep from node {node_id}, which has no pose "
                                 f"(known: {sorted(self.poses)})")
        sectors = [se.sector for se in sweep]
        if len(set(sectors)) != len(sectors):
            raise EstimatorError(f"node {node_id}: a sector appears twice in one sweep")
        for se in sweep:
            if not (isinstance(se.sector, int) and 0 <= se.sector < k.N_SECTORS):
                raise EstimatorError(f"node {node_id}: sector {se.sector!r} not 0..7")
            for e in se.echoes:
                check_echo(e, node_id, se.sector)
        return node_id

    def _estimate(self, now: float) -> RoomMap | None:
        index: dict[int, dict[int, SectorEchoes]] = {}
        quality = MapQuality.NONE
        notes: list[str] = []
        beyond_residue = [n for n in self._negative_notes if "beyond" in n]
        if beyond_residue:
            quality |= MapQuality.DEGRADED
            notes += beyond_residue
        for node_id, hist in self._history.items():
            if not hist:
                continue
            if now - self._last_seen_s.get(node_id, -math.inf) > self.stale_after_s:
                quality |= MapQuality.DEGRADED
                notes.append(f"node {node_id}: stale (no sweep for "
                             f"{now - self._last_seen_s[node_id]:.1f} s), left out")
                continue
            merged = self._merged.get(node_id)
            if merged is None:
                merged = self._merged[node_id] = merge_sweeps(list(hist))
            merged = dict(merged)  # the estimators get their own index
            missing = sorted(set(range(k.N_SECTORS)) - set(merged))
            if missing:
                quality |= MapQuality.DEGRADED
                notes.append(f"node {node_id}: sectors {missing} missing")
            index[node_id] = merged
        if not index:
            return self.current
        absent = sorted(set(self.poses) - set(index))
        if absent:
            quality |= MapQuality.DEGRADED
            notes.append(f"nodes {absent} not contributing")
        if len(index) == 1:
            quality |= MapQuality.SINGLE_NODE
        by_id = {n: self.poses[n] for n in index}
        if 1 not in by_id and any(p.unknown for p in by_id.values()):
            # node 2's pose is relative to node 1: without node 1's echoes there is no frame
            # to place it in, so no map until node 1 contributes again
            return self.current
        try:
            if self.method == "robust":
                m = self._robust(index, by_id, quality, notes)
            else:
                m = estimate_paper([se for s in index.values() for se in s.values()],
                                   list(by_id.values()), bandwidth_hz=self.bandwidth_hz)
                m = RoomMap(m.walls_m, m.sigma_m, m.poses, m.wall_distances_m, m.method,
                            m.sweeps, m.quality | quality,
                            {**m.extras, "notes": notes + m.extras.get("notes", [])})
        except EstimatorError as exc:
            self.counters["failed_estimates"] += 1
            log.warning("estimate failed: %s", exc)
            return self.current
        sweeps = tuple(sorted({(se[0].node_id, se[0].sweep_id) for h in self._history.values()
                               for se in h if se}))
        m = dataclasses.replace(m, sweeps=sweeps, extras={**m.extras, "sweeps_per_node": {
            n: len(self._history[n]) for n in index}})
        self.counters["estimates"] += 1
        self.current = m
        return m

    def prepare(self) -> None:
        """Redo the robust hypothesis search on the echoes of the last estimate if they no
        longer agreed with the current hypothesis (nothing otherwise, and nothing with the
        paper method). Call it between sweeps: the next :meth:`update` does it first
        otherwise, with the same outcome, so maps never depend on when (or whether) it was
        called."""
        if self._pending is None:
            return
        index, by_id, quality, notes = self._pending
        self._pending = None
        try:  # the same nodes as the current map: a heading to be found starts at its
            self._full_solve(index, by_id, quality, notes, self._current_heading_deg())
        except EstimatorError as exc:  # the refined maps go on under the old hypothesis
            self.counters["failed_estimates"] += 1
            log.warning("hypothesis search failed: %s", exc)

    def _full_solve(self, index: dict[int, dict[int, SectorEchoes]],
                    by_id: dict[int, NodePose], quality: MapQuality,
                    notes: list[str], start_deg: float | None = None) -> RoomMap:
        """The hypothesis search on these echoes; with node 1's heading unknown, from
        ``start_deg`` (walls' frame) or, ``None``, with the coarse search."""
        spread = None
        if self.pose_unknown and 2 in by_id and 1 in by_id:  # node 2's pose to be found
            if start_deg is not None and self._found is not None:  # the same nodes: held
                fit_poses, found, spread = self._found
                m = self._with_heading(solve(index, fit_poses, quality, list(notes),
                                             self.carrier_hz,
                                             companion_pull=self.companion_pull),
                                       found, spread)
                self.counters["pose_holds"] += 1
            else:
                m = solve_unknown_relative_pose(index, by_id, quality, list(notes),
                                                self.carrier_hz,
                                                companion_pull=self.companion_pull,
                                                pose_guess=self.pose_guess)
                fit_poses = {p.node_id: p for p in m.poses}
                spread = self._heading_share(index, fit_poses, quality, notes, m)
                self._found = (fit_poses, m, spread)
                self.counters["pose_searches"] += 1
        elif self.heading_unknown and start_deg is not None and self._settled is not None:
            phi, found, spread = self._settled  # a robust solve at the settled heading
            fit_poses = body_to_wall_frame(by_id, phi)
            m = self._with_heading(solve(index, fit_poses, quality, list(notes),
                                         self.carrier_hz, companion_pull=self.companion_pull),
                                   found, spread)
            self.counters["heading_holds"] += 1
        elif self.heading_unknown:
            m = solve_unknown_heading(index, by_id, quality, list(notes), self.carrier_hz,
                                      companion_pull=self.companion_pull,
                                      start_deg=start_deg)
            self.counters["heading_searches" if start_deg is None else "heading_refits"] += 1
            phi = m.extras["heading"]["node1_deg"]
            fit_poses = body_to_wall_frame(by_id, phi)
            spread = self._heading_share(index, fit_poses, quality, notes, m)
            sigma = m.heading_sigma_deg.get(1, math.inf)
            settled = (start_deg is not None and not m.quality & MapQuality.HEADING_UNCERTAIN
                       and abs(float(wrap_deg(phi - start_deg))) <= HEADING_SETTLED_SIGMA * sigma)
            self._settled = (phi, m, spread) if settled else None
        else:
            m = solve(index, by_id, quality, list(notes), self.carrier_hz,
                      companion_pull=self.companion_pull)
            fit_poses = dict(by_id)
        self.counters["full_solves"] += 1
        added = MapQuality(m.quality & ~quality & ~MapQuality.INCONSISTENT)
        if added & MapQuality.WALL_UNOBSERVED:
            added |= MapQuality.DEGRADED  # the solve sets both, whatever the caller had
        own_notes = [n for n in m.extras["notes"][len(notes):]
                     if not n.startswith("reduced chi2")]
        self._hypothesis = _Hypothesis(
            map=m, given=dict(by_id), poses=fit_poses, merged=dict(index),
            evidence={n: _evidence(sectors) for n, sectors in index.items()},
            quality=added, notes=own_notes, walls_m=m.walls_m, heading_spread_m=spread)
        return m

    def _heading_share(self, index: dict[int, dict[int, SectorEchoes]],
                       fit_poses: dict[int, NodePose], quality: MapQuality, notes: list[str],
                       m: RoomMap) -> np.ndarray:
        """The share (m, per wall) of the map ``m``'s σ that finding the poses gave it: the
        refit of a solve's own echoes at the found poses is that solve with the poses known,
        so what ``m``'s σ has on top of the refit's is that share."""
        own = refine_hypothesis(index, fit_poses, quality, list(notes), m, self.carrier_hz,
                                companion_pull=self.companion_pull)
        full_s, own_s = np.array(m.sigma_m), np.array(own.sigma_m)
        with np.errstate(invalid="ignore"):
            return np.sqrt(np.maximum(full_s ** 2 - own_s ** 2, 0.0))

    @staticmethod
    def _with_heading(m: RoomMap, found: RoomMap, spread: np.ndarray) -> RoomMap:
        """``m`` (a fit at the heading, or poses, ``found`` found) with their σ, their notes
        in extras, their share ``spread`` (m, per wall) of the walls' σ and the
        RELATIVE_POSE_AMBIGUOUS flag of the found poses."""
        sigma = np.array(m.sigma_m)
        sigma = np.where(np.isfinite(spread), np.hypot(sigma, spread), sigma)
        return dataclasses.replace(
            m, sigma_m=tuple(float(v) for v in sigma),
            extras={**m.extras, **{key: found.extras[key] for key in ("heading", "relative_pose")
                                   if key in found.extras}},
            quality=m.quality | (found.quality & MapQuality.RELATIVE_POSE_AMBIGUOUS),
            heading_sigma_deg=dict(found.heading_sigma_deg),
            pose_sigma=dict(found.pose_sigma))

    def _current_heading_deg(self) -> float | None:
        """Node 1's heading (walls' frame) in the current map, when it found one: where the
        next full solve starts."""
        m = self.current
        if m is None or not m.heading_sigma_deg:
            return None
        for p in m.poses:
            given = self.poses.get(p.node_id)
            if p.node_id in m.heading_sigma_deg and given is not None:
                return float(p.heading_deg - (given.heading_deg or 0.0))
        return None

    def _robust(self, index: dict[int, dict[int, SectorEchoes]], by_id: dict[int, NodePose],
                quality: MapQuality, notes: list[str]) -> RoomMap:
        """The robust map of these echoes: a full solve, or the refined fit of the current
        hypothesis (see the module doc)."""
        self.prepare()
        h = self._hypothesis
        if h is None or h.given != by_id:  # the first solve of these nodes: a heading to be
            # found is searched over the whole period (as a batch estimate does)
            return self._full_solve(index, by_id, quality, notes)
        m = refine_hypothesis(index, h.poses, quality | h.quality, notes + h.notes, h.map,
                              self.carrier_hz, companion_pull=self.companion_pull,
                              start_m=h.walls_m)
        h.walls_m = m.walls_m  # the next fit starts from this one
        if h.heading_spread_m is not None:
            m = self._with_heading(m, h.map, h.heading_spread_m)
        self.counters["refined_updates"] += 1
        for n, sectors in index.items():
            if sectors.keys() == h.merged[n].keys() and all(
                    se is h.merged[n][s] for s, se in sectors.items()):
                continue  # the very echoes the hypothesis was chosen on
            if not _agrees(_evidence(sectors), h.evidence[n]):
                self._pending = (index, by_id, quality, notes)
                break
        return m
