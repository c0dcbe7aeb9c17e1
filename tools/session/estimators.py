"""Estimators of a session: one interface, chosen by name.

:class:`Estimator` is what the survey, the fusion and replay feed: one sweep of one node in
(its SectorEchoes, its pose when known, and ``now_s``, the sweep's end on the capture
clock), the current map out (or ``None`` while it cannot estimate yet). Every estimator is
a function of that sequence of calls alone — no host clock is read — so a recording of a
run's inputs replays to the same maps bit for bit.

Registered (:data:`ESTIMATORS`, :func:`make_estimator`):

* ``"live-robust"`` (:data:`DEFAULT_FUSION_ESTIMATOR`, what the fusion, the survey and
  ``bench stream`` run): :class:`~sectormap.estimator.live.LiveEstimator` with the robust
  joint estimator over a few sweeps of history per node; an update refits the current
  hypothesis (~8 ms), the hypothesis search runs when the echoes stop agreeing with it, in
  :meth:`Estimator.idle` when the caller has time;
* ``"live"``: the same with the paper's method (~3 ms an update);
* ``"paper"``, ``"robust"``: that method on the latest sweep of each node.
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable, Sequence

from sectormap.dsp.types import SectorEchoes
from sectormap.estimator import METHODS, estimate
from sectormap.estimator.live import LiveEstimator
from sectormap.estimator.types import NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface.base import ConfigError, RadioConfig

log = logging.getLogger(__name__)

SESSION_NODES = 2  # a session's estimate waits for this many nodes' poses


class Estimator(abc.ABC):
    """One sweep of one node in, the current room map out."""

    name: str = ""

    @abc.abstractmethod
    def update(self, node_id: int, sector_echoes: Sequence[SectorEchoes],
               pose: NodePose | None, now_s: float) -> RoomMap | None:
        """Add node ``node_id``'s sweep (``pose``: its pose when known, else the last one
        given; ``now_s``: the sweep's end on the capture clock, s) and return the current
        map, or ``None`` while there is none."""

    @property
    def counters(self) -> dict[str, int]:
        """Sweeps taken, rejected, estimates made and failed (by name)."""
        return {}

    def idle(self) -> None:  # noqa: B027 (optional, nothing by default)
        """Work the estimator can do between sweeps to make the next :meth:`update` faster
        (a caller with time to spare calls it; the maps are the same either way)."""


class LiveSessionEstimator(Estimator):
    """:class:`~sectormap.estimator.live.LiveEstimator` (sweep history per node, merged
    echoes) as a session estimator.

    The live estimator is built once each of ``n_nodes`` nodes has a pose (given here or
    with its sweeps; node 2's may be unknown, all None) and rebuilt when a pose changes; it
    is clocked by ``now_s``. ``pose_guess``: a coarse guess of node 2's pose, given to the
    live estimator while node 2's pose is unknown.
    """

    def __init__(self, method: str, *, poses: Sequence[NodePose] = (),
                 n_nodes: int = SESSION_NODES, radio: RadioConfig | None = None,
                 pose_guess: PoseGuess | None = None) -> None:
        radio = radio or RadioConfig()
        self.method = method
        self.name = "live-robust" if method == "robust" else "live"
        self.n_nodes = n_nodes
        self.carrier_hz = radio.carrier_hz
        self.bandwidth_hz = radio.bandwidth_hz
        self._poses: dict[int, NodePose] = {q.node_id: q for q in poses}
        self.pose_guess = pose_guess
        self.inner: LiveEstimator | None = None
        self._build()

    def _build(self) -> None:
        if len(self._poses) >= self.n_nodes:
            unknown = any(q.unknown for q in self._poses.values())
            self.inner = LiveEstimator(list(self._poses.values()), self.method,
                                       carrier_hz=self.carrier_hz,
                                       bandwidth_hz=self.bandwidth_hz,
                                       pose_guess=self.pose_guess if unknown else None)

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.inner.counters) if self.inner is not None else {}

    def idle(self) -> None:
        if self.inner is not None:
            self.inner.prepare()

    def update(self, node_id: int, sector_echoes: Sequence[SectorEchoes],
               pose: NodePose | None, now_s: float) -> RoomMap | None:
        if pose is not None and self._poses.get(node_id) != pose:
            self._poses[node_id] = pose
            self.inner = None
            self._build()
        if self.inner is None:
            return None
        return self.inner.update(sector_echoes, now_s=now_s)


class LatestSweepEstimator(Estimator):
    """The room from the latest sweep of every node.

    Keeps each node's newest SectorEchoes and pose; once ``min_nodes`` nodes have reported
    with a pose, every update re-estimates the room with ``method`` (``"paper"``: the
    paper's method, ~1.5 ms; ``"robust"``: the joint robust estimator, ~15 ms).
    """

    def __init__(self, method: str = "paper", *, poses: Sequence[NodePose] = (),
                 min_nodes: int = SESSION_NODES, radio: RadioConfig | None = None,
                 pose_guess: PoseGuess | None = None) -> None:
        if method not in METHODS:
            raise ConfigError(f"unknown estimator method {method!r} (one of {METHODS})",
                              key="method", value=method)
        self.radio = radio or RadioConfig()
        self.method = self.name = method
        self.min_nodes = min_nodes
        self._echoes: dict[int, list[SectorEchoes]] = {}
        self._poses: dict[int, NodePose] = {q.node_id: q for q in poses}
        self.pose_guess = pose_guess  # node 2's pose unknown: a coarse guess of it
        self._counters = {"sweeps": 0, "estimates": 0}

    @property
    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def update(self, node_id: int, sector_echoes: Sequence[SectorEchoes],
               pose: NodePose | None, now_s: float) -> RoomMap | None:
        self._counters["sweeps"] += 1
        self._echoes[node_id] = list(sector_echoes)
        if pose is not None:
            self._poses[node_id] = pose
        ready = sorted(n for n in self._echoes if n in self._poses)
        if len(ready) < self.min_nodes:
            return None
        poses = [self._poses[n] for n in ready]
        room = estimate([se for n in ready for se in self._echoes[n]], poses, self.method,
                        carrier_hz=self.radio.carrier_hz, bandwidth_hz=self.radio.bandwidth_hz,
                        pose_guess=self.pose_guess if any(q.unknown for q in poses) else None)
        self._counters["estimates"] += 1
        return room


ESTIMATORS: dict[str, Callable[..., Estimator]] = {
    "live": lambda **kw: LiveSessionEstimator("paper", **kw),
    "live-robust": lambda **kw: LiveSessionEstimator("robust", **kw),
    "paper": lambda **kw: LatestSweepEstimator("paper", **kw),
    "robust": lambda **kw: LatestSweepEstimator("robust", **kw),
}
DEFAULT_FUSION_ESTIMATOR = "live-robust"  # what `sectormap fusion` runs unless told otherwise
# the live estimator of each method, as a session file's `session.method` names it
LIVE_ESTIMATOR_OF_METHOD = {"paper": "live", "robust": "live-robust"}


def make_estimator(name: str, *, poses: Sequence[NodePose] = (),
                   radio: RadioConfig | None = None,
                   pose_guess: PoseGuess | None = None) -> Estimator:
    """The estimator ``name`` (one of :data:`ESTIMATORS`) with the nodes' known ``poses``
    (node 2's may be unknown, all None), the session's ``radio`` and ``pose_guess`` (a
    coarse guess of node 2's unknown pose); :class:`ConfigError` naming the choices
    otherwise."""
    factory = ESTIMATORS.get(name)
    if factory is None:
        raise ConfigError(f"unknown estimator {name!r} (one of {', '.join(ESTIMATORS)})",
                          key="estimator", value=name)
    return factory(poses=poses, radio=radio, pose_guess=pose_guess)
