"""Opening a session: its nodes as sweep sources, and each node's calibration.

:func:`open_session_sources` opens the configured nodes — the built-in simulated pair, or
real nodes by their addresses — through the source registry (:mod:`.sources`);
:func:`session_calibrations` loads or measures every node's calibration and returns the
reference a recording embeds, so that a replay applies exactly the calibration the live
run used.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sectormap.dsp.calibration import Calibration, load_calibration, measure_calibration
from sectormap.dsp.sequences import SequenceSpec
from sectormap.estimator.evaluate import pair_headings
from sectormap.estimator.types import NodePose, PoseGuess
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.tools.session import config as sc
from sectormap.tools.session.sources import (
    SIM_NODE_IDS,
    NodeSweepSource,
    Truth,
    open_source,
)

log = logging.getLogger(__name__)

CALIBRATION_SWEEPS = 4  # sweeps averaged into a calibration measured at session start


@dataclass
class SessionNodes:
    """The opened nodes of a session with what is known about them."""

    sources: list[NodeSweepSource]
    truth: Truth | None = None  # ground truth when simulated
    antenna: dict | None = None  # the sector antennas, when known (SessionRecorder(antenna=))
    truth_info: dict = field(default_factory=dict)  # JSON-ready truth for output and metadata

    @property
    def poses(self) -> dict[int, NodePose]:
        return {s.node_id: s.pose for s in self.sources if s.pose is not None}

    @property
    def pose_guess(self) -> PoseGuess | None:
        """A coarse guess of node 2's unknown pose, when a source has one."""
        return next((s.pose_guess for s in self.sources if s.pose_guess is not None), None)

    @property
    def radios(self) -> dict[int, RadioConfig]:
        """The settings each node's radio applied (its actual, possibly coerced values)."""
        return {s.node_id: s.node.radio for s in self.sources if s.node.radio is not None}

    def estimator_radio(self, requested: RadioConfig) -> RadioConfig:
        """The settings the session's estimator works with: those the lowest-numbered
        node's radio applied (what a recording's first segment holds, so that replay
        builds the same estimator), or ``requested`` before any node is configured."""
        radios = self.radios
        return radios[min(radios)] if radios else requested

    def close(self) -> None:
        for s in self.sources:
            s.close()


def is_simulated(config: sc.SessionConfig) -> bool:
    """A session on the built-in simulated pair: no node names a transceiver, a switch or
    a pose (a node that does is opened exactly as addressed, whatever its args)."""
    return not any(n.radio or n.switch or n.pose is not None for n in config.nodes)


def _open_all(opener: Any, ids: list[int]) -> list[NodeSweepSource]:
    sources: list[NodeSweepSource] = []
    try:
        for node_id in ids:
            sources.append(opener(node_id))
    except BaseException:
        for s in sources:
            s.close()
        raise
    return sources


def sim_headings(config: sc.SessionConfig) -> tuple[float, float] | None:
    """The headings (deg, room frame) ``sim.headings`` turns the simulated pair to: as
    ``sectormap evaluate --headings`` turns pair ``pair`` of noise seed ``seed`` (random:
    seeded by ``seed + pair``); ``None`` for the scene's."""
    return pair_headings(config.sim_headings, config.sim_seed + config.sim_pair)


def open_sim_nodes(config: sc.SessionConfig, spec: SequenceSpec) -> SessionNodes:
    """Both nodes of the configured scenario and pair, opened through the driver layer
    (pyusb on the simulated USB bus, pyserial on the simulated switch), with their true
    poses, the room's truth and the simulated boards' system gain. ``sim.headings``: the
    nodes turned, and their poses in node 1's own frame (the room's orientation unknown
    to the estimator; :func:`.sources.open_sim_source`)."""
    turned = sim_headings(config)
    sources = _open_all(lambda n: open_source(
        "sim", n, scenario=config.sim_scenario, pair=config.sim_pair, seed=config.sim_seed,
        radio=config.radio, spec=spec, accumulate=config.accumulate, headings_deg=turned,
        relative_pose=config.sim_relative_pose),
        list(SIM_NODE_IDS))
    truth = sources[0].truth
    assert truth is not None  # a simulated source always knows its room
    info = {"scenario": config.sim_scenario, "pair": config.sim_pair,
            "walls_m": list(truth.walls_m),
            "room_size_m": [truth.walls_m[1] - truth.walls_m[0],
                            truth.walls_m[3] - truth.walls_m[2]],
            "wall_distances_m": {str(q.node_id): _wall_distances(truth.walls_m, q)
                                 for q in truth.poses}}
    if turned is not None:
        info["headings_deg"] = list(turned)
    if config.sim_relative_pose is not None:
        info["relative_pose"] = config.sim_relative_pose
        guess = next((s.pose_guess for s in sources if s.pose_guess is not None), None)
        if guess is not None:
            info["pose_guess"] = [guess.x_m, guess.y_m, guess.heading_deg]
    return SessionNodes(sources=sources, truth=truth, antenna=sources[0].antenna,
                        truth_info=info)


def _wall_distances(walls_m: tuple[float, ...], pose: NodePose) -> list[float]:
    """Distances (m) from a pose to the four walls (left, right, bottom, top)."""
    xl, xr, yb, yt = walls_m
    return [pose.x_m - xl, xr - pose.x_m, pose.y_m - yb, yt - pose.y_m]


def open_real_nodes(config: sc.SessionConfig, spec: SequenceSpec) -> SessionNodes:
    """Open the configured real nodes through the driver layer."""
    by_id = {n.id: n for n in config.nodes}
    for n in config.nodes:
        if n.pose is None:
            raise ConfigError(f"node {n.id} needs a pose [x_m, y_m, heading_deg]",
                              key=f"nodes[{n.id}].pose", value=None)
    return SessionNodes(sources=_open_all(lambda i: open_source(
        "node", i, radio_args=by_id[i].radio, switch=by_id[i].switch,
        pose=NodePose(i, *by_id[i].pose), radio=config.radio, spec=spec,
        accumulate=config.accumulate), sorted(by_id)))


def measure_node_calibration(source: NodeSweepSource, spec: SequenceSpec, *,
                             sweeps: int = CALIBRATION_SWEEPS) -> Calibration:
    """Measure a node's leakage and system-delay calibration from ``sweeps`` sweeps, taken
    at once on the calling thread (not paced, not on the source's radio thread)."""
    data = [list(source.node.sweep()) for _ in range(sweeps)]
    device = source.serial or f"node{source.node_id}"
    radio = source.node.radio
    return measure_calibration(data, spec, device=device, system_gain=source.system_gain,
                               rx_gain_db=radio.rx_gain_db if radio else None,
                               tx_power_dbm=radio.tx_power_dbm if radio else None)


def _sha256(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as exc:
        raise ConfigError(f"cannot read calibration file {path}: {exc.strerror}",
                          key="calibration.path", value=path) from exc


def session_calibrations(config: sc.SessionConfig, nodes: SessionNodes, spec: SequenceSpec,
                         *, simulated: bool) -> tuple[dict[int, Calibration | None], dict]:
    """Each node's calibration (file, or measured now) and the reference to record.

    The reference embeds every calibration's full contents, so a replay applies exactly the
    calibration the live run used even if the file changes or was never written.
    """
    by_id = {n.id: n for n in config.nodes}
    cals: dict[int, Calibration | None] = {}
    ref: dict[str, Any] = {}
    for source in nodes.sources:
        nc = by_id.get(source.node_id)
        path = (nc.calibration if nc is not None and nc.calibration else "") or \
            config.calibration_path
        cal: Calibration | None
        if path and not config.calibration_run:
            cal = load_calibration(path)
            # against the settings this node's radio applied (as the calibration was made)
            applied = source.node.radio or config.radio
            cal.check(sample_rate_hz=applied.sample_rate_hz, sequence=spec,
                      device=source.serial, rx_gain_db=applied.rx_gain_db,
                      tx_power_dbm=applied.tx_power_dbm)
            ref[str(source.node_id)] = {"source": "file", "path": str(Path(path).resolve()),
                                        "sha256": _sha256(path), "calibration": cal.to_dict()}
        elif simulated or config.calibration_run:
            cal = measure_node_calibration(source, spec)
            ref[str(source.node_id)] = {"source": "measured at session start",
                                        "calibration": cal.to_dict()}
        else:
            cal = None
            ref[str(source.node_id)] = None
            log.warning("node %d runs uncalibrated (no calibration file): leakage and "
                        "system delay stay in its CIRs", source.node_id)
        cals[source.node_id] = cal
    return cals, ref
