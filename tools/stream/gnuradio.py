"""CIRs for GNU Radio: a stream a stock gr-zeromq ``ZMQ SUB Source`` consumes as it is.

One ZeroMQ PUB socket per node. Every sector dwell of every sweep is one single-frame
message: that sector's CIR as raw little-endian complex64 (numpy ``<c8``, GNU Radio's
``gr_complex``), ``n_taps`` values, tap k at round-trip delay k / sample rate (circular:
the last taps are small negative delays), in the DSP's CIR units (``docs/dsp.md``: with a
calibration √ of the power gain relative to TX power, leakage and system delay removed).
No header frame, no topic: a ``ZMQ SUB Source`` with type *complex*, vector length
``n_taps`` (the sounding sequence's length, 1024 by default) and *pass tags* off reads it
as a stream of vectors. Messages of a sweep come in the node's sector order (0..7), so the
vector index modulo 8 is the sector. ``docs/gnuradio.md`` and ``docs/gnuradio-cirs.grc``
show a flowgraph.

A slow or absent GNU Radio never holds the session back: a message the socket cannot queue
(``sndhwm`` messages per subscriber) is dropped and counted in :attr:`dropped`.
"""

from __future__ import annotations

import collections
import logging

import numpy as np
import zmq

from sectormap.tools.stream.errors import StreamError

log = logging.getLogger(__name__)

CIR_DTYPE = np.dtype("<c8")  # GNU Radio's gr_complex, little-endian
DEFAULT_SNDHWM = 1000  # dwells queued per subscriber (125 sweeps) before dropping


class GnuRadioCirPublisher:
    """Publishes every dwell's CIR of the nodes in ``endpoints`` (``{node_id: endpoint}``,
    each bound by one PUB socket; ``tcp://127.0.0.1:*`` picks a free port, read
    :attr:`endpoints` afterwards). Call it with a session's step results (anything with
    ``node_id`` and ``cir``: :class:`~sectormap.dsp.types.CIR`, taps ``[S, n_taps]``)."""

    def __init__(self, endpoints: dict[int, str], *, sndhwm: int = DEFAULT_SNDHWM) -> None:
        self._ctx = zmq.Context()
        self._socks: dict[int, zmq.Socket] = {}
        self.endpoints: dict[int, str] = {}
        self.sent: collections.Counter[int] = collections.Counter()
        self.dropped: collections.Counter[int] = collections.Counter()
        self.n_taps: dict[int, int] = {}
        try:
            for node_id, endpoint in endpoints.items():
                sock = self._ctx.socket(zmq.PUB)
                sock.linger = 0
                sock.sndhwm = sndhwm
                sock.setsockopt(zmq.MAXMSGSIZE, 1024)  # a subscriber sends subscriptions only
                try:
                    sock.bind(endpoint)
                except zmq.ZMQError as exc:
                    sock.close()
                    raise StreamError(f"cannot bind the GNU Radio CIR stream of node "
                                      f"{node_id} to {endpoint}: {exc}") from exc
                self._socks[node_id] = sock
                self.endpoints[node_id] = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        except BaseException:
            self.close()
            raise

    def __call__(self, result: object) -> None:
        node_id = getattr(result, "node_id", None)
        cir = getattr(result, "cir", None)
        sock = self._socks.get(node_id)  # type: ignore[arg-type]
        if sock is None or cir is None:
            return
        taps = np.ascontiguousarray(cir.taps, dtype=CIR_DTYPE)
        self.n_taps[node_id] = taps.shape[1]
        for row in taps:
            try:
                sock.send(row.tobytes(), zmq.NOBLOCK)
                self.sent[node_id] += 1
            except zmq.Again:
                self.dropped[node_id] += 1

    def close(self) -> None:
        for sock in self._socks.values():
            sock.close(linger=0)
        self._socks.clear()
        self._ctx.term()


def parse_endpoints(specs: list[str] | None, default_host: str = "127.0.0.1"
                    ) -> dict[int, str]:
    """``["1=tcp://127.0.0.1:5600", "2=5601"]`` → ``{1: "tcp://…:5600", 2: "tcp://…:5601"}``
    (a bare port binds ``default_host``); :class:`StreamError` naming a bad item."""
    out: dict[int, str] = {}
    for spec in specs or []:
        node, sep, where = spec.partition("=")
        if not sep or not node.strip().isdigit() or not where.strip():
            raise StreamError(f"--gr-cirs wants NODE=ENDPOINT or NODE=PORT, got {spec!r}")
        where = where.strip()
        out[int(node)] = f"tcp://{default_host}:{where}" if where.isdigit() else where
    return out
