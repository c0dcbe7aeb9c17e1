"""The node agent of the distributed session: one node's sweeps on its own stream.

An agent owns one :class:`~.sources.SweepSource` and the session's
:class:`~.pipeline.SweepProcessor`; it publishes every sweep's echoes (topic ``echoes``,
key ``node<N>``) and, when a client asked with a ``CIRS?`` request, the next sweeps' CIRs
(topic ``cirs``). ``sectormap agent`` runs one in its own process; the fusion
(:mod:`.fusion`) subscribes to every agent.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import logging
import math
import time
from collections.abc import Callable

from sectormap.dsp.types import SectorEchoes
from sectormap.firmware_iface.base import SectormapError
from sectormap.tools.session.pipeline import PROCESSING_ERRORS, SessionPipeline, SweepProcessor
from sectormap.tools.session.publish import truth_json
from sectormap.tools.session.setup import measure_node_calibration
from sectormap.tools.session.sources import NodeSweepSource, SweepSource
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import StreamServer

log = logging.getLogger(__name__)

MAX_CIR_REQUEST_SWEEPS = 1000  # one CIRS? request asks for at most this many sweeps
# CIRs pending: a client's are the next sweeps it asked for (its requests add up, to this cap);
# every CIR goes to every subscriber, so the agent publishes the CIRs of the next
# max(client's pending) sweeps, never more than this cap, however many clients ask
MAX_CIR_PENDING = 1000  # 50 s at 20 sweeps/s
MAX_CIR_CLIENTS = 32  # clients whose pending CIRs are tracked; one more shares what is pending
FAULT_BACKOFF_S = 0.1  # an agent whose sweep failed waits this long before the next
REQ_CIRS = "CIRS?"


def agent_processor(source: SweepSource) -> SweepProcessor:
    """The DSP stage of an agent's node: for a driver-layer node, its sounding sequence and
    a calibration measured now (as ``sectormap survey --sim`` does); a source that makes
    its own echoes needs none."""
    if isinstance(source, NodeSweepSource):
        return SweepProcessor(source.spec, {source.node_id: measure_node_calibration(
            source, source.spec)})
    return SweepProcessor(None, {})


class NodeAgent:
    """Publishes one node's sweeps: echoes every sweep, CIRs for sweeps clients asked for.

    ``server`` is the agent's :class:`StreamServer`; its ``CIRS?`` requests (payload
    ``{"sweeps": n}``) are answered here: a client's requests add up to at most
    :data:`MAX_CIR_PENDING` sweeps pending, and as every CIR goes to every subscriber the
    agent publishes CIRs for the largest number any client has pending
    (:attr:`cir_sweeps_pending`), so never more than that cap. ``processor``: the node's DSP
    stage (default: :func:`agent_processor`).
    """

    def __init__(self, node_id: int, source: SweepSource, server: StreamServer,
                 processor: SweepProcessor | None = None) -> None:
        self.node_id = node_id
        self.source = source
        self.pipeline = SessionPipeline(processor or agent_processor(source), None, {})
        self.truth = truth_json(source.truth)  # the stream's truth object, made once
        self.server = server
        self.server.request_handler = self._on_request
        self._cir_pending: dict[bytes, int] = {}  # client -> the next sweeps it asked for
        self.counters: collections.Counter[str] = collections.Counter()
        server.counter_groups["agent"] = self.counters

    @property
    def cir_sweeps_pending(self) -> int:
        """The next sweeps whose CIRs the agent publishes (what the most demanding client
        has pending; at most :data:`MAX_CIR_PENDING`)."""
        return max(self._cir_pending.values(), default=0)

    def _on_request(self, name: str, payload: dict, client: bytes = b"") -> dict:
        if name != REQ_CIRS:
            raise StreamError(f"unknown request {name!r} (agents answer {REQ_CIRS})")
        n = payload.get("sweeps", 1)
        if not (isinstance(n, int) and not isinstance(n, bool)
                and 1 <= n <= MAX_CIR_REQUEST_SWEEPS):
            raise StreamError(f"CIRS? sweeps must be an integer in 1..{MAX_CIR_REQUEST_SWEEPS}"
                              f", got {n!r}")
        total = self.cir_sweeps_pending
        mine = self._cir_pending.get(client)
        if mine is None and len(self._cir_pending) >= MAX_CIR_CLIENTS:
            # no room to track one more client: it shares the CIRs already coming (>= 1, as
            # every tracked client has some pending)
            granted = pending = min(n, total)
        else:
            mine = mine or 0
            pending = min(mine + n, MAX_CIR_PENDING)
            granted = pending - mine
            if granted:
                self._cir_pending[client] = pending
        self.counters["cir_sweeps_granted"] += granted
        if granted < n:
            self.counters["cir_sweeps_refused"] += n - granted
        if granted == 0:
            self.counters["cir_requests_refused"] += 1
            raise StreamError(f"{REQ_CIRS} refused: granted 0 of {n}; this client has "
                              f"{pending} sweeps pending, the cap is {MAX_CIR_PENDING}")
        return {"node_id": self.node_id, "sweeps": n, "granted": granted, "pending": pending,
                "pending_total": self.cir_sweeps_pending, "cap": MAX_CIR_PENDING}

    def _cir_published(self) -> None:
        """One sweep's CIRs went out: one sweep less pending for every client."""
        self._cir_pending = {c: k - 1 for c, k in self._cir_pending.items() if k > 1}

    def _finite_echoes(self, se: SectorEchoes) -> SectorEchoes:
        """``se`` without echoes that have a non-finite value (not measurements), counted."""
        keep = tuple(e for e in se.echoes
                     if all(math.isfinite(v) for v in (e.rtt_s, e.sigma_s, e.snr_db,
                                                       e.amplitude.real, e.amplitude.imag)))
        if len(keep) == len(se.echoes):
            return se
        self.counters["nonfinite_echoes_dropped"] += len(se.echoes) - len(keep)
        return dataclasses.replace(se, echoes=keep)

    def _count_fault(self, what: str, exc: Exception) -> None:
        self.counters[what] += 1
        n = self.counters[what]
        # counted (and in every heartbeat); logged at 1, 10, 100, … not at every sweep
        level = logging.WARNING if math.log10(n).is_integer() else logging.DEBUG
        log.log(level, "node %d: %s (%d so far): %s", self.node_id, what.replace("_", " "), n,
                exc)

    def step(self) -> bool:
        """Run one sweep and publish it; ``False`` when the sweep failed or was not
        processed. Faults of the source and the DSP are counted and survived."""
        want_cir = self.cir_sweeps_pending > 0
        try:
            sweep = self.source.sweep(want_cir)
        except SectormapError as exc:
            self._count_fault("sweep_errors", exc)
            self.server.poll(FAULT_BACKOFF_S)
            return False
        try:
            result = self.pipeline.step(sweep)
        except PROCESSING_ERRORS as exc:
            self._count_fault("processing_errors", exc)
            self.server.poll(0.0)
            return False
        sectors = tuple(self._finite_echoes(se) for se in result.sector_echoes)
        frame = s.EchoFrame(node_id=result.node_id, sweep_id=result.sweep_id,
                            sweep_end_wall_s=result.sweep_end_s, sectors=sectors,
                            pose=self.source.pose, truth=self.truth)
        try:
            body, arrays = s.echoes_message_parts(frame)
            self.server.publish(s.TOPIC_ECHOES, body, arrays, key=s.node_key(self.node_id))
            self.counters["sweeps"] += 1
            if want_cir and result.cir is not None:
                cbody, carrays = s.cir_message_parts(result.cir)
                self.server.publish(s.TOPIC_CIRS, cbody, carrays, key=s.node_key(self.node_id))
                self._cir_published()
        except StreamError as exc:
            self.counters["unpublishable_sweeps"] += 1
            log.warning("node %d sweep %d not published: %s", self.node_id, result.sweep_id,
                        exc)
        self.server.poll(0.0)
        return True

    def run(self, *, duration_s: float | None = None, max_sweeps: int | None = None,
            stop: Callable[[], bool] = lambda: False) -> None:
        """Sweep until ``stop()`` is true, ``duration_s`` passed or ``max_sweeps`` done."""
        t_end = time.monotonic() + duration_s if duration_s is not None else math.inf
        freeze_startup_objects()
        try:
            while not stop() and time.monotonic() < t_end:
                if max_sweeps is not None and self.counters["sweeps"] >= max_sweeps:
                    break
                self.step()
        finally:
            self.source.close()


def freeze_startup_objects() -> None:
    """Exclude what exists now (imported modules, sources, calibration) from later garbage
    collections: a full collection then visits only what the loop allocates, instead of
    pausing a sweep or a map for 10-20 ms."""
    gc.collect()
    gc.freeze()
