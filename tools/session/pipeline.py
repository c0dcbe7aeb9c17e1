"""The measurement session's one code path: source → processor → estimator, live and replay.

* :class:`SweepProcessor`: the DSP stage of a session, captures → (CIR, echoes) with the
  session's sounding sequence and each node's calibration;
* :class:`SessionPipeline`: processor then estimator for one :class:`~.sources.Sweep` at a
  time; the estimator is clocked by the sweep's capture time, so a replay sees the same
  node ages (staleness) as the live run did;
* :func:`run_session`: sweeps every source in turn (recording each sweep before it is
  processed), counts and survives faults, and publishes each step;
* :func:`replay_pipeline`: the pipeline a recording was made with, rebuilt from its
  metadata, so that a replay reproduces the live CIRs, echoes and maps bit for bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import logging
import math
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sectormap.dsp.calibration import Calibration
from sectormap.dsp.errors import CalibrationError, CaptureFormatError
from sectormap.dsp.pipeline import process_sweep
from sectormap.dsp.sequences import SequenceSpec
from sectormap.dsp.types import CIR, SectorEchoes
from sectormap.estimator.errors import EstimatorError
from sectormap.estimator.types import WALL_NAMES, NodePose, PoseGuess, RoomMap
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError, RadioConfig, SectormapError
from sectormap.firmware_iface.errors import DeviceError, ProtocolError
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.format import recorded_pose
from sectormap.tools.record.reader import RecordingReader
from sectormap.tools.record.writer import SessionRecorder
from sectormap.tools.session import config as sc
from sectormap.tools.session.estimators import (
    LIVE_ESTIMATOR_OF_METHOD,
    Estimator,
    make_estimator,
)
from sectormap.tools.session.sources import Sweep, SweepSource

log = logging.getLogger(__name__)

STATUS_INTERVAL_S = 0.5  # refresh of the live status line
MAX_CONSECUTIVE_SWEEP_ERRORS = 3  # a node failing this many sweeps in a row is dropped
PROCESSING_ERRORS = (CaptureFormatError, CalibrationError, EstimatorError)


# --------------------------------------------------------------------------------------
# processing and estimation
# --------------------------------------------------------------------------------------
def sequence_spec(sequence: Mapping, radio: RadioConfig) -> SequenceSpec:
    """The DSP ``SequenceSpec`` of a session's ``[sequence]`` table (length = N by default)."""
    d = dict(sequence)
    d.setdefault("length", radio.sequence_length)
    if d["length"] != radio.sequence_length:
        raise ConfigError(f"sequence.length {d['length']} differs from radio.sequence_length "
                          f"{radio.sequence_length}", key="sequence.length", value=d["length"])
    d.setdefault("kind", "zc")
    if d["kind"] == "zc":
        d.setdefault("root", k.DEFAULT_ZC_ROOT)
    return SequenceSpec.from_dict(d)


class SweepProcessor:
    """The DSP stage of a session: a sweep's captures → (CIR ``[8, N]``, one SectorEchoes
    per sector), with the sounding sequence ``spec`` and each node's calibration
    (``calibrations[node_id]``; ``None`` runs that node uncalibrated). A sweep that carries
    its echoes already (a synthetic source) passes through unchanged; ``spec`` may be
    ``None`` for a session of such sources only."""

    def __init__(self, spec: SequenceSpec | None,
                 calibrations: Mapping[int, Calibration | None]) -> None:
        self.spec = spec
        self.calibrations = dict(calibrations)

    def __call__(self, sweep: Sweep) -> tuple[CIR | None, tuple[SectorEchoes, ...]]:
        if sweep.sectors is not None:
            return sweep.cir, tuple(sweep.sectors)
        if self.spec is None:
            raise CaptureFormatError(f"node {sweep.node_id} sweep {sweep.sweep_id}: captures "
                                     f"but no sounding sequence to correlate them with")
        cir, echoes = process_sweep(list(sweep.captures), self.spec,
                                    self.calibrations.get(sweep.node_id))
        return cir, tuple(echoes)


@dataclass(frozen=True)
class StepResult:
    """What one sweep of one node produced. ``sweep_end_s``: capture clock (s since epoch)
    of its last sample; ``room_map``: the map after it (``None`` without an estimator or
    before the first map)."""

    node_id: int
    sweep_id: int
    sweep_end_s: float
    cir: CIR | None
    sector_echoes: tuple[SectorEchoes, ...]
    room_map: RoomMap | None
    pose: NodePose | None = None


class SessionPipeline:
    """processor → estimator for one sweep at a time; the one code path of live and replay.

    ``estimator`` may be ``None`` (a node agent processes without estimating). ``poses``:
    the nodes' known poses, given to the estimator with their sweeps.
    """

    def __init__(self, process: Callable[[Sweep], tuple[CIR | None, tuple[SectorEchoes, ...]]],
                 estimator: Estimator | None, poses: Mapping[int, NodePose]) -> None:
        self.process = process
        self.estimator = estimator
        self.poses = dict(poses)

    def step(self, sweep: Sweep) -> StepResult:
        """Process one sweep and update the estimate; raises the processing stage's errors
        (:data:`PROCESSING_ERRORS`)."""
        cir, echoes = self.process(sweep)
        pose = self.poses.get(sweep.node_id)
        room_map = None
        if self.estimator is not None:
            room_map = self.estimator.update(sweep.node_id, echoes, pose, sweep.end_s)
        return StepResult(node_id=sweep.node_id, sweep_id=sweep.sweep_id,
                          sweep_end_s=sweep.end_s, cir=cir, sector_echoes=echoes,
                          room_map=room_map, pose=pose)


def session_estimator(method: str, radio: RadioConfig, poses: Mapping[int, NodePose], *,
                      pose_guess: PoseGuess | None = None) -> Estimator:
    """The live estimator of a session's ``method`` ("robust" or "paper");
    ``pose_guess``: a coarse guess of node 2's pose when it is unknown."""
    if method not in LIVE_ESTIMATOR_OF_METHOD:
        raise ConfigError(f"estimator method must be one of {sc.ESTIMATOR_METHODS}, got "
                          f"{method!r}", key="method", value=method)
    return make_estimator(LIVE_ESTIMATOR_OF_METHOD[method], poses=list(poses.values()),
                          radio=radio, pose_guess=pose_guess)


POSE_GUESS_GLOBAL_KEY = "sectormap:pose_guess"  # a recording's guess of node 2's pose


def pose_guess_global(guess: PoseGuess | None) -> dict:
    """The recording's global metadata of the estimator's ``pose_guess`` (``{}``: none),
    read back by :func:`replay_pipeline`."""
    return {} if guess is None else {POSE_GUESS_GLOBAL_KEY: dataclasses.asdict(guess)}


def safe_step(pipeline: SessionPipeline, sweep: Sweep,
              errors: dict[str, int]) -> StepResult | None:
    """``pipeline.step`` with processing failures counted (the raw sweep stays recorded)."""
    try:
        return pipeline.step(sweep)
    except PROCESSING_ERRORS as exc:
        errors["processing_errors"] = errors.get("processing_errors", 0) + 1
        log.warning("node %d sweep %d not processed: %s", sweep.node_id, sweep.sweep_id, exc)
        return None


def processing_code_sha256() -> str:
    """SHA-256 over the source of the code that turns captures into maps (the DSP and
    estimator packages and this session package): replay reproduces a recording bit for
    bit only when this matches the digest recorded with it."""
    h = hashlib.sha256()
    for name in ("sectormap.dsp", "sectormap.estimator", "sectormap.tools.session"):
        for root in importlib.import_module(name).__path__:
            for f in sorted(Path(root).rglob("*.py")):
                h.update(f"{name}/{f.relative_to(root).as_posix()}\0".encode())
                h.update(f.read_bytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------
# the live session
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


def format_walls(room_map: RoomMap | None) -> str:
    """One line: room size with σ and every wall with its σ (m)."""
    if room_map is None:
        return "no map yet"
    parts = []
    for name, w, s in zip(WALL_NAMES, room_map.walls_m, room_map.sigma_m, strict=True):
        parts.append(f"{name} {w:+.2f}±{s:.2f}" if math.isfinite(w) else f"{name} ?")
    sl, sr, sb, st = room_map.sigma_m
    size = (f"{room_map.width_m:.2f}±{math.hypot(sl, sr):.2f} × "
            f"{room_map.length_m:.2f}±{math.hypot(sb, st):.2f} m"
            if math.isfinite(room_map.width_m) and math.isfinite(room_map.length_m) else "? m")
    return f"{size}  " + "  ".join(parts)


def _fault_count(source: SweepSource) -> int:
    counters = source.counters
    return int(sum(counters.get(key, 0) for key in (
        "retries", "bad_captures", "timeouts", "device_errors", "disconnects",
        "sector_mismatches")))


def run_session(sources: Sequence[SweepSource], pipeline: SessionPipeline, *,
                recorder: SessionRecorder | None = None, max_sweeps: int = 0,
                duration_s: float = 0.0, status: Callable[[dict], None] | None = None,
                stop: StopFlag | None = None,
                publish: Callable[[StepResult], None] | None = None) -> dict:
    """Sweep every source in turn until a limit or a stop request; returns the summary.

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
    counts = {s.node_id: 0 for s in sources}
    sweep_errors = dict.fromkeys(counts, 0)
    consecutive = dict.fromkeys(counts, 0)
    errors: dict[str, int] = {"processing_errors": 0}
    dropped: list[int] = []
    active = list(sources)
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
        if max_sweeps and min(counts[s.node_id] for s in active) >= max_sweeps:
            break
        if duration_s and time.monotonic() - t0 >= duration_s:
            stopped_by = "duration"
            break
        for source in list(active):
            if stop is not None and stop.stop:
                break
            nid = source.node_id
            try:
                sweep = source.sweep()
            except (DeviceError, ProtocolError) as exc:
                sweep_errors[nid] += 1
                consecutive[nid] += 1
                log.warning("node %d sweep failed (%d in a row): %s", nid, consecutive[nid],
                            exc)
                if consecutive[nid] >= MAX_CONSECUTIVE_SWEEP_ERRORS:
                    log.error("node %d dropped from the session after %d failed sweeps",
                              nid, consecutive[nid])
                    active.remove(source)
                    dropped.append(nid)
                continue
            consecutive[nid] = 0
            seq = steps
            if recorder is not None and sweep.captures:
                seq = recorder.write_sweep(sweep.captures)
            result = safe_step(pipeline, sweep, errors)
            counts[nid] += 1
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
                    "faults": {s.node_id: _fault_count(s) + sweep_errors[s.node_id]
                               for s in sources},
                    "rate": steps / max(now - t0, 1e-9), "map": room_map,
                    "recorded_bytes": recorder.bytes_written if recorder is not None
                    else None})
    elapsed = time.monotonic() - t0
    return {"elapsed_s": elapsed, "sweeps": counts, "sweep_errors": sweep_errors,
            "dropped_nodes": dropped, "processing_errors": errors["processing_errors"],
            "node_counters": {str(s.node_id): s.counters for s in sources},
            "sweep_rate_per_s": steps / elapsed if elapsed > 0 else 0.0,
            "stopped_by": stopped_by, "map": room_map}


# --------------------------------------------------------------------------------------
# replay
# --------------------------------------------------------------------------------------
def replay_pipeline(reader: RecordingReader) -> SessionPipeline:
    """The pipeline a recording was processed with, rebuilt from its metadata: the same
    sequence, the embedded calibrations, the same estimator method and poses."""
    g = reader.global_info
    radio = reader.radio()
    where = reader.segments[0].meta_path
    cfg_dict = g.get("sectormap:session_config") or {}
    seq_dict = g.get("sectormap:sequence") or {}
    for key, value in (("sectormap:session_config", cfg_dict), ("sectormap:sequence", seq_dict)):
        if not isinstance(value, dict):
            raise RecordingError(f"{where}: {key} must be an object, got {value!r}"[:300])
    try:
        cfg = sc.from_dict({key: v for key, v in cfg_dict.items() if key in sc.TOP_KEYS})
        spec = sequence_spec(seq_dict, radio)
    except ConfigError as exc:
        raise RecordingError(f"{where}: session config or sequence invalid: {exc}") from exc
    cals: dict[int, Calibration | None] = {}
    for node_id, ref in (g.get("sectormap:calibration") or {}).items():
        if ref is None:
            continue
        try:
            cals[int(node_id)] = Calibration.from_dict(ref["calibration"])
        except (CalibrationError, KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: sectormap:calibration of node {node_id} "
                                 f"invalid: {exc}") from exc
    try:
        poses = {int(q["node_id"]): recorded_pose(q) for q in g.get("sectormap:poses", [])}
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: sectormap:poses invalid: {exc!r}") from exc
    guess = None
    if g.get(POSE_GUESS_GLOBAL_KEY) is not None:
        try:
            guess = PoseGuess(**g[POSE_GUESS_GLOBAL_KEY])
        except TypeError as exc:
            raise RecordingError(f"{where}: {POSE_GUESS_GLOBAL_KEY} invalid: {exc}") from exc
    return SessionPipeline(SweepProcessor(spec, cals),
                           session_estimator(cfg.method, radio, poses, pose_guess=guess),
                           poses)
