"""``sectormap survey | replay | calibrate | info``: field measurement sessions.

A session is a loop over three small interfaces, the same live and in replay:

* a **sweep source** per node: an object with ``node_id`` and ``sweep() -> list[Capture]``
  (the driver layer's ``Node``; :class:`SimNode` when the simulated radio is used
  without the driver layer);
* a **processor**: ``process(captures) -> (CIR, list[SectorEchoes])`` (the DSP's
  ``process_sweep`` with the session's sequence and calibration);
* an **estimator**: ``update(node_id, sector_echoes, pose) -> RoomMap | None``.

:class:`SessionPipeline` chains processor and estimator; ``survey`` feeds it live sweeps
(recording each first), ``replay`` feeds it the recorded sweeps in recorded order, so a
replay reproduces the live CIRs, echoes and maps bit for bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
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

SIM_DEFAULT_SWEEPS = 10  # sweeps per node of `survey --sim` when no limit is given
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
    """:class:`sectormap.estimator.live.LiveEstimator` behind the :class:`Estimator` interface.

    Echoes the detector places before time zero (negative RTT: pre-cursors of the leakage
    or of a near echo, not paths in the room) are not handed to the estimator, which
    refuses a whole sweep that holds one; they are counted in
    ``counters["precursor_echoes_dropped"]``. The derived data keeps the detector's
    complete output.
    """

    def __init__(self, method: str, radio: RadioConfig, poses: dict[int, Any]) -> None:
        from sectormap.estimator.live import LiveEstimator
        if method not in sc.ESTIMATOR_METHODS:
            raise ConfigError(f"estimator method must be one of {sc.ESTIMATOR_METHODS}, got "
                              f"{method!r}", key="method", value=method)
        self.inner = LiveEstimator(list(poses.values()), method, carrier_hz=radio.carrier_hz,
                                   bandwidth_hz=radio.bandwidth_hz)
        self.precursors_dropped = 0

    @property
    def counters(self) -> dict:
        return {**self.inner.counters, "precursor_echoes_dropped": self.precursors_dropped}

    def update(self, node_id: int, sector_echoes: list[Any], pose: Any, now_s: float) -> Any:
        import dataclasses
        kept = []
        for se in sector_echoes:
            echoes = tuple(e for e in se.echoes if e.rtt_s >= 0.0)
            if len(echoes) != len(se.echoes):
                self.precursors_dropped += len(se.echoes) - len(echoes)
                se = dataclasses.replace(se, echoes=echoes)
            kept.append(se)
        return self.inner.update(kept, now_s=now_s)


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

    def close(self) -> None:
        for n in self.nodes:
            n.close()


def sim_radio_args(scenario: str, pair: int, node: int, seed: int) -> str:
    """The driver-layer args string of a simulated transceiver (docs/protocol.md §4)."""
    return (f"sim:scenario={scenario},pair={pair},node={node},seed={seed},"
            f"serial=SIM{pair:03d}{node}")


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
            node = Node.open(sim.node_id, args, f"sp8tsim://SIM{config.sim_pair:03d}"
                             f"{sim.node_id}", fmt="ci32" if config.accumulate else "ci16")
            nodes.append(node)
            node.configure(config.radio, spec.generate())
    except BaseException:
        for n in nodes:
            n.close()
        raise
    return NodeSetup(
        nodes=nodes, poses=poses,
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
class _StopFlag:
    """Ctrl-C (SIGINT) and SIGTERM ask the loop to stop after the current sweep."""

    def __init__(self) -> None:
        self.stop = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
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


def _fmt_walls(room_map: Any) -> str:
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


def _safe_step(pipeline: SessionPipeline, captures: list[Capture],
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
                stop: _StopFlag | None = None,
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
            result = _safe_step(pipeline, captures, errors)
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


def _status_printer(stream: Any = sys.stderr) -> Callable[[dict], None]:
    tty = hasattr(stream, "isatty") and stream.isatty()

    def show(s: dict) -> None:
        rec = s["recorded_bytes"]
        line = (f"{s['elapsed_s']:6.1f} s  sweeps {sum(s['sweeps'].values()):5d} "
                f"({s['rate']:.1f}/s)  faults " +
                ",".join(f"n{n}:{v}" for n, v in s["faults"].items()) +
                f"  {_fmt_walls(s['map'])}" +
                (f"  rec {rec / 1e6:.1f} MB" if rec is not None else ""))
        if tty:
            stream.write("\r\x1b[2K" + line)
        else:
            stream.write(line + "\n")
        stream.flush()
    return show


def _config_from_args(args: argparse.Namespace) -> sc.SessionConfig:
    base = sc.load(args.config) if args.config else sc.SessionConfig()
    overrides: dict[str, Any] = dict(sc.parse_override(o) for o in args.set or [])
    overrides.update({
        "session.sweeps": args.sweeps, "session.duration_s": args.duration,
        "session.method": args.method, "recording.path": args.record,
        "sim.pair": args.pair, "sim.seed": args.seed,
    })
    if args.sim:
        overrides["sim.scenario"] = args.sim
    if args.accumulate:
        overrides["session.accumulate"] = True
    if args.no_fsync:
        overrides["recording.durable"] = False
    if args.stream is not None:
        overrides["stream.enabled"] = args.stream
    nodes = [_parse_node_arg(n) for n in args.node] if args.node else \
        [dict(d) for d in base.to_dict()["nodes"]]
    for item in args.calibration or []:
        node_id, eq, path = item.partition("=")
        if not eq:  # one file for every node without its own
            overrides["calibration.path"] = item
            continue
        try:
            nid = int(node_id)
        except ValueError as exc:
            raise ConfigError(f"--calibration must be FILE or NODE=FILE, got {item!r}",
                              key="--calibration", value=item) from exc
        entry = next((d for d in nodes if d.get("id") == nid), None)
        if entry is None:
            entry = {"id": nid}
            nodes.append(entry)
        entry["calibration"] = path
    if args.node or any("calibration" in d for d in nodes):
        overrides["nodes"] = nodes
    return sc.with_overrides(base, overrides)


def _parse_node_arg(text: str) -> dict:
    """``--node ID key=value,...`` → a ``[[nodes]]`` table (radio=, switch=, pose=x,y,h)."""
    parts = text.split(None, 1)
    try:
        node_id = int(parts[0])
    except ValueError as exc:
        raise ConfigError(f"--node must start with the node id, got {text!r}", key="--node",
                          value=text) from exc
    d: dict[str, Any] = {"id": node_id}
    if len(parts) > 1:
        rest = parts[1]
        for key in ("radio", "switch", "pose"):
            marker = f"{key}="
            if marker in rest:
                start = rest.index(marker) + len(marker)
                nxt = [rest.index(f",{o}=", start) for o in ("radio", "switch", "pose")
                       if f",{o}=" in rest[start:]]
                value = rest[start:min(nxt)] if nxt else rest[start:]
                if key == "pose":
                    try:
                        d["pose"] = [float(v) for v in value.split(",")]
                    except ValueError as exc:
                        raise ConfigError(f"--node {node_id} pose must be x,y[,heading], got "
                                          f"{value!r}", key="nodes.pose", value=value) from exc
                else:
                    d[key] = value
    return d


def _is_sim(config: sc.SessionConfig) -> bool:
    return all(n.radio.startswith("sim") or not n.radio for n in config.nodes)


def _close_all(status: Any, recorder: Any, publisher: Any, setup: NodeSetup, *,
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


def cmd_survey(args: argparse.Namespace) -> int:
    from .cli import print_json
    from .recording import SessionRecorder

    if args.write_config:
        path = sc.write_default(args.write_config)
        print(f"wrote default session file {path}")  # noqa: T201 - command output
        return 0
    config = _config_from_args(args)
    spec = sequence_spec(config.sequence, config.radio)
    simulated = bool(args.sim) or _is_sim(config)
    if simulated:
        setup = open_sim_nodes(config, spec)
        max_sweeps = config.sweeps or (0 if config.duration_s else SIM_DEFAULT_SWEEPS)
    else:
        setup = open_real_nodes(config, spec)
        max_sweeps = config.sweeps
    recorder = publisher = None
    status = None if args.json or args.quiet else _status_printer()
    try:
        calibrations, cal_ref = session_calibrations(config, setup, spec, simulated=simulated)
        pipeline = SessionPipeline(make_processor(spec, calibrations),
                                   LiveEstimatorAdapter(config.method, config.radio,
                                                        setup.poses), setup.poses)
        if config.stream_enabled:
            from sectormap.firmware_iface.errors import StreamError
            try:
                publisher = MapPublisher(config, setup.truth or None, setup.poses)
            except StreamError as exc:  # e.g. the port is taken: map still printed, recorded
                log.warning("map stream not published: %s", exc)
        if config.recording_path:
            recorder = SessionRecorder(
                config.recording_path, radio=config.radio, sequence=spec.to_dict(),
                poses=setup.poses, calibration=cal_ref,
                session_config={**config.to_dict(), "truth": setup.truth or None},
                durable=config.recording_durable,
                sweeps_per_segment=config.recording_sweeps_per_segment,
                derived_flush_entries=config.recording_derived_flush_sweeps)
        with _StopFlag() as stop:
            summary = run_session(setup.nodes, pipeline, recorder=recorder,
                                  max_sweeps=max_sweeps, duration_s=config.duration_s,
                                  status=status, stop=stop, publish=publisher)
        summary["estimator_counters"] = pipeline.estimator.counters
    except BaseException:
        _close_all(status, recorder, publisher, setup, failing=True)
        raise
    _close_all(status, recorder, publisher, setup, failing=False)
    room_map = summary.pop("map")
    out: dict[str, Any] = {"summary": summary, "map": room_map.to_dict() if room_map else None,
                           "recording": str(recorder.path) if recorder else None}
    if setup.truth_walls_m is not None and room_map is not None:
        out["truth"] = setup.truth
        out["error"] = map_errors(room_map, setup.truth_walls_m)
    if args.json:
        print_json(out)
    else:
        _print_map(out)
    return 0


def _sha256(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as exc:
        raise ConfigError(f"cannot read calibration file {path}: {exc.strerror}",
                          key="calibration.path", value=path) from exc


def _print_map(out: dict) -> None:
    s = out["summary"]
    lines = [f"session: {sum(s['sweeps'].values())} sweeps in {s['elapsed_s']:.1f} s "
             f"({s['sweep_rate_per_s']:.1f}/s), stopped by {s['stopped_by']}; node "
             f"faults " + ", ".join(
                 f"{n}: {c.get('retries', 0)} retries, {c.get('delivered_bad', 0)} bad captures"
                 for n, c in s["node_counters"].items()) +
             f"; estimator rejected {s['estimator_counters'].get('rejected_sweeps', 0)} sweeps"
             f", {s['estimator_counters'].get('precursor_echoes_dropped', 0)} echoes before "
             f"time zero not used; failed sweeps {s['sweep_errors']}, dropped nodes "
             f"{s['dropped_nodes'] or 'none'}, sweeps not processed {s['processing_errors']}"]
    m = out["map"]
    if m is None:
        lines.append("no map")
    else:
        from sectormap.estimator.types import WALL_NAMES
        lines.append(f"map ({m['method']}, node-1 frame, m): width {m['width_m']:.3f}  "
                     f"length {m['length_m']:.3f}  quality {m['quality_flags'] or ['OK']}")
        err = out.get("error")
        for i, name in enumerate(WALL_NAMES):
            row = f"  {name:9s} {m['walls_m'][i]:+8.3f} ± {m['sigma_m'][i]:.3f}"
            if err is not None:
                e = err["wall_error_m"][name]
                row += f"   truth {out['truth']['walls_m'][i]:+8.3f}   error " + \
                    (f"{e:+.3f}" if e is not None else "n/a")
            lines.append(row)
        for p in m["poses"]:
            lines.append(f"  node {p['node_id']}: x {p['x_m']:+.3f}  y {p['y_m']:+.3f}  "
                         f"heading {p['heading_deg']:.1f}°")
        if err is not None:
            rw, rl = err["rel_width_error"], err["rel_length_error"]
            lines.append("  room-size error: width " +
                         (f"{rw * 100:+.2f} %" if rw is not None else "n/a") + ", length " +
                         (f"{rl * 100:+.2f} %" if rl is not None else "n/a") +
                         f"; max wall error {err['max_abs_wall_error_m']}")
    if out.get("recording"):
        lines.append(f"recording: {out['recording']}")
    print("\n".join(lines))  # noqa: T201 - command output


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
    try:
        cfg = sc.from_dict({key: v for key, v in cfg_dict.items() if key in sc._TOP_KEYS})
        spec = sequence_spec(g.get("sectormap:sequence") or {}, radio)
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


def cmd_replay(args: argparse.Namespace) -> int:
    from .recording import RecordingReader

    reader = RecordingReader(args.recording)
    pipeline = replay_pipeline(reader)
    publisher = None
    if args.stream:
        cfg = sc.with_overrides(sc.SessionConfig(), {"stream.map_endpoint": args.endpoint,
                                                      "stream.snapshot_endpoint": args.snapshot})
        truth = (reader.global_info.get("sectormap:session_config") or {}).get("truth")
        publisher = MapPublisher(cfg, truth, pipeline.poses)
    try:
        return _replay_loop(args, reader, pipeline, publisher)
    finally:
        if publisher is not None:
            publisher.close()


def _replay_loop(args: argparse.Namespace, reader: Any, pipeline: SessionPipeline,
                 publisher: MapPublisher | None) -> int:
    from .cli import print_json, software_version
    from .recording_derived import entry_digest, load_derived
    recorded = {e.session_seq: e for e in load_derived(Path(reader.path) / "derived")}
    total = sum(s.sweeps for s in reader.segments)
    t0 = time.monotonic()
    first_ts = None
    compared = identical = 0
    mismatches: list[int] = []
    errors: dict[str, int] = {"processing_errors": 0}
    differing: dict[str, int] = {}
    room_map = None
    for i, sweep in enumerate(reader.sweeps()):
        if args.speed == "recorded":
            ts = sweep.captures[-1].timestamp_s
            first_ts = ts if first_ts is None else first_ts
            wait = (ts - first_ts) - (time.monotonic() - t0)
            if wait > 0:
                time.sleep(wait)
        result = _safe_step(pipeline, list(sweep.captures), errors)
        if result is None:
            continue
        if publisher is not None:
            publisher(result)
        room_map = result.room_map if result.room_map is not None else room_map
        live = recorded.get(sweep.session_seq)
        if live is not None:
            compared += 1
            if entry_digest(live.cir, live.sector_echoes, live.room_map) == \
                    entry_digest(result.cir, result.sector_echoes, result.room_map):
                identical += 1
            else:
                mismatches.append(sweep.session_seq)
                for part, a, b in (("cir", (live.cir, None, None), (result.cir, None, None)),
                                   ("echoes", (None, live.sector_echoes, None),
                                    (None, result.sector_echoes, None)),
                                   ("map", (None, None, live.room_map),
                                    (None, None, result.room_map))):
                    if entry_digest(*a) != entry_digest(*b):
                        differing[part] = differing.get(part, 0) + 1
        if not args.json and (i + 1) % max(1, total // 20) == 0:
            el = time.monotonic() - t0
            eta = el / (i + 1) * (total - i - 1)
            sys.stderr.write(f"\rreplay {i + 1}/{total} sweeps  {el:.1f} s  ETA {eta:.1f} s")
            sys.stderr.flush()
    if not args.json:
        sys.stderr.write("\n")
    out = {"recording": str(reader.path), "sweeps": total, "compared": compared,
           "recorded_entries": len(recorded),
           "identical": identical, "mismatched_session_seq": mismatches[:20],
           "processing_errors": errors["processing_errors"],
           "mismatched_parts": differing,
           "recorded_with": reader.global_info.get("sectormap:software_version"),
           "replayed_with": software_version(),
           "elapsed_s": time.monotonic() - t0,
           "map": room_map.to_dict() if room_map is not None else None}
    if args.json:
        print_json(out)
    else:
        print(f"replayed {total} sweeps of {reader.path} in {out['elapsed_s']:.1f} s; "  # noqa: T201
              f"{identical}/{compared} recorded entries reproduced bit for bit" +
              (f" (differing: {differing})" if differing else ""))
        if room_map is not None:
            print(f"final map: {_fmt_walls(room_map)}")  # noqa: T201
    return 0 if identical == compared == len(recorded) else 3


# --------------------------------------------------------------------------------------
# info, calibrate
# --------------------------------------------------------------------------------------
def cmd_info(args: argparse.Namespace) -> int:
    from .cli import print_json
    from .recording import RecordingReader

    reader = RecordingReader(args.recording)
    if args.verify:
        reader.verify_checksums()
    info = reader.info()
    if args.json:
        print_json(info)
        return 0
    r = info["radio"] or {}
    lines = [f"recording {info['path']}  (session {info['session_id']}, schema "
             f"{info['schema_version']}, sectormap {info['software_version']})",
             f"  {'complete' if info['complete'] else 'INTERRUPTED (not finalised)'}; "
             f"{info['sweeps']} sweeps over {info['duration_s']:.1f} s from "
             f"{info['start_utc']}; {info['data_bytes'] / 1e6:.2f} MB of samples",
             f"  radio: {r.get('carrier_hz', 0) / 1e9:.3f} GHz, "
             f"{r.get('sample_rate_hz', 0) / 1e6:.1f} Msps, "
             f"{r.get('bandwidth_hz', 0) / 1e6:.1f} MHz, N={r.get('sequence_length')} "
             f"M={r.get('periods')} (+{r.get('discard_periods')} discarded), "
             f"TX {r.get('tx_power_dbm')} dBm, RX gain {r.get('rx_gain_db')} dB",
             f"  sequence: {json.dumps(info['sequence'])}",
             f"  calibration: {json.dumps(info['calibration'])}"]
    for nid, n in info["nodes"].items():
        pose = n.get("pose") or {}
        flags = ", ".join(f"{name} {c}" for name, c in sorted(n["flag_counts"].items()))
        lines.append(f"  node {nid}: {n['sweeps']} sweeps, {n['captures']} captures "
                     f"({n['flagged_captures']} not good; flags: {flags or 'none'}), "
                     f"{n['segments']} segment(s) "
                     f"{'/'.join(n['datatypes'])}, pose x {pose.get('x_m')} y {pose.get('y_m')}"
                     f" heading {pose.get('heading_deg')}" +
                     (f", {n['uncommitted_bytes']} bytes after the last committed sweep"
                      if n["uncommitted_bytes"] else ""))
    d = info["derived"]
    lines.append(f"  derived: {d['entries']} entries in {d['chunks']} chunk(s), "
                 f"{d['bytes'] / 1e6:.2f} MB")
    print("\n".join(lines))  # noqa: T201 - command output
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Measure one node's calibration and save it (never over an existing file)."""
    from .cli import print_json
    out = Path(args.out)
    if out.exists():
        raise ConfigError(f"{out} already exists; not overwriting a calibration", key="--out",
                          value=str(out))
    base = sc.load(args.config) if args.config else sc.SessionConfig()
    config = sc.with_overrides(base, {"sim.pair": args.pair, "sim.seed": args.seed,
                                      **({"sim.scenario": args.sim} if args.sim else {})})
    spec = sequence_spec(config.sequence, config.radio)
    if args.radio:
        from sectormap.firmware_iface.node import Node
        if not args.switch:
            raise ConfigError("--radio needs --switch URL", key="--switch", value=None)
        node = Node.open(args.node, args.radio, args.switch)
        try:
            node.configure(config.radio, spec.generate())
            cal = measure_node_calibration(node, spec, sweeps=args.sweeps)
        finally:
            node.close()
    else:
        setup = open_sim_nodes(config, spec)
        try:
            node = next((n for n in setup.nodes if n.node_id == args.node), None)
            if node is None:
                raise ConfigError(f"--node must be 1 or 2, got {args.node}", key="--node",
                                  value=args.node)
            cal = measure_node_calibration(node, spec, sweeps=args.sweeps,
                                           system_gain=setup.system_gains[args.node])
        finally:
            setup.close()
    try:
        with open(out, "x", encoding="utf-8") as fp:
            fp.write(json.dumps(cal.to_dict(), indent=1) + "\n")
    except OSError as exc:
        raise ConfigError(f"cannot write calibration {out}: {exc.strerror or exc}",
                          key="--out", value=str(out)) from exc
    summary = {"path": str(out), "node": args.node, "device": cal.device,
               "system_delay_s": cal.system_delay_s,
               "system_delay_method": cal.system_delay_method,
               "leakage_sectors": [t.sector for t in cal.leakage]}
    if args.json:
        print_json(summary)
    else:
        print(f"calibration of node {args.node} ({cal.device}) saved to {out}: system delay "  # noqa: T201
              f"{cal.system_delay_s * 1e9:.3f} ns ({cal.system_delay_method}), leakage "
              f"templates for sectors {summary['leakage_sectors']}")
    return 0


# --------------------------------------------------------------------------------------
# registration
# --------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("survey", help="run a measurement session (simulated or real nodes)",
                       description="Sweep both nodes, record, estimate and show the map live. "
                       "Ctrl-C stops after the current sweep and finalises the recording.")
    p.add_argument("--config", metavar="FILE", help="TOML session file (flags override it)")
    p.add_argument("--write-config", metavar="FILE",
                   help="write a commented default session file and exit")
    p.add_argument("--sim", metavar="SCENARIO", nargs="?", const=sc.DEFAULT_SCENARIO,
                   help="use the simulated radio on SCENARIO (default paper-room)")
    p.add_argument("--pair", type=int, help="node-pair placement of the scenario")
    p.add_argument("--seed", type=int, help="simulator noise seed")
    p.add_argument("--node", action="append", metavar="'ID radio=..,switch=..,pose=x,y,h'",
                   help="a real node (repeat for node 2)")
    p.add_argument("--sweeps", type=int, help=f"sweeps per node (--sim default "
                   f"{SIM_DEFAULT_SWEEPS}; 0 = until Ctrl-C)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--method", choices=sc.ESTIMATOR_METHODS, help="estimator")
    p.add_argument("--record", metavar="DIR", help="record to DIR (must not exist)")
    p.add_argument("--no-fsync", action="store_true",
                   help="do not fsync after every sweep (still safe against a killed "
                   "process, not against power loss)")
    p.add_argument("--calibration", action="append", metavar="[NODE=]FILE",
                   help="calibration file of node NODE (repeat per node), or of every node "
                   "without its own")
    p.add_argument("--accumulate", action="store_true",
                   help="on-device accumulation (ci32 captures)")
    p.add_argument("--stream", action=argparse.BooleanOptionalAction, default=None,
                   help="publish the map stream on stream.map_endpoint (default: on; "
                   "--no-stream to disable)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override any session-file setting (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_survey)

    r = sub.add_parser("replay", help="rerun DSP and estimator on a recording",
                       description="Reprocess a recording through the live code path and "
                       "compare with the derived data recorded live.")
    r.add_argument("recording", metavar="REC")
    r.add_argument("--speed", choices=("full", "recorded"), default="full",
                   help="as fast as possible, or at the recorded pace")
    r.add_argument("--stream", action="store_true",
                   help="publish echoes and maps on the map stream while replaying")
    r.add_argument("--endpoint", metavar="ENDPOINT", default=None,
                   help=f"stream publisher endpoint (default {sc.DEFAULT_MAP_ENDPOINT})")
    r.add_argument("--snapshot", metavar="ENDPOINT", default=None,
                   help=f"stream snapshot endpoint (default {sc.DEFAULT_SNAPSHOT_ENDPOINT})")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=cmd_replay)

    i = sub.add_parser("info", help="summarise a recording",
                       description="Validate a recording and summarise it.")
    i.add_argument("recording", metavar="REC")
    i.add_argument("--verify", action="store_true", help="check the data files' SHA-512")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_info)

    c = sub.add_parser("calibrate", help="measure leakage and system-delay calibration",
                       description="Measure a node's calibration (leakage templates, system "
                       "delay by loopback) and save it as JSON for --calibration.")
    c.add_argument("--out", metavar="FILE", required=True, help="calibration file to write")
    c.add_argument("--node", type=int, default=1, help="node id (default 1)")
    c.add_argument("--radio", metavar="ARGS", help="real transceiver args (default: simulated)")
    c.add_argument("--switch", metavar="URL", help="real switch URL")
    c.add_argument("--sim", metavar="SCENARIO", help="simulated scenario (default paper-room)")
    c.add_argument("--pair", type=int, help="simulated node-pair placement")
    c.add_argument("--seed", type=int, help="simulator noise seed")
    c.add_argument("--config", metavar="FILE", help="TOML session file (radio settings)")
    c.add_argument("--sweeps", type=int, default=CALIBRATION_SWEEPS,
                   help=f"calibration sweeps averaged (default {CALIBRATION_SWEEPS})")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=cmd_calibrate)
