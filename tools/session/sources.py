"""Sweep sources: where a session's sweeps come from.

One abstract interface, :class:`SweepSource`, and a small registry of implementations
chosen by name (python-can's ``BusABC`` and interface registry are the model):

* ``"node"``: a node on real devices, opened through the driver layer by its transceiver
  args string and switch URL (:class:`NodeSweepSource`);
* ``"sim"``: a node of the built-in simulated pair, opened through the same driver layer
  (pyusb on the simulated transceiver, pyserial on the simulated switch), ground truth
  attached (also a :class:`NodeSweepSource`);
* ``"synthetic"``: geometric echoes of a known room, without samples or DSP
  (:class:`SyntheticSweepSource`), for exercising the stream and the estimators.

A source returns one :class:`Sweep` of one node at a time: the raw captures of a
driver-layer node (the session's processor turns them into CIRs and echoes), or echoes
directly (the synthetic source). Every sweep is stamped on the capture clock
(:attr:`Sweep.end_s`, the last dwell's timestamp), which clocks the estimator live and in
replay alike. :func:`open_source` opens a source by name; :func:`register_source` adds one.
"""

from __future__ import annotations

import abc
import hashlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from sectormap.dsp.sequences import SequenceSpec
from sectormap.dsp.types import CIR, SectorEchoes
from sectormap.estimator.evaluate import (
    RELATIVE_POSE_MODES,
    body_frame_poses,
    pose_guess_for,
)
from sectormap.estimator.synthetic import synthetic_sweep
from sectormap.estimator.types import NodePose, PoseGuess
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface import protocol as p
from sectormap.firmware_iface.base import Capture, ConfigError, RadioConfig
from sectormap.firmware_iface.node import Node
from sectormap.firmware_iface.sim.channel import ChannelSimulator, pair_simulators
from sectormap.firmware_iface.sim.scene import load_scene
from sectormap.firmware_iface.sim.testbed import format_headings

log = logging.getLogger(__name__)

# Synthetic scenario: a 7 m x 5.5 m room, node 1 at the origin, node 2 2.2 m / 1.1 m away.
SYNTHETIC_WALLS_M = (-2.0, 5.0, -1.5, 4.0)
SYNTHETIC_POSES = (NodePose(1, 0.0, 0.0, 0.0), NodePose(2, 2.2, 1.1, 0.0))
SYNTHETIC_RANGE_SIGMA_M = 0.05  # per-echo range error of the synthetic detector
SYNTHETIC_CEILING_M = 3.0
DEFAULT_SWEEP_RATE_HZ = 20.0  # pacing of a paced source; one sweep's air time is ~5.3 ms
# Niceness added to the thread that runs a simulated node's sweeps. A real radio synthesises
# nothing on the host: its captures arrive while the host computes. The simulator's sample
# synthesis is CPU work on the host, so it yields to the host's DSP and fusion.
SIM_RADIO_THREAD_NICE = 10
SWEEP_SLOTS = 2  # nodes taking turns on the sounding channel (a pair)
SIM_NODE_IDS = (1, 2)  # the built-in simulated pair


# --------------------------------------------------------------------------------------
# values
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Truth:
    """Ground truth of a simulated room: walls in node 1's frame (x_left, x_right,
    y_bottom, y_top, m) and every node's true pose."""

    walls_m: tuple[float, float, float, float]
    poses: tuple[NodePose, ...]


@dataclass(frozen=True)
class Sweep:
    """One sweep of one node as a source delivers it.

    ``end_s``: capture clock (s since epoch) of the sweep's last sample, the clock of the
    estimator. ``captures``: the raw dwells of a driver-layer node (empty for a source
    that delivers echoes). ``sectors``: one SectorEchoes per sector when the source
    detects echoes itself (else ``None``: the session's processor does). ``cir``: the
    sweep's CIRs ``[8, N]`` when the source makes them itself.
    """

    node_id: int
    sweep_id: int
    end_s: float
    captures: tuple[Capture, ...] = ()
    sectors: tuple[SectorEchoes, ...] | None = None
    cir: CIR | None = None

    @classmethod
    def of_captures(cls, captures: Sequence[Capture]) -> Sweep:
        """The sweep of a driver-layer node's captures (one node, one sweep id)."""
        caps = tuple(captures)
        if not caps:
            raise ConfigError("a sweep needs at least one capture", key="captures", value=())
        return cls(node_id=caps[0].node_id, sweep_id=caps[0].sweep_id,
                   end_s=float(caps[-1].timestamp_s), captures=caps)


# --------------------------------------------------------------------------------------
# the interface and its registry
# --------------------------------------------------------------------------------------
class SweepSource(abc.ABC):
    """One node's sweeps, one at a time.

    ``node_id``: the node; ``pose``: its pose in node 1's frame when known (else
    ``None``; node 2's all None: unknown relative to node 1, to be found); ``pose_guess``:
    a coarse guess of that unknown pose when there is one; ``truth``: the room's ground
    truth when simulated. Close a source (or use it as a context manager) to release its
    devices.
    """

    node_id: int
    pose: NodePose | None = None
    pose_guess: PoseGuess | None = None
    truth: Truth | None = None

    @abc.abstractmethod
    def sweep(self, want_cir: bool = False) -> Sweep:
        """The next sweep. ``want_cir`` asks a source that makes echoes itself to make the
        CIRs too (driver-layer sources ignore it: their CIRs come from the DSP)."""

    @property
    def counters(self) -> dict[str, int]:
        """The source's fault and traffic counters (empty when it keeps none)."""
        return {}

    def close(self) -> None:  # noqa: B027 - a source without devices has nothing to release
        """Release the source's devices and threads (idempotent)."""

    def __enter__(self) -> SweepSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


SOURCES: dict[str, Callable[..., SweepSource]] = {}


def register_source(name: str) -> Callable[[Callable[..., SweepSource]],
                                           Callable[..., SweepSource]]:
    """Register a source factory ``factory(node_id, **options) -> SweepSource`` by name."""
    def add(factory: Callable[..., SweepSource]) -> Callable[..., SweepSource]:
        if name in SOURCES:
            raise ValueError(f"sweep source {name!r} is registered twice")
        SOURCES[name] = factory
        return factory
    return add


def open_source(kind: str, node_id: int, **options: Any) -> SweepSource:
    """Open the sweep source ``kind`` (one of :data:`SOURCES`) for node ``node_id``.

    Raises :class:`ConfigError` naming the available kinds for an unknown one."""
    factory = SOURCES.get(kind)
    if factory is None:
        raise ConfigError(f"unknown sweep source {kind!r} (available: {', '.join(SOURCES)})",
                          key="source", value=kind)
    return factory(node_id, **options)


# --------------------------------------------------------------------------------------
# pacing
# --------------------------------------------------------------------------------------
class SweepClock:
    """When a node's next sweep starts: every ``period_s`` on a wall-clock grid, node ``n``
    offset by ``(n - 1) / slots`` of a period.

    The nodes of a pair sound the same channel, so they take turns: node 1 sweeps at the
    start of each period and node 2 half a period later (``slots`` = 2), also when their
    agents run as separate processes (the grid is the shared wall clock). A node that
    falls behind by less than a period sweeps at once; by more, it skips to its next slot
    instead of sweeping in a burst.

    ``now`` and ``sleep``: the clock read (s since epoch) and the way to wait (s), by
    default :func:`time.time` and :func:`time.sleep`; a test passes a virtual clock.
    """

    def __init__(self, period_s: float, node_id: int, slots: int = SWEEP_SLOTS, *,
                 now: Callable[[], float] = time.time,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigError(f"sweep period must be > 0 s, got {period_s!r}",
                              key="period_s", value=period_s)
        self.period_s = float(period_s)
        self.offset_s = ((node_id - 1) % slots) / slots * self.period_s
        self._now = now
        self._sleep = sleep
        self._slot: int | None = None

    def _slot_time(self, slot: int) -> float:
        return slot * self.period_s + self.offset_s

    def wait(self) -> float:
        """Sleep until this node's next slot; return its wall-clock time (s since epoch)."""
        now = self._now()
        first = math.ceil((now - self.offset_s) / self.period_s)
        if self._slot is None or self._slot_time(self._slot + 1) < now - self.period_s:
            self._slot = first
        else:
            self._slot += 1
        left = self._slot_time(self._slot) - now
        if left > 0:
            self._sleep(min(left, self.period_s))  # bounded: a wall-clock step never stalls
        return self._slot_time(self._slot)


def _sweep_rate_clock(sweep_rate_hz: float | None, node_id: int) -> SweepClock | None:
    if sweep_rate_hz is None:
        return None
    if not (isinstance(sweep_rate_hz, int | float) and math.isfinite(sweep_rate_hz)
            and sweep_rate_hz > 0):
        raise ConfigError(f"sweep_rate_hz must be > 0, got {sweep_rate_hz!r}",
                          key="sweep_rate_hz", value=sweep_rate_hz)
    return SweepClock(1.0 / sweep_rate_hz, node_id)


def _lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's niceness by ``increment`` (Linux: niceness is per thread;
    threads it starts inherit it). Where that is not possible the thread runs as it is."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
    except (AttributeError, OSError) as exc:
        log.debug("could not lower the simulated radio's priority: %s", exc)


# --------------------------------------------------------------------------------------
# driver-layer nodes (real and simulated)
# --------------------------------------------------------------------------------------
class NodeSweepSource(SweepSource):
    """A driver-layer :class:`~sectormap.firmware_iface.node.Node` as a sweep source: each
    sweep is the node's eight captures (``Node.sweep()``).

    ``sweep_rate_hz``: sweep in this node's slots of a :class:`SweepClock` (``None``: on
    demand). ``radio_thread``: run the sweeps on a thread of lower priority
    (:data:`SIM_RADIO_THREAD_NICE`) that, when paced, captures the next sweep in its slot
    while the host processes the last one — as a radio captures while the host computes.
    ``spec``: the sounding sequence the node was configured with; ``system_gain``: the
    board's known complex gain (simulated boards), for calibration.
    """

    def __init__(self, node: Node, spec: SequenceSpec, *, pose: NodePose | None = None,
                 truth: Truth | None = None, system_gain: complex | None = None, antenna: dict | None = None,
                 sweep_rate_hz: float | None = None, radio_thread: bool = False) -> None:
        self.node = node
        self.spec = spec
        self.node_id = node.node_id
        self.pose = pose
        self.truth = truth
        self.system_gain = system_gain
        self.antenna = antenna
        self.clock = _sweep_rate_clock(sweep_rate_hz, node.node_id)
        self._radio: ThreadPoolExecutor | None = None
        if radio_thread:
            self._radio = ThreadPoolExecutor(max_workers=1,
                                             thread_name_prefix=f"radio-node{self.node_id}",
                                             initializer=_lower_thread_priority,
                                             initargs=(SIM_RADIO_THREAD_NICE,))
        self._pending: Future[tuple[Capture, ...]] | None = None
        self._closed = False

    @property
    def serial(self) -> str | None:
        """The transceiver's serial (``None`` when it reports none)."""
        try:
            return str(self.node.transceiver.serial) or None
        except AttributeError:
            return None

    @property
    def counters(self) -> dict[str, int]:
        return dict(getattr(self.node, "counters", {}))

    def _paced_sweep(self) -> tuple[Capture, ...]:
        if self.clock is not None:
            self.clock.wait()
        return self.node.sweep()

    def sweep(self, want_cir: bool = False) -> Sweep:
        if self._radio is None:
            return Sweep.of_captures(self._paced_sweep())
        pending, self._pending = self._pending, None
        if pending is None:
            pending = self._radio.submit(self._paced_sweep)
        captures = pending.result()  # a failed sweep raises here, nothing is queued
        if self.clock is not None:
            # paced: the radio keeps to its slots while the host computes, so a DSP that
            # runs into the next slot does not push the node out of its turn. Back to back,
            # a sweep captured ahead would only wait for the DSP (and slow it down): the
            # next sweep starts when the host asks for it.
            self._pending = self._radio.submit(self._paced_sweep)
        return Sweep.of_captures(captures)

    def close(self) -> None:
        """Let a sweep in flight finish, then close the node."""
        if self._closed:
            return
        self._closed = True
        if self._radio is not None:
            self._radio.shutdown(wait=True, cancel_futures=True)
        self._pending = None
        self.node.close()


def _capture_format(accumulate: bool) -> str:
    return "ci32" if accumulate else "ci16"


def _configured(node: Node, radio: RadioConfig, spec: SequenceSpec) -> Node:
    try:
        node.configure(radio, spec.generate())
    except BaseException:
        node.close()
        raise
    return node


def default_sequence(radio: RadioConfig) -> SequenceSpec:
    """The default sounding sequence for ``radio``: Zadoff–Chu of the radio's length."""
    return SequenceSpec.from_dict({"kind": "zc", "length": radio.sequence_length,
                                   "root": k.DEFAULT_ZC_ROOT})


@register_source("node")
def open_node_source(node_id: int, *, radio_args: str, switch: str,
                     pose: NodePose | None = None, radio: RadioConfig | None = None,
                     spec: SequenceSpec | None = None, accumulate: bool = False,
                     sweep_rate_hz: float | None = None,
                     radio_thread: bool = False) -> NodeSweepSource:
    """A node on real devices: transceiver ``radio_args`` (``usb:serial=…``), switch URL
    ``switch``, configured with ``radio`` and the sounding sequence ``spec``."""
    radio = radio or RadioConfig()
    spec = spec or default_sequence(radio)
    if not switch:
        raise ConfigError(f"node {node_id} needs a switch URL", key=f"nodes[{node_id}].switch",
                          value=switch)
    node = _configured(Node.open(node_id, radio_args, switch, fmt=_capture_format(accumulate)),
                       radio, spec)
    return NodeSweepSource(node, spec, pose=pose, sweep_rate_hz=sweep_rate_hz,
                           radio_thread=radio_thread)


def sim_serial(scenario: str, pair: int, node: int, seed: int,
               headings_deg: tuple[float, float] | None = None) -> str:
    """Serial of the simulated transceiver of one (scenario, pair, node, seed[, headings]):
    distinct for every combination (the simulated bus reuses a device by its serial) and
    within the USB serial limit (``protocol.SERIAL_MAX_CHARS``, 16) for any values:
    ``SIM<node>-`` and a hash of all the parameters."""
    prefix = f"SIM{node}-"
    key = f"{scenario}\0{pair}\0{node}\0{seed}"
    if headings_deg is not None:
        key += f"\0{format_headings(headings_deg)}"
    digest = hashlib.sha256(key.encode()).hexdigest()
    return prefix + digest[:p.SERIAL_MAX_CHARS - len(prefix)].upper()


def sim_radio_args(scenario: str, pair: int, node: int, seed: int,
                   headings_deg: tuple[float, float] | None = None) -> str:
    """The driver-layer args string of a simulated transceiver (docs/protocol.md §5)."""
    return (f"sim:scenario={scenario},pair={pair},node={node},seed={seed},"
            f"serial={sim_serial(scenario, pair, node, seed, headings_deg)}" +
            (f",headings={format_headings(headings_deg)}" if headings_deg is not None
             else ""))


def sim_truth(sim: ChannelSimulator) -> Truth:
    """The ground truth a node's simulator knows: walls in node 1's frame, both poses."""
    t = sim.truth
    return Truth(walls_m=tuple(float(w) for w in t.walls_node1_m),
                 poses=tuple(NodePose(int(q[0]), float(q[1]), float(q[2]), float(q[3]))
                             for q in t.poses))


def body_frame_pose(truth: Truth, node_id: int) -> NodePose:
    """What a node knows of its pose when the room's orientation is unknown: node 1 at the
    origin of its own frame, heading ``None``; node 2's position and heading relative to
    node 1 (the truth turned into node 1's own frame)."""
    return next(q for q in body_frame_poses([(q.node_id, q.x_m, q.y_m, q.heading_deg)
                                             for q in truth.poses]) if q.node_id == node_id)


@register_source("sim")
def open_sim_source(node_id: int, *, scenario: str = "paper-room", pair: int = 0,
                    seed: int = 0, radio: RadioConfig | None = None,
                    spec: SequenceSpec | None = None, accumulate: bool = False,
                    sweep_rate_hz: float | None = None,
                    radio_thread: bool = False,
                    headings_deg: tuple[float, float] | None = None,
                    known_headings: bool = False,
                    relative_pose: str | None = None) -> NodeSweepSource:
    """Node ``node_id`` (1 or 2) of the simulated pair ``pair`` of ``scenario``, opened
    through the driver layer, with its true pose, the room's truth, the board's system
    gain and the scene's sector antennas.

    ``headings_deg`` (node 1's, node 2's; deg, CCW from the room's +x): the pair's nodes
    turned to these headings, and the room's orientation unknown to the node: its pose is
    then in node 1's own frame (:func:`body_frame_pose`; node 1's heading ``None``), the
    truth stays in the room's axes; ``known_headings``: the true (room-frame) pose
    instead, as if the headings were measured.

    ``relative_pose`` (with ``headings_deg``, not ``known_headings``): ``"unknown"``: node
    2's pose is unknown too (all None, found by the estimator); ``"guess"``: and node 2's
    source carries the coarse guess ``sectormap evaluate --relative-pose guess`` makes for
    this pair (:func:`~sectormap.estimator.evaluate.pose_guess_for`, seeded by ``seed +
    pair``)."""
    if node_id not in SIM_NODE_IDS:
        raise ConfigError(f"a simulated pair has nodes 1 and 2, got {node_id}",
                          key="node_id", value=node_id)
    if relative_pose is not None and (relative_pose not in RELATIVE_POSE_MODES
                                      or headings_deg is None or known_headings):
        raise ConfigError(f"relative_pose {relative_pose!r} must be one of "
                          f"{RELATIVE_POSE_MODES}, with headings_deg and without "
                          f"known_headings (node 1's heading unknown too)",
                          key="relative_pose", value=relative_pose)
    radio = radio or RadioConfig()
    spec = spec or default_sequence(radio)
    if headings_deg is not None:
        headings_deg = (float(headings_deg[0]), float(headings_deg[1]))
    sim = pair_simulators(load_scene(scenario), radio, pair=pair, seed=seed,
                          headings_deg=headings_deg)[node_id - 1]
    truth = sim_truth(sim)
    node = Node.open(node_id, sim_radio_args(scenario, pair, node_id, seed, headings_deg),
                     f"sp8tsim://{sim_serial(scenario, pair, node_id, seed, headings_deg)}",
                     fmt=_capture_format(accumulate))
    _configured(node, radio, spec)
    sectors = sim.sectors  # the scene's antennas (its [antenna] table, or the default)
    pose = next(q for q in truth.poses if q.node_id == node_id) \
        if headings_deg is None or known_headings else body_frame_pose(truth, node_id)
    guess = None
    if relative_pose is not None and node_id != 1:
        if relative_pose == "guess":
            guess = pose_guess_for(pose, seed + pair)
        pose = NodePose(node_id, None, None, None)
    source = NodeSweepSource(
        node, spec, pose=pose, truth=truth,
        system_gain=complex(sim.adc_scale) / k.ADC_FULL_SCALE_CODE,
        antenna={"gain_dbi": float(sectors.peak_gain_dbi),
                 "beamwidth_deg": float(sectors.beamwidth_deg),
                 "elevation_beamwidth_deg": float(sectors.elevation_beamwidth_deg)},
        sweep_rate_hz=sweep_rate_hz, radio_thread=radio_thread)
    source.pose_guess = guess
    return source


# --------------------------------------------------------------------------------------
# synthetic echoes
# --------------------------------------------------------------------------------------
@register_source("synthetic")
class SyntheticSweepSource(SweepSource):
    """Geometric echoes of a known room for one node, paced at ``sweep_rate_hz``.

    Uses :func:`sectormap.estimator.synthetic.synthetic_sweep` (walls, corners, floor and
    ceiling, ``range_sigma_m`` Gaussian range error). CIRs, when asked for, are
    band-limited pulses at the echo delays on the radio's delay grid, shape
    ``[8, sequence_length]``. A sweep is stamped with the wall clock when it is made.
    """

    def __init__(self, node_id: int, *, walls_m: tuple[float, float, float, float] =
                 SYNTHETIC_WALLS_M, poses: tuple[NodePose, ...] = SYNTHETIC_POSES,
                 sweep_rate_hz: float | None = DEFAULT_SWEEP_RATE_HZ,
                 range_sigma_m: float = SYNTHETIC_RANGE_SIGMA_M, seed: int = 0,
                 radio: RadioConfig | None = None) -> None:
        by_id = {q.node_id: q for q in poses}
        if node_id not in by_id:
            raise ConfigError(f"no pose for node {node_id} (poses for {sorted(by_id)})",
                              key="node_id", value=node_id)
        self.node_id = node_id
        self.walls_m = walls_m
        self.pose = by_id[node_id]
        self.truth = Truth(walls_m=tuple(walls_m), poses=tuple(poses))
        self.clock = _sweep_rate_clock(sweep_rate_hz or DEFAULT_SWEEP_RATE_HZ, node_id)
        self.range_sigma_m = range_sigma_m
        self.radio = radio or RadioConfig()
        self.rng = np.random.default_rng(seed + 1000 * node_id)
        self.sweep_id = 0

    def sweep(self, want_cir: bool = False) -> Sweep:
        self.clock.wait()
        end_s = time.time()
        sectors = synthetic_sweep(self.walls_m, self.pose, sweep_id=self.sweep_id,
                                  range_sigma_m=self.range_sigma_m, rng=self.rng,
                                  node_height_m=k.DEFAULT_NODE_HEIGHT_M,
                                  ceiling_height_m=SYNTHETIC_CEILING_M)
        result = Sweep(node_id=self.node_id, sweep_id=self.sweep_id, end_s=end_s,
                       sectors=tuple(sectors), cir=self._cir(sectors) if want_cir else None)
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
