"""A running session's Foxglove output: ``survey``/``fusion`` ``--mcap FILE`` and
``--foxglove [HOST:]PORT``.

:class:`LiveFoxglove` is a session's publish callback (it takes each
:class:`~sectormap.tools.session.pipeline.StepResult`, one node's processed sweep) and logs
it with :meth:`FoxgloveChannels.log_sweep <.messages.FoxgloveChannels.log_sweep>`, the
rule the export follows too, at the sweep's end on the capture clock. One foxglove-sdk
context feeds an MCAP writer (:mod:`.writer`: every topic but ``/status``) and a WebSocket
server (:func:`.bridge.start_server`: every topic, and ``/status`` with the session's
counters once per second of capture time and when it ends). Close it in a ``finally``: the
MCAP file gets its summary then; a process killed before that (SIGKILL, power loss) leaves a
truncated file.
"""

from __future__ import annotations

import collections
import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

import foxglove

from sectormap.estimator.types import MapQuality
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools import software_version
from sectormap.tools.foxglove.bridge import start_server
from sectormap.tools.foxglove.messages import FoxgloveChannels
from sectormap.tools.foxglove.writer import open_mcap_file
from sectormap.tools.session.pipeline import StepResult

STATUS_INTERVAL_S = 1.0  # capture-clock seconds between live /status messages


class LiveFoxglove:
    """Logs a session's sweeps to an MCAP file (``mcap``) and/or a Foxglove WebSocket server
    on ``serve`` = ``(host, port)`` (port 0: a free one). ``source``: the command
    (``survey``, ``fusion``); ``truth_walls``: the true room, when simulated (a caller may
    give it with a sweep instead); ``metadata``: more fields of the MCAP file's ``sectormap``
    metadata record, which is written when it is closed."""

    def __init__(self, *, source: str, mcap: str | os.PathLike | None = None,
                 overwrite: bool = False, serve: tuple[str, int] | None = None,
                 truth_walls: Sequence[float] | None = None, metadata: dict | None = None,
                 cir_max_range_m: float | None = None) -> None:
        if mcap is None and serve is None:
            raise ValueError("LiveFoxglove needs an MCAP file or a server address")
        self.source = source
        self.truth_walls = None if truth_walls is None else tuple(truth_walls)
        self.metadata = dict(metadata or {})
        self.context = foxglove.Context()
        kw = {} if cir_max_range_m is None else {"cir_max_range_m": cir_max_range_m}
        self.channels = FoxgloveChannels(self.context, status=serve is not None, **kw)
        self.mcap_path = None if mcap is None else Path(mcap)
        self.mcap = None
        self.server = None
        self.host = None if serve is None else serve[0]
        self.sweeps: collections.Counter[int] = collections.Counter()
        self.maps = 0
        self.quality_flags: list[str] = []
        self._last_t: float | None = None
        self._last_status = -math.inf
        self._closed = False
        self.url: str | None = None  # the server's address, ws://HOST:PORT
        try:
            if mcap is not None:
                self.mcap = open_mcap_file(mcap, self.context, overwrite=overwrite)
            if serve is not None:
                try:
                    self.server = start_server(serve[0], serve[1], self.context)
                except Exception as exc:  # the SDK raises its own error types
                    raise ConfigError(f"--foxglove: cannot serve on {serve[0]}:{serve[1]}: "
                                      f"{exc}", key="foxglove", value=f"{serve[0]}:{serve[1]}"
                                      ) from exc
        except BaseException:
            self.close()
            raise
        if self.server is not None:
            host = f"[{self.host}]" if ":" in str(self.host) else self.host
            self.url = f"ws://{host}:{self.server.port}"

    def __call__(self, result: StepResult, truth_walls: Sequence[float] | None = None) -> None:
        """Log one processed sweep (``truth_walls``: the true room, when it became known)."""
        if truth_walls is not None:
            self.truth_walls = tuple(truth_walls)
        t = result.sweep_end_s
        self.channels.log_sweep(result.node_id, result.sweep_id, t,
                                sector_echoes=result.sector_echoes, cir=result.cir,
                                room_map=result.room_map, pose=result.pose,
                                truth_walls=self.truth_walls)
        self.sweeps[result.node_id] += 1
        if result.room_map is not None:
            self.maps += 1
            self.quality_flags = [f.name for f in MapQuality
                                  if f and f in result.room_map.quality]
        self._last_t = t if self._last_t is None else max(t, self._last_t)
        if self.server is not None and t - self._last_status >= STATUS_INTERVAL_S:
            self._status(t, ended=False)

    def _status(self, t_s: float, *, ended: bool, error: str | None = None) -> None:
        self._last_status = t_s
        body: dict = {"source": self.source, "ended": ended,
                      "quality_flags": self.quality_flags,
                      "counters": {"sweeps": {str(n): c for n, c in sorted(self.sweeps.items())},
                                   "maps": self.maps},
                      "messages": {t: n for t, n in self.channels.counts.items() if n}}
        if error is not None:
            body["event"] = {"event": "error", "error": error}
        elif ended:
            body["event"] = {"event": "end"}
        self.channels.log_status(body, t_s)

    def summary(self) -> dict:
        """``mcap`` (the file), ``foxglove`` (the server's URL) and ``messages`` per topic."""
        return {"mcap": None if self.mcap_path is None else str(self.mcap_path),
                "foxglove": self.url,
                "messages": {t: n for t, n in self.channels.counts.items() if n}}

    def close(self, *, error: str | None = None) -> None:
        """The last ``/status`` (``ended``, with ``error`` when the session failed), the
        MCAP file's metadata and summary, the server stopped. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.server is not None:
                self._status(self._last_t if self._last_t is not None else time.time(),
                             ended=True, error=error)
            if self.mcap is not None:
                meta = {"software_version": software_version(), "source": self.source,
                        "entries": str(sum(self.sweeps.values())), **{
                            k: str(v) for k, v in self.metadata.items() if v is not None}}
                if self.truth_walls is not None:
                    meta["truth_walls_m"] = json.dumps(list(self.truth_walls))
                if error is not None:
                    meta["error"] = error
                self.mcap.write_metadata("sectormap", meta)
        finally:
            try:
                if self.mcap is not None:
                    self.mcap.close()
            finally:
                if self.server is not None:
                    self.server.stop()
