"""The measurement session: sweep sources, processing, estimation, recording, streaming.

A session is a loop over three small interfaces, the same live and in replay:

* a **sweep source** per node: an object with ``node_id`` and ``sweep() -> list[Capture]``
  (the driver layer's :class:`~sectormap.firmware_iface.node.Node`, real or on the
  simulated devices);
* a **processor**: ``process(captures) -> (CIR, list[SectorEchoes])`` (the DSP's
  ``process_sweep`` with the session's sequence and each node's calibration);
* an **estimator**: ``update(node_id, sector_echoes, pose, now_s) -> RoomMap | None`` (the
  live estimator, clocked by the capture timestamps).

:class:`SessionPipeline` chains processor and estimator; :func:`run_session` feeds it live
sweeps (recording each first); :func:`replay_pipeline` rebuilds it from a recording's
metadata, so a replay reproduces the live CIRs, echoes and maps bit for bit.
"""

from __future__ import annotations

import hashlib
import logging
import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sectormap.firmware_iface import constants as k
from sectormap.firmware_iface.capture import Capture
from sectormap.firmware_iface.errors import (
    ConfigError,
    DeviceError,
    ProtocolError,
    RecordingError,
    SectormapError,
)
from sectormap.firmware_iface.radio import RadioConfig

from . import session_config as sc

log = logging.getLogger(__name__)

STATUS_INTERVAL_S = 0.5  # refresh of the live status line

# --------------------------------------------------------------------------------------
# interfaces
# --------------------------------------------------------------------------------------
class SweepSource(Protocol):
    node_id: int

    def sweep(self) -> Sequence[Capture]: ...


Processor = Callable[[list[Capture]], tuple[Any, list[Any]]]


class Estimator(Protocol):
    def update(self, node_id: int, sector_echoes: list[Any], pose: Any,
               now_s: float) -> Any: ...


@dataclass(frozen=True)
class StepResult:
    """What one sweep of one node produced."""

    node_id: int
    sweep_id: int
    sweep_end_wall_s: float
    cir: Any
    sector_echoes: list[Any]
    room_map: Any


class SessionPipeline:
    """processor → estimator for one sweep at a time; the one code path of live and replay.

    The estimator's clock is the capture timestamp of the sweep's last dwell, not the host
    clock, so a replay sees the same node ages (staleness) as the live run did.
    """

    def __init__(self, process: Processor, estimator: Estimator, poses: dict[int, Any]) -> None:
        self.process = process
        self.estimator = estimator
        self.poses = dict(poses)

    def step(self, captures: list[Capture]) -> StepResult:
        node_id = captures[0].node_id
        cir, echoes = self.process(captures)
        now_s = float(captures[-1].timestamp_s)
        room_map = self.estimator.update(node_id, list(echoes), self.poses.get(node_id), now_s)
        return StepResult(node_id=node_id, sweep_id=captures[0].sweep_id,
                          sweep_end_wall_s=now_s, cir=cir, sector_echoes=list(echoes),
                          room_map=room_map)


# --------------------------------------------------------------------------------------
# parts: estimator, processor, nodes, calibration
# --------------------------------------------------------------------------------------
class LiveEstimatorAdapter:
    """:class:`sectormap.estimator.live.LiveEstimator` behind the :class:`Estimator` interface
    (its own rules apply: e.g. echoes before time zero are dropped and counted there)."""

    def __init__(self, method: str, radio: RadioConfig, poses: dict[int, Any]) -> None:
        from sectormap.estimator.live import LiveEstimator
        if method not in sc.ESTIMATOR_METHODS:
            raise ConfigError(f"estimator method must be one of {sc.ESTIMATOR_METHODS}, got "
                              f"{method!r}", key="method", value=method)
        self.inner = LiveEstimator(list(poses.values()), method, carrier_hz=radio.carrier_hz,
                                   bandwidth_hz=radio.bandwidth_hz)

    @property
    def counters(self) -> dict:
        return dict(self.inner.counters)

    def update(self, node_id: int, sector_echoes: list[Any], pose: Any, now_s: float) -> Any:
        return self.inner.update(sector_echoes, now_s=now_s)


def make_processor(spec: Any, calibrations: dict[int, Any]) -> Processor:
    """The DSP's ``process_sweep`` with the session's sequence and each node's calibration."""
    from sectormap.dsp.pipeline import process_sweep

    def process(captures: list[Capture]) -> tuple[Any, list[Any]]:
        cir, echoes = process_sweep(captures, spec, calibrations.get(captures[0].node_id))
        return cir, list(echoes)
    return process


def sequence_spec(sequence: dict, radio: RadioConfig) -> Any:
    """The DSP ``SequenceSpec`` of a session's ``[sequence]`` table (length = N by default)."""
    from sectormap.dsp.sequences import SequenceSpec
    d = dict(sequence)
    d.setdefault("length", radio.sequence_length)
    if d["length"] != radio.sequence_length:
        raise ConfigError(f"sequence.length {d['length']} differs from radio.sequence_length "
                          f"{radio.sequence_length}", key="sequence.length", value=d["length"])
    d.setdefault("kind", "zc")
    if d["kind"] == "zc":
        d.setdefault("root", k.DEFAULT_ZC_ROOT)
    return SequenceSpec.from_dict(d)


@dataclass
class NodeSetup:
    """The opened nodes of a session with what is known about them."""

    nodes: list[Any]
    poses: dict[int, Any]
    system_gains: dict[int, complex] = field(default_factory=dict)  # known (simulated) gains
    truth_walls_m: tuple[float, float, float, float] | None = None
    truth: dict = field(default_factory=dict)
    antenna: dict | None = None  # the sector antennas, when known (SessionRecorder(antenna=))

    def close(self) -> None:
        for n in self.nodes:
            n.close()


def sim_serial(scenario: str, pair: int, node: int, seed: int) -> str:
    """Serial of the simulated transceiver of one (scenario, pair, node, seed): distinct
    for every combination (the simulated bus reuses a device by its serial) and within the
    USB serial limit (``protocol.SERIAL_MAX_CHARS``, 16) for any values: ``SIM<node>-``
    and a hash of all four parameters."""
    from sectormap.firmware_iface import protocol as p
    prefix = f"SIM{node}-"
    digest = hashlib.sha256(f"{scenario}\0{pair}\0{node}\0{seed}".encode()).hexdigest()
    return prefix + digest[:p.SERIAL_MAX_CHARS - len(prefix)].upper()


def sim_radio_args(scenario: str, pair: int, node: int, seed: int) -> str:
    """The driver-layer args string of a simulated transceiver (docs/protocol.md §5)."""
    return (f"sim:scenario={scenario},pair={pair},node={node},seed={seed},"
            f"serial={sim_serial(scenario, pair, node, seed)}")


def open_sim_nodes(config: sc.SessionConfig, spec: Any) -> NodeSetup:
    """Both nodes of the configured scenario and pair, opened through the driver layer
    (pyusb on the simulated USB bus, pyserial on the simulated switch), with their true
    poses and the simulated boards' system gain."""
    from sectormap.estimator.types import NodePose
    from sectormap.firmware_iface.node import Node
    from sectormap.firmware_iface.sim.channel import pair_simulators
    from sectormap.firmware_iface.sim.scene import load_scene

    sims = pair_simulators(load_scene(config.sim_scenario), config.radio,
                           pair=config.sim_pair, seed=config.sim_seed)
    truth = sims[0].truth
    poses = {int(p[0]): NodePose(int(p[0]), float(p[1]), float(p[2]), float(p[3]))
             for p in truth.poses}
    nodes: list[Any] = []
    try:
        for sim in sims:
            args = sim_radio_args(config.sim_scenario, config.sim_pair, sim.node_id,
                                  config.sim_seed)
            serial = sim_serial(config.sim_scenario, config.sim_pair, sim.node_id,
                                config.sim_seed)
            node = Node.open(sim.node_id, args, f"sp8tsim://{serial}",
                             fmt="ci32" if config.accumulate else "ci16")
            nodes.append(node)
            node.configure(config.radio, spec.generate())
    except BaseException:
        for n in nodes:
            n.close()
        raise
    sectors = sims[0].sectors  # the scene's antennas (its [antenna] table, or the default)
    return NodeSetup(
        nodes=nodes, poses=poses,
        antenna={"gain_dbi": float(sectors.peak_gain_dbi),
                 "beamwidth_deg": float(sectors.beamwidth_deg),
                 "elevation_beamwidth_deg": float(sectors.elevation_beamwidth_deg)},
        system_gains={s.node_id: complex(s.adc_scale) / k.ADC_FULL_SCALE_CODE for s in sims},
        truth_walls_m=tuple(truth.walls_node1_m),
        truth={"scenario": config.sim_scenario, "pair": config.sim_pair,
               "walls_m": [float(w) for w in truth.walls_node1_m],
               "room_size_m": [float(v) for v in truth.room_size_m],
               "wall_distances_m": {str(s.node_id): [float(v) for v in s.truth.wall_distances_m]
                                    for s in sims}})


def open_real_nodes(config: sc.SessionConfig, spec: Any) -> NodeSetup:
    """Open the configured real nodes through the driver layer."""
    from sectormap.estimator.types import NodePose
    from sectormap.firmware_iface.node import Node
    nodes: list[Any] = []
    poses: dict[int, Any] = {}
    try:
        for n in config.nodes:
            if n.pose is None:
                raise ConfigError(f"node {n.id} needs a pose [x_m, y_m, heading_deg]",
                                  key=f"nodes[{n.id}].pose", value=None)
            if not n.switch:
                raise ConfigError(f"node {n.id} needs a switch URL", key=f"nodes[{n.id}].switch",
                                  value=n.switch)
            node = Node.open(n.id, n.radio, n.switch,
                             fmt="ci32" if config.accumulate else "ci16")
            nodes.append(node)
            node.configure(config.radio, spec.generate())
            poses[n.id] = NodePose(n.id, *n.pose)
    except BaseException:
        for node in nodes:
            node.close()
        raise
    return NodeSetup(nodes=nodes, poses=poses)


CALIBRATION_SWEEPS = 4  # sweeps averaged into a calibration measured at session start


def measure_node_calibration(node: Any, spec: Any, *, sweeps: int = CALIBRATION_SWEEPS,
                             system_gain: complex | None = None) -> Any:
    """Measure a node's leakage and system-delay calibration from ``sweeps`` sweeps."""
    from sectormap.dsp.calibration import measure_calibration
    data = [list(node.sweep()) for _ in range(sweeps)]
    device = _device_serial(node) or f"node{node.node_id}"
    return measure_calibration(data, spec, device=device, system_gain=system_gain)


def session_calibrations(config: sc.SessionConfig, setup: NodeSetup, spec: Any, *,
                         simulated: bool) -> tuple[dict[int, Any], dict]:
    """Each node's calibration (file, or measured now) and the reference to record.

    The reference embeds every calibration's full contents, so a replay applies exactly the
    calibration the live run used even if the file changes or was never written.
    """
    from sectormap.dsp.calibration import load_calibration
    by_id = {n.id: n for n in config.nodes}
    cals: dict[int, Any] = {}
    ref: dict[str, Any] = {}
    for node in setup.nodes:
        nc = by_id.get(node.node_id)
        path = (nc.calibration if nc is not None and nc.calibration else "") or \
            config.calibration_path
        if path and not config.calibration_run:
            cal = load_calibration(path)
            cal.check(sample_rate_hz=config.radio.sample_rate_hz, sequence=spec,
                      device=_device_serial(node))
            ref[str(node.node_id)] = {"source": "file", "path": str(Path(path).resolve()),
                                      "sha256": _sha256(path), "calibration": cal.to_dict()}
        elif simulated or config.calibration_run:
            cal = measure_node_calibration(node, spec,
                                           system_gain=setup.system_gains.get(node.node_id))
            ref[str(node.node_id)] = {"source": "measured at session start",
                                      "calibration": cal.to_dict()}
        else:
            cal = None
            ref[str(node.node_id)] = None
            log.warning("node %d runs uncalibrated (no calibration file): leakage and "
                        "system delay stay in its CIRs", node.node_id)
        cals[node.node_id] = cal
    return cals, ref


def processing_code_sha256() -> str:
    """SHA-256 over the source of the code that turns captures into maps (the DSP and
    estimator packages and this module): replay reproduces a recording bit for bit only
    when this matches the digest recorded with it."""
    import importlib
    h = hashlib.sha256()
    for name in ("sectormap.dsp", "sectormap.estimator"):
        for root in importlib.import_module(name).__path__:
            for f in sorted(Path(root).rglob("*.py")):
                h.update(f"{name}/{f.relative_to(root).as_posix()}\0".encode())
                h.update(f.read_bytes())
    h.update(b"survey_session\0" + Path(__file__).read_bytes())
    return h.hexdigest()


def _device_serial(node: Any) -> str | None:
    """The transceiver serial of a driver-layer node (None when it has none)."""
    try:
        return str(node.transceiver.serial) or None
    except AttributeError:
        return None


def _fault_count(node: Any) -> int:
    counters = getattr(node, "counters", {})
    return int(sum(counters.get(key, 0) for key in (
        "retries", "bad_captures", "timeouts", "device_errors", "disconnects",
        "sector_mismatches")))


# --------------------------------------------------------------------------------------
# survey
# --------------------------------------------------------------------------------------
class StopFlag:
    """Ctrl-C (SIGINT) and SIGTERM ask the loop to stop after the current sweep."""

    def __init__(self) -> None:
        self.stop = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass
        return self

    def _handler(self, signum: int, frame: object) -> None:
        if self.stop:  # second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.stop = True
        sys.stderr.write("\nstopping after the current sweep (Ctrl-C again to abort)\n")

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def format_walls(room_map: Any) -> str:
    if room_map is None:
        return "no map yet"
    parts = []
    from sectormap.estimator.types import WALL_NAMES
    for name, w, s in zip(WALL_NAMES, room_map.walls_m, room_map.sigma_m, strict=True):
        parts.append(f"{name} {w:+.2f}±{s:.2f}" if math.isfinite(w) else f"{name} ?")
    sl, sr, sb, st = room_map.sigma_m
    size = (f"{room_map.width_m:.2f}±{math.hypot(sl, sr):.2f} × "
            f"{room_map.length_m:.2f}±{math.hypot(sb, st):.2f} m"
            if math.isfinite(room_map.width_m) and math.isfinite(room_map.length_m) else "? m")
    return f"{size}  " + "  ".join(parts)


def map_errors(room_map: Any, truth_walls_m: Sequence[float]) -> dict:
    """Wall errors (m) and relative room-size errors against ground truth."""
    from sectormap.estimator.types import WALL_NAMES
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


MAX_CONSECUTIVE_SWEEP_ERRORS = 3  # a node failing this many sweeps in a row is dropped


def safe_step(pipeline: SessionPipeline, captures: list[Capture],
               errors: dict[str, int]) -> StepResult | None:
    """``pipeline.step`` with processing failures counted (the raw sweep stays recorded)."""
    from sectormap.firmware_iface.errors import (
        CalibrationError,
        CaptureFormatError,
        EstimatorError,
    )
    try:
        return pipeline.step(captures)
    except (CaptureFormatError, CalibrationError, EstimatorError) as exc:
        errors["processing_errors"] = errors.get("processing_errors", 0) + 1
        log.warning("node %d sweep %d not processed: %s", captures[0].node_id,
                    captures[0].sweep_id, exc)
        return None


def run_session(nodes: list[Any], pipeline: SessionPipeline, *, recorder: Any = None,
                max_sweeps: int = 0, duration_s: float = 0.0,
                status: Callable[[dict], None] | None = None,
                stop: StopFlag | None = None,
                publish: Callable[[StepResult], None] | None = None) -> dict:
    """Sweep every node in turn until a limit or a stop request; returns the summary.

    Each node's sweep is recorded (committed) before it is processed, so a crash never
    loses a sweep whose map was shown. ``max_sweeps`` counts sweeps per node (0 = none).
    Faults are counted and survived: a sweep the node cannot deliver (a device error after
    the node's own retries) is skipped, and a node that fails
    :data:`MAX_CONSECUTIVE_SWEEP_ERRORS` sweeps in a row is dropped from the session (the
    estimator then flags its maps); a sweep the DSP or estimator refuses stays recorded and
    is counted. A recording failure (disk full) stops the session with its error.
    """
    t0 = time.monotonic()
    last_status = -math.inf
    counts = {n.node_id: 0 for n in nodes}
    sweep_errors = dict.fromkeys(counts, 0)
    consecutive = dict.fromkeys(counts, 0)
    errors: dict[str, int] = {"processing_errors": 0}
    dropped: list[int] = []
    active = list(nodes)
    room_map = None
    steps = 0
    stopped_by = "limit"
    while True:
        if stop is not None and stop.stop:
            stopped_by = "interrupt"
            break
        if not active:
            raise SectormapError(f"every node failed {MAX_CONSECUTIVE_SWEEP_ERRORS} sweeps in "
                                 f"a row (nodes {dropped}); session stopped")
        if max_sweeps and min(counts[n.node_id] for n in active) >= max_sweeps:
            break
        if duration_s and time.monotonic() - t0 >= duration_s:
            stopped_by = "duration"
            break
        for node in list(active):
            if stop is not None and stop.stop:
                break
            try:
                captures = list(node.sweep())
            except (DeviceError, ProtocolError) as exc:
                sweep_errors[node.node_id] += 1
                consecutive[node.node_id] += 1
                log.warning("node %d sweep failed (%d in a row): %s", node.node_id,
                            consecutive[node.node_id], exc)
                if consecutive[node.node_id] >= MAX_CONSECUTIVE_SWEEP_ERRORS:
                    log.error("node %d dropped from the session after %d failed sweeps",
                              node.node_id, consecutive[node.node_id])
                    active.remove(node)
                    dropped.append(node.node_id)
                continue
            consecutive[node.node_id] = 0
            seq = recorder.write_sweep(captures) if recorder is not None else steps
            result = safe_step(pipeline, captures, errors)
            counts[node.node_id] += 1
            steps += 1
            if result is None:
                continue
            if recorder is not None:
                recorder.write_derived(result.node_id, result.sweep_id, seq, result.cir,
                                       result.sector_echoes, result.room_map)
            if publish is not None:
                publish(result)
            if result.room_map is not None:
                room_map = result.room_map
        now = time.monotonic()
        if status is not None and (now - last_status >= STATUS_INTERVAL_S):
            last_status = now
            status({"elapsed_s": now - t0, "sweeps": dict(counts),
                    "faults": {n.node_id: _fault_count(n) + sweep_errors[n.node_id]
                               for n in nodes},
                    "rate": steps / max(now - t0, 1e-9), "map": room_map,
                    "recorded_bytes": getattr(recorder, "bytes_written", None)})
    elapsed = time.monotonic() - t0
    return {"elapsed_s": elapsed, "sweeps": counts, "sweep_errors": sweep_errors,
            "dropped_nodes": dropped, "processing_errors": errors["processing_errors"],
            "node_counters": {str(n.node_id): dict(getattr(n, "counters", {})) for n in nodes},
            "sweep_rate_per_s": steps / elapsed if elapsed > 0 else 0.0,
            "stopped_by": stopped_by, "map": room_map}


def close_session(status: Any, recorder: Any, publisher: Any, setup: NodeSetup, *,
               failing: bool) -> None:
    """Finalise the recording and close stream and nodes. While an error is propagating,
    a second error from finalising is logged instead of hiding the first."""
    if status is not None:
        sys.stderr.write("\n")
    try:
        if recorder is not None:
            recorder.close()
    except RecordingError as exc:
        if not failing:
            raise
        log.error("finalising the recording failed as well: %s", exc)
    finally:
        if publisher is not None:
            publisher.close()
        setup.close()


class MapPublisher:
    """Publishes each step's echoes, map and poses on the map stream (``--stream``)."""

    def __init__(self, config: sc.SessionConfig, truth: dict | None, poses: dict[int, Any]
                 ) -> None:
        from . import stream as st
        from .stream_net import StreamServer
        self.st = st
        self.server = StreamServer(config.stream_map_endpoint, config.stream_snapshot_endpoint)
        self.truth = (st.truth_body(truth["walls_m"], [poses[n] for n in sorted(poses)])
                      if truth else None)
        self.poses = poses
        self._published_poses: Any = None

    def __call__(self, r: StepResult) -> None:
        st = self.st
        frame = st.EchoFrame(node_id=r.node_id, sweep_id=r.sweep_id,
                             sweep_end_wall_s=r.sweep_end_wall_s,
                             sectors=tuple(r.sector_echoes), pose=self.poses.get(r.node_id),
                             truth=self.truth)
        body, arrays = st.echoes_message_parts(frame)
        self.server.publish(st.TOPIC_ECHOES, body, arrays, key=st.node_key(r.node_id))
        if r.room_map is not None:
            self.server.publish(st.TOPIC_MAP, st.room_map_body(
                r.room_map, source_wall_s=r.sweep_end_wall_s, truth=self.truth))
            if r.room_map.poses != self._published_poses:
                self.server.publish(st.TOPIC_POSES, st.poses_body(r.room_map.poses))
                self._published_poses = r.room_map.poses
        self.server.poll(0.0)

    def close(self) -> None:
        self.server.close()


def _sha256(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as exc:
        raise ConfigError(f"cannot read calibration file {path}: {exc.strerror}",
                          key="calibration.path", value=path) from exc


# --------------------------------------------------------------------------------------
# replay
# --------------------------------------------------------------------------------------
def replay_pipeline(reader: Any) -> SessionPipeline:
    """The pipeline a recording was processed with, rebuilt from its metadata: the same
    sequence, the embedded calibrations, the same estimator method and poses."""
    from sectormap.dsp.calibration import Calibration
    from sectormap.estimator.types import NodePose
    from sectormap.firmware_iface.errors import CalibrationError
    g = reader.global_info
    radio = reader.radio()
    where = reader.segments[0].meta_path
    cfg_dict = g.get("sectormap:session_config") or {}
    seq_dict = g.get("sectormap:sequence") or {}
    for key, value in (("sectormap:session_config", cfg_dict), ("sectormap:sequence", seq_dict)):
        if not isinstance(value, dict):
            raise RecordingError(f"{where}: {key} must be an object, got {value!r}"[:300])
    try:
        cfg = sc.from_dict({key: v for key, v in cfg_dict.items() if key in sc._TOP_KEYS})
        spec = sequence_spec(seq_dict, radio)
    except ConfigError as exc:
        raise RecordingError(f"{where}: session config or sequence invalid: {exc}") from exc
    cals: dict[int, Any] = {}
    for node_id, ref in (g.get("sectormap:calibration") or {}).items():
        if ref is None:
            continue
        try:
            cals[int(node_id)] = Calibration.from_dict(ref["calibration"])
        except (CalibrationError, KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: sectormap:calibration of node {node_id} "
                                 f"invalid: {exc}") from exc
    try:
        poses = {int(p["node_id"]): NodePose(int(p["node_id"]), float(p["x_m"]),
                                             float(p["y_m"]), float(p.get("heading_deg", 0.0)))
                 for p in g.get("sectormap:poses", [])}
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: sectormap:poses invalid: {exc!r}") from exc
    return SessionPipeline(make_processor(spec, cals),
                           LiveEstimatorAdapter(cfg.method, radio, poses), poses)


