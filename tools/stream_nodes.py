"""Node agents and the fusion process of the live map stream.

A **node agent** owns one node: it calls a *sweep source* (``source(want_cir) ->
SweepResult``) in a loop, publishes every sweep's echoes on its stream (topic ``echoes``,
key ``node<N>``) and, when a client asked with a ``CIRS?`` request, the next sweeps' CIRs
(topic ``cirs``).

The **fusion** process subscribes to every agent, feeds each echo frame to a live estimator
(any object with ``update(node_id, sector_echoes, pose) -> RoomMap | None``) and publishes
the map (topic ``map``), the node poses (``poses``) and the echoes it used (``echoes``) on
its own stream, which is what ``sectormap listen`` and ``sectormap view`` read.

Both run in their own processes (``sectormap agent``, ``sectormap fusion``); ``sectormap
survey`` publishes the same stream from one process. Sources (:func:`make_sweep_source`):
:class:`SyntheticSweepSource` (geometric echoes of a known room, ground truth attached)
and :class:`SimNodeSweepSource` (the simulated node through driver layer and DSP).
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sectormap.dsp.types import CIR, SectorEchoes
from sectormap.estimator.types import NodePose, RoomMap
from sectormap.firmware_iface import constants as k
from sectormap.firmware_iface.capture import Capture
from sectormap.firmware_iface.errors import ConfigError, SectormapError, StreamError
from sectormap.firmware_iface.radio import RadioConfig

from . import stream as s
from .stream_net import CurveClientKeys, StreamClient, StreamEvent, StreamServer

log = logging.getLogger(__name__)

# Synthetic scenario: a 7 m x 5.5 m room, node 1 at the origin, node 2 2.2 m / 1.1 m away.
SYNTHETIC_WALLS_M = (-2.0, 5.0, -1.5, 4.0)
SYNTHETIC_POSES = (NodePose(1, 0.0, 0.0, 0.0), NodePose(2, 2.2, 1.1, 0.0))
SYNTHETIC_RANGE_SIGMA_M = 0.05  # per-echo range error of the synthetic detector
SYNTHETIC_CEILING_M = 3.0
DEFAULT_SWEEP_RATE_HZ = 20.0  # agent pacing; one sweep's air time is ~5.3 ms at defaults
MAX_CIR_REQUEST_SWEEPS = 1000
FAULT_BACKOFF_S = 0.1  # an agent whose sweep failed waits this long before the next
SIM_CALIBRATION_SWEEPS = 4  # sweeps averaged into the calibration a simulated agent measures
# Niceness added to the thread that runs a simulated node's sweeps. A real radio synthesises
# nothing on the host: its captures arrive while the host computes. The simulator's sample
# synthesis is CPU work on the host, so it yields to the host's DSP and fusion.
SIM_RADIO_THREAD_NICE = 10
REQ_CIRS = "CIRS?"
SWEEP_SLOTS = 2  # nodes taking turns on the sounding channel (a pair)


@dataclass(frozen=True)
class SweepResult:
    """What a sweep source returns for one sweep of one node.

    ``sweep_end_wall_s``: wall-clock time (s since epoch) of the sweep's last sample.
    ``sectors``: one SectorEchoes per sector. ``cir``: the sweep's CIRs when asked for.
    ``pose``: the node's pose in node 1's frame. ``truth``: ground truth when simulated.
    """

    node_id: int
    sweep_id: int
    sweep_end_wall_s: float
    sectors: tuple[SectorEchoes, ...]
    cir: CIR | None = None
    pose: NodePose | None = None
    truth: dict | None = None


SweepSource = Callable[[bool], SweepResult]


class MapEstimator(Protocol):
    """What the fusion needs of an estimator: one sweep of one node in, the map out (or
    ``None`` while it cannot estimate yet)."""

    def update(self, node_id: int, sector_echoes: list[SectorEchoes],
               pose: NodePose | None) -> RoomMap | None: ...


class SweepClock:
    """When a node's next sweep starts: every ``period_s`` on a wall-clock grid, node ``n``
    offset by ``(n - 1) / slots`` of a period.

    The nodes of a pair sound the same channel, so they take turns: node 1 sweeps at the
    start of each period and node 2 half a period later (``slots`` = 2), also when their
    agents run as separate processes (the grid is the shared wall clock). A node that
    falls behind by less than a period sweeps at once; by more, it skips to its next slot
    instead of sweeping in a burst.
    """

    def __init__(self, period_s: float, node_id: int, slots: int = SWEEP_SLOTS) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigError(f"sweep period must be > 0 s, got {period_s!r}",
                              key="period_s", value=period_s)
        self.period_s = float(period_s)
        self.offset_s = ((node_id - 1) % slots) / slots * self.period_s
        self._slot: int | None = None

    def _slot_time(self, slot: int) -> float:
        return slot * self.period_s + self.offset_s

    def wait(self) -> float:
        """Sleep until this node's next slot; return its wall-clock time (s since epoch)."""
        now = time.time()
        first = math.ceil((now - self.offset_s) / self.period_s)
        if self._slot is None or self._slot_time(self._slot + 1) < now - self.period_s:
            self._slot = first
        else:
            self._slot += 1
        left = self._slot_time(self._slot) - now
        if left > 0:
            time.sleep(min(left, self.period_s))  # bounded: a wall-clock step never stalls
        return self._slot_time(self._slot)


# --- sweep sources -------------------------------------------------------------------------
class SyntheticSweepSource:
    """Geometric echoes of a known room for one node, paced at ``sweep_rate_hz``.

    Uses :func:`sectormap.estimator.synthetic.synthetic_sweep` (walls, corners, floor and
    ceiling, ``range_sigma_m`` Gaussian range error). CIRs, when asked for, are
    band-limited pulses at the echo delays on the radio's delay grid, shape
    ``[8, sequence_length]``.
    """

    def __init__(self, node_id: int, *, walls_m: tuple[float, float, float, float] =
                 SYNTHETIC_WALLS_M, poses: tuple[NodePose, ...] = SYNTHETIC_POSES,
                 sweep_rate_hz: float = DEFAULT_SWEEP_RATE_HZ,
                 range_sigma_m: float = SYNTHETIC_RANGE_SIGMA_M, seed: int = 0,
                 radio: RadioConfig | None = None) -> None:
        from sectormap.estimator.synthetic import synthetic_sweep
        by_id = {p.node_id: p for p in poses}
        if node_id not in by_id:
            raise ConfigError(f"no pose for node {node_id} (poses for {sorted(by_id)})",
                              key="node_id", value=node_id)
        if not (sweep_rate_hz > 0 and math.isfinite(sweep_rate_hz)):
            raise ConfigError(f"sweep_rate_hz must be > 0, got {sweep_rate_hz!r}",
                              key="sweep_rate_hz", value=sweep_rate_hz)
        self._synth = synthetic_sweep
        self.node_id = node_id
        self.walls_m = walls_m
        self.pose = by_id[node_id]
        self.poses = poses
        self.period_s = 1.0 / sweep_rate_hz
        self.clock = SweepClock(self.period_s, node_id)
        self.range_sigma_m = range_sigma_m
        self.radio = radio or RadioConfig()
        self.rng = np.random.default_rng(seed + 1000 * node_id)
        self.sweep_id = 0
        self.truth = s.truth_body(walls_m, list(poses))

    def __call__(self, want_cir: bool = False) -> SweepResult:
        self.clock.wait()
        end_wall_s = time.time()
        sectors = self._synth(self.walls_m, self.pose, sweep_id=self.sweep_id,
                              range_sigma_m=self.range_sigma_m, rng=self.rng,
                              node_height_m=k.DEFAULT_NODE_HEIGHT_M,
                              ceiling_height_m=SYNTHETIC_CEILING_M)
        result = SweepResult(node_id=self.node_id, sweep_id=self.sweep_id,
                             sweep_end_wall_s=end_wall_s, sectors=tuple(sectors),
                             cir=self._cir(sectors) if want_cir else None, pose=self.pose,
                             truth=self.truth)
        self.sweep_id += 1
        return result

    def _cir(self, sectors: list[SectorEchoes]) -> CIR:
        n = self.radio.sequence_length
        rate = self.radio.sample_rate_hz
        delay_s = np.arange(n) / rate
        taps = np.zeros((len(sectors), n), dtype=np.complex64)
        noise = np.empty(len(sectors))
        for i, se in enumerate(sectors):
            p_noise = 10.0 ** (se.noise_floor_db / 10.0)
            noise[i] = p_noise
            row = (self.rng.standard_normal(n) + 1j * self.rng.standard_normal(n)) \
                * math.sqrt(p_noise / 2.0)
            for e in se.echoes:
                row += e.amplitude * np.sinc((delay_s - e.rtt_s) * self.radio.bandwidth_hz)
            taps[i] = row
        return CIR(node_id=self.node_id, sweep_id=self.sweep_id,
                   sectors=tuple(se.sector for se in sectors), sample_rate_hz=rate,
                   taps=taps, delay_s=delay_s, noise_power=noise,
                   flags=tuple(0 for _ in sectors))


class SimNodeSweepSource:
    """One simulated node through the whole stack: the driver layer's ``Node.sweep()`` on
    the simulated transceiver (pyusb) and switch (pyserial), then the DSP's
    ``process_sweep`` with a calibration measured at start, as ``sectormap survey --sim``
    does. ``scenario``/``pair``/``seed`` choose the simulated room and placement; the true
    walls and poses travel as ``truth``. Sweeps run back to back, or with ``sweep_rate_hz``
    in this node's slots of a :class:`SweepClock`; ``sweep_end_wall_s`` is the last
    capture's timestamp. The sweeps run on a radio thread of lower priority
    (:data:`SIM_RADIO_THREAD_NICE`) that, when paced, captures the next sweep in its slot
    while the host processes the last one; :meth:`close` ends it.
    """

    def __init__(self, node_id: int, *, scenario: str = "paper-room", pair: int = 0,
                 seed: int = 0, sweep_rate_hz: float | None = None,
                 radio: RadioConfig | None = None, accumulate: bool = False) -> None:
        from sectormap.dsp.calibration import measure_calibration
        from sectormap.dsp.pipeline import process_sweep
        from sectormap.dsp.sequences import SequenceSpec
        from sectormap.firmware_iface.node import Node
        from sectormap.firmware_iface.sim.channel import pair_simulators
        from sectormap.firmware_iface.sim.scene import load_scene

        if node_id not in (1, 2):
            raise ConfigError(f"a simulated pair has nodes 1 and 2, got {node_id}",
                              key="node_id", value=node_id)
        radio = radio or RadioConfig()
        spec = SequenceSpec.from_dict({"kind": "zc", "length": radio.sequence_length,
                                       "root": k.DEFAULT_ZC_ROOT})
        sim = pair_simulators(load_scene(scenario), radio, pair=pair, seed=seed)[node_id - 1]
        truth = sim.truth
        self.poses = tuple(NodePose(int(p[0]), float(p[1]), float(p[2]), float(p[3]))
                           for p in truth.poses)
        self.pose = next(p for p in self.poses if p.node_id == node_id)
        self.truth = s.truth_body(tuple(float(w) for w in truth.walls_node1_m),
                                  list(self.poses))
        from .survey_session import sim_radio_args, sim_serial
        serial = sim_serial(scenario, pair, node_id, seed)
        self.node = Node.open(node_id, sim_radio_args(scenario, pair, node_id, seed),
                              f"sp8tsim://{serial}", fmt="ci32" if accumulate else "ci16")
        try:
            self.node.configure(radio, spec.generate())
            calibration = measure_calibration(
                [list(self.node.sweep()) for _ in range(SIM_CALIBRATION_SWEEPS)], spec,
                device=serial, system_gain=complex(sim.adc_scale) / k.ADC_FULL_SCALE_CODE)
        except BaseException:
            self.node.close()
            raise
        self._process = lambda captures: process_sweep(captures, spec, calibration)
        self.node_id = node_id
        self.period_s = 1.0 / sweep_rate_hz if sweep_rate_hz else 0.0
        self.clock = SweepClock(self.period_s, node_id) if self.period_s else None
        # the radio: sweeps run on their own (lower-priority) thread; when paced, the next
        # one is under way as soon as the previous one's captures are handed over, as a
        # radio captures while the host processes
        self._radio = ThreadPoolExecutor(max_workers=1,
                                         thread_name_prefix=f"sim-radio-node{node_id}",
                                         initializer=_lower_thread_priority,
                                         initargs=(SIM_RADIO_THREAD_NICE,))
        self._pending: Future[tuple[Capture, ...]] | None = None

    def _paced_sweep(self) -> tuple[Capture, ...]:
        if self.clock is not None:
            self.clock.wait()
        return self.node.sweep()

    def __call__(self, want_cir: bool = False) -> SweepResult:
        pending, self._pending = self._pending, None
        if pending is None:
            pending = self._radio.submit(self._paced_sweep)
        captures = list(pending.result())  # a failed sweep raises here, nothing is queued
        if self.clock is not None:
            # paced: the radio keeps to its slots while the host computes, so a DSP that
            # runs into the next slot does not push the node out of its turn. Back to back,
            # a sweep captured ahead would only wait for the DSP (and slow it down): the
            # next sweep starts when the host asks for it.
            self._pending = self._radio.submit(self._paced_sweep)
        cir, echoes = self._process(captures)
        # pre-cursor echoes (negative RTT) are detector artefacts, not paths in the room
        kept = tuple(dataclasses.replace(se, echoes=tuple(e for e in se.echoes
                                                           if e.rtt_s >= 0.0))
                     for se in echoes)
        return SweepResult(node_id=self.node_id, sweep_id=captures[0].sweep_id,
                           sweep_end_wall_s=float(captures[-1].timestamp_s), sectors=kept,
                           cir=cir if want_cir else None, pose=self.pose, truth=self.truth)

    def close(self) -> None:
        """Let a sweep in flight finish, then close the node."""
        self._radio.shutdown(wait=True, cancel_futures=True)
        self._pending = None
        self.node.close()


def _lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's niceness by ``increment`` (Linux: niceness is per thread;
    threads it starts inherit it). Where that is not possible the thread runs as it is."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
    except (AttributeError, OSError) as exc:
        log.debug("could not lower the simulated radio's priority: %s", exc)


SOURCES = ("synthetic", "sim")


def make_sweep_source(kind: str, node_id: int, *, sweep_rate_hz: float | None = None,
                      seed: int = 0, scenario: str = "paper-room",
                      pair: int = 0) -> SweepSource:
    """A sweep source by name: ``"synthetic"`` (geometric echoes of the built-in room, paced
    at ``sweep_rate_hz``, default 20) or ``"sim"`` (the simulated node through driver layer
    and DSP, :class:`SimNodeSweepSource`). Raises :class:`ConfigError` for other kinds."""
    if kind == "synthetic":
        return SyntheticSweepSource(node_id, sweep_rate_hz=sweep_rate_hz or
                                    DEFAULT_SWEEP_RATE_HZ, seed=seed)
    if kind == "sim":
        return SimNodeSweepSource(node_id, scenario=scenario, pair=pair, seed=seed,
                                  sweep_rate_hz=sweep_rate_hz)
    raise ConfigError(f"unknown sweep source {kind!r} (available: {', '.join(SOURCES)})",
                      key="source", value=kind)


# --- estimators ------------------------------------------------------------------------------
class LatestSweepEstimator:
    """Live estimator over the latest sweep of every node.

    Keeps each node's newest SectorEchoes and pose; once ``min_nodes`` nodes have reported,
    every update re-estimates the room with ``method`` (``"paper"``: the paper's method,
    ~1.5 ms; ``"robust"``: the joint robust estimator, ~15 ms).
    """

    def __init__(self, method: str = "paper", min_nodes: int = 2) -> None:
        if method == "paper":
            from sectormap.estimator.paper import estimate_paper as fn
        elif method == "robust":
            from sectormap.estimator.robust import estimate_robust as fn
        else:
            raise ConfigError(f"unknown estimator method {method!r} (paper, robust)",
                              key="method", value=method)
        self._fn = fn
        self.method = method
        self.min_nodes = min_nodes
        self._echoes: dict[int, list[SectorEchoes]] = {}
        self._poses: dict[int, NodePose] = {}

    def update(self, node_id: int, sector_echoes: list[SectorEchoes],
               pose: NodePose | None) -> RoomMap | None:
        self._echoes[node_id] = list(sector_echoes)
        if pose is not None:
            self._poses[node_id] = pose
        ready = [n for n in self._echoes if n in self._poses]
        if len(ready) < self.min_nodes:
            return None
        echoes = [se for n in sorted(ready) for se in self._echoes[n]]
        return self._fn(echoes, [self._poses[n] for n in sorted(ready)])


class LiveEstimatorAdapter:
    """:class:`sectormap.estimator.live.LiveEstimator` (sweep history per node, merged echoes)
    behind the fusion's ``update(node_id, sector_echoes, pose)``. It is built once every
    one of ``n_nodes`` nodes has reported a pose, and rebuilt if a pose changes."""

    def __init__(self, method: str = "paper", n_nodes: int = 2) -> None:
        from sectormap.estimator.live import LiveEstimator
        self._cls = LiveEstimator
        self.method = method
        self.n_nodes = n_nodes
        self._poses: dict[int, NodePose] = {}
        self.inner = None

    @property
    def counters(self) -> dict:
        """The live estimator's counters (sweeps, rejected sweeps, estimates, failures)."""
        return dict(self.inner.counters) if self.inner is not None else {}

    def update(self, node_id: int, sector_echoes: list[SectorEchoes],
               pose: NodePose | None) -> RoomMap | None:
        if pose is not None and self._poses.get(node_id) != pose:
            self._poses[node_id] = pose
            self.inner = None
        if self.inner is None:
            if len(self._poses) < self.n_nodes:
                return None
            self.inner = self._cls(list(self._poses.values()), self.method)
        return self.inner.update(sector_echoes, now_s=time.monotonic())


ESTIMATORS = ("auto", "live", "live-robust", "paper", "robust")


def make_estimator(name: str = "auto") -> MapEstimator:
    """The fusion's estimator by name.

    ``"live"``: :mod:`sectormap.estimator.live` with the paper method over a few sweeps of
    history (~3 ms an update); ``"live-robust"``: the same with the robust joint estimator
    (~17 ms an update, ~25-30 ms in the fusion of a busy 2-core host); ``"paper"`` /
    ``"robust"``: that method on the latest sweep of each node; ``"auto"``: ``"live"`` when
    installed, else ``"paper"``.
    """
    if name in ("auto", "live", "live-robust"):
        try:
            return LiveEstimatorAdapter("robust" if name == "live-robust" else "paper")
        except ModuleNotFoundError as exc:
            if name != "auto" or exc.name != "sectormap.estimator.live":
                raise ConfigError("the live estimator (sectormap.estimator.live) is not "
                                  "installed", key="estimator", value=name) from exc
            return LatestSweepEstimator("paper")
    if name in ("paper", "robust"):
        return LatestSweepEstimator(name)
    raise ConfigError(f"unknown estimator {name!r} (one of {', '.join(ESTIMATORS)})",
                      key="estimator", value=name)


# --- agent -----------------------------------------------------------------------------------
class NodeAgent:
    """Publishes one node's sweeps: echoes every sweep, CIRs for sweeps clients asked for.

    ``server`` is the agent's :class:`StreamServer`; its ``CIRS?`` requests (payload
    ``{"sweeps": n}``) are answered here.
    """

    def __init__(self, node_id: int, source: SweepSource, server: StreamServer) -> None:
        self.node_id = node_id
        self.source = source
        self.server = server
        self.server.request_handler = self._on_request
        self.cir_sweeps_pending = 0
        self.counters: collections.Counter[str] = collections.Counter()
        server.counter_groups["agent"] = self.counters

    def _on_request(self, name: str, payload: dict) -> dict:
        if name != REQ_CIRS:
            raise StreamError(f"unknown request {name!r} (agents answer {REQ_CIRS})")
        n = payload.get("sweeps", 1)
        if not (isinstance(n, int) and not isinstance(n, bool)
                and 1 <= n <= MAX_CIR_REQUEST_SWEEPS):
            raise StreamError(f"CIRS? sweeps must be an integer in 1..{MAX_CIR_REQUEST_SWEEPS}"
                              f", got {n!r}")
        self.cir_sweeps_pending += n
        return {"node_id": self.node_id, "sweeps": n, "pending": self.cir_sweeps_pending}

    def _finite_echoes(self, se: SectorEchoes) -> SectorEchoes:
        """``se`` without echoes that have a non-finite value (not measurements), counted."""
        keep = tuple(e for e in se.echoes
                     if all(math.isfinite(v) for v in (e.rtt_s, e.sigma_s, e.snr_db,
                                                       e.amplitude.real, e.amplitude.imag)))
        if len(keep) == len(se.echoes):
            return se
        self.counters["nonfinite_echoes_dropped"] += len(se.echoes) - len(keep)
        return dataclasses.replace(se, echoes=keep)

    def step(self) -> SweepResult | None:
        """Run one sweep and publish it. Faults of the source are counted and survived."""
        want_cir = self.cir_sweeps_pending > 0
        try:
            result = self.source(want_cir)
        except SectormapError as exc:
            self.counters["sweep_errors"] += 1
            n = self.counters["sweep_errors"]
            # counted (and in every heartbeat); logged at 1, 10, 100, … not at every sweep
            level = logging.WARNING if math.log10(n).is_integer() else logging.DEBUG
            log.log(level, "node %d sweep failed (%d so far): %s", self.node_id, n, exc)
            self.server.poll(FAULT_BACKOFF_S)
            return None
        sectors = tuple(self._finite_echoes(se) for se in result.sectors)
        frame = s.EchoFrame(node_id=result.node_id, sweep_id=result.sweep_id,
                            sweep_end_wall_s=result.sweep_end_wall_s, sectors=sectors,
                            pose=result.pose, truth=result.truth)
        try:
            body, arrays = s.echoes_message_parts(frame)
            self.server.publish(s.TOPIC_ECHOES, body, arrays, key=s.node_key(self.node_id))
            self.counters["sweeps"] += 1
            if want_cir and result.cir is not None:
                cbody, carrays = s.cir_message_parts(result.cir)
                self.server.publish(s.TOPIC_CIRS, cbody, carrays, key=s.node_key(self.node_id))
                self.cir_sweeps_pending -= 1
        except StreamError as exc:
            self.counters["unpublishable_sweeps"] += 1
            log.warning("node %d sweep %d not published: %s", self.node_id, result.sweep_id,
                        exc)
        self.server.poll(0.0)
        return result

    def run(self, *, duration_s: float | None = None, max_sweeps: int | None = None,
            stop: Callable[[], bool] = lambda: False) -> None:
        """Sweep until ``stop()`` is true, ``duration_s`` passed or ``max_sweeps`` done."""
        t_end = time.monotonic() + duration_s if duration_s is not None else math.inf
        _freeze_startup_objects()
        try:
            while not stop() and time.monotonic() < t_end:
                if max_sweeps is not None and self.counters["sweeps"] >= max_sweeps:
                    break
                self.step()
        finally:
            close = getattr(self.source, "close", None)
            if close is not None:
                close()


# --- fusion ----------------------------------------------------------------------------------
class Fusion:
    """Turns the agents' echo frames into maps on ``server``.

    ``clients``: one :class:`StreamClient` per agent (topic ``echoes``). ``poses``: known
    poses used when a frame carries none. ``forward_echoes``: republish the echo frames it
    used on the map stream (for viewers), after the map they went into.
    """

    def __init__(self, clients: list[StreamClient], server: StreamServer,
                 estimator: MapEstimator, *, poses: Iterable[NodePose] = (),
                 forward_echoes: bool = True) -> None:
        self.clients = clients
        self.server = server
        self.estimator = estimator
        self.poses = {p.node_id: p for p in poses}
        self.forward_echoes = forward_echoes
        self.counters: collections.Counter[str] = collections.Counter()
        server.counter_groups["fusion"] = self.counters
        self._truth_walls: list[float] | None = None
        self._truth_poses: dict[int, dict] = {}
        self._published_poses: tuple[NodePose, ...] | None = None
        self._published_wall_s: dict[int, float] = {}

    def step(self, timeout_s: float = 0.1) -> int:
        """Wait up to ``timeout_s`` for input, process all of it; return maps published."""
        import zmq
        poller = zmq.Poller()
        for c in self.clients:
            poller.register(c.sub, zmq.POLLIN)
        for sock in self.server.sockets():
            poller.register(sock, zmq.POLLIN)
        ready = dict(poller.poll(int(timeout_s * 1000)))
        self.server.handle_ready(ready)
        latest: dict[int, tuple[s.EchoFrame, s.Message]] = {}
        for c in self.clients:
            if c.sub in ready:
                c.drain()
            # a slow estimator must not build a backlog: the newest sweep of each node wins,
            # and the older ones are not even decoded
            queued = [m for m in map(self._echo_message, c.events()) if m is not None]
            for msg in reversed(queued):
                frame = self._decode(msg)
                if frame is None:
                    continue  # malformed: an older frame of the node may still be good
                if frame.node_id in latest:
                    self.counters["input_coalesced"] += 1
                else:
                    latest[frame.node_id] = (frame, msg)
        # oldest sweep first: the last map published holds every newest sweep
        order = sorted(latest.values(), key=lambda fm: fm[0].sweep_end_wall_s)
        maps = 0
        for frame, msg in order:
            self._published_wall_s[frame.node_id] = msg.t_wall_s
            maps += self._estimate(frame)
        if self.forward_echoes:  # after the maps: viewers can wait, the map should not
            for _, msg in order:
                self.server.publish(s.TOPIC_ECHOES, msg.body, dict(msg.arrays), key=msg.key)
        self.server.poll(0.0)
        return maps

    def _echo_message(self, ev: StreamEvent) -> s.Message | None:
        """The echoes message an event carries (``None`` for other events, counted)."""
        if ev.kind in ("gap", "restart", "heartbeat_missing", "malformed"):
            self.counters[f"input_{ev.kind}"] += 1
            log.info("fusion input %s: %s", ev.kind, ev.detail)
            return None
        if ev.kind not in ("update", "snapshot") or ev.message.topic != s.TOPIC_ECHOES:
            return None
        return ev.message

    def _decode(self, msg: s.Message) -> s.EchoFrame | None:
        try:
            return s.echo_frame_from_message(msg)
        except StreamError as exc:
            self.counters["input_malformed"] += 1
            log.info("fusion dropped an echo frame: %s", exc)
            return None

    def _estimate(self, frame: s.EchoFrame) -> int:
        if frame.truth is not None:
            self._absorb_truth(frame.truth)
        pose = frame.pose or self.poses.get(frame.node_id)
        if pose is not None:
            self.poses[frame.node_id] = pose
        try:
            room = self.estimator.update(frame.node_id, list(frame.sectors), pose)
        except SectormapError as exc:
            self.counters["estimator_errors"] += 1
            log.info("estimator refused sweep %d of node %d: %s", frame.sweep_id,
                     frame.node_id, exc)
            return 0
        est_counters = getattr(self.estimator, "counters", None)
        if isinstance(est_counters, dict):
            self.server.counter_groups["estimator"] = collections.Counter(est_counters)
        if room is None:
            return 0
        truth = None
        if self._truth_walls is not None:
            truth = {"walls_m": self._truth_walls,
                     "poses": [self._truth_poses[n] for n in sorted(self._truth_poses)]}
        self.server.publish(s.TOPIC_MAP, s.room_map_body(
            room, source_wall_s=frame.sweep_end_wall_s, truth=truth,
            source_published_wall_s=self._published_wall_s.get(frame.node_id)))
        self.counters["maps"] += 1
        if room.poses != self._published_poses:
            self.server.publish(s.TOPIC_POSES, s.poses_body(room.poses))
            self._published_poses = room.poses
        return 1

    def _absorb_truth(self, truth: dict) -> None:
        try:
            parsed = s.truth_from_body({"truth": truth})
        except StreamError:
            self.counters["input_malformed"] += 1
            return
        if parsed is not None:
            self._truth_walls = list(parsed[0])
            for p in parsed[1]:
                self._truth_poses[p.node_id] = s.pose_to_json(p)

    def run(self, *, duration_s: float | None = None,
            stop: Callable[[], bool] = lambda: False) -> None:
        """Fuse until ``stop()`` is true or ``duration_s`` passed."""
        t_end = time.monotonic() + duration_s if duration_s is not None else math.inf
        _freeze_startup_objects()
        while not stop() and time.monotonic() < t_end:
            self.step(0.05)


def _freeze_startup_objects() -> None:
    """Exclude what exists now (imported modules, sources, calibration) from later garbage
    collections: a full collection then visits only what the loop allocates, instead of
    pausing a sweep or a map for 10-20 ms."""
    gc.collect()
    gc.freeze()


def connect_agents(endpoints: list[tuple[str, str | None]], *,
                   curve: CurveClientKeys | None = None,
                   sync_timeout_s: float = s.DEFAULT_SNAPSHOT_TIMEOUT_S) -> list[StreamClient]:
    """One echoes client per agent ``(pub, snapshot)`` endpoint, synchronised where the
    agent answers within ``sync_timeout_s`` (an agent that does not is used once it
    publishes)."""
    clients = []
    try:
        for pub, snap in endpoints:
            c = StreamClient(pub, snap, topics=(s.TOPIC_ECHOES,), curve=curve)
            clients.append(c)
        for c in clients:
            try:
                c.sync(sync_timeout_s)
            except StreamError as exc:
                # an agent not up yet is not fatal: its updates are used once it publishes
                log.warning("agent %s: no snapshot (%s); continuing without", c.pub_endpoint,
                            exc)
    except BaseException:
        for c in clients:
            c.close()
        raise
    return clients
