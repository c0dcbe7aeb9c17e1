"""``sectormap foxglove``: serve a live map stream to Foxglove (WebSocket protocol)."""

from __future__ import annotations

import argparse
import logging
import time

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.commands.common import FOXGLOVE_HINT, print_ready, stop_on_signals
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError

log = logging.getLogger(__name__)
DEFAULT_PORT = 8765  # Foxglove's default WebSocket port


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("foxglove", help="serve a live map stream to Foxglove",
                       description="Subscribe to sectormap map streams (a survey's or "
                                   "fusion's; an agent's for CIRs) and serve the room, poses, "
                                   "echo rays, CIR magnitudes and counters over the Foxglove "
                                   "WebSocket protocol (docs/foxglove.md). Open Foxglove, "
                                   "'Open connection', Foxglove WebSocket, ws://HOST:PORT.")
    p.add_argument("--stream", action="append", default=None, metavar="PUB[,SNAPSHOT]",
                   help="a stream's publisher endpoint and snapshot endpoint ('none': no "
                        f"snapshot); repeatable (default {s.DEFAULT_MAP_ENDPOINT},"
                        f"{s.DEFAULT_MAP_SNAPSHOT_ENDPOINT})")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the WebSocket server binds (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port, 0 = a free one (default {DEFAULT_PORT})")
    p.add_argument("--cirs", type=int, default=0, metavar="N",
                   help="ask each stream for the CIRs of its next N sweeps, again after every "
                        "N received (agents answer; others refuse: logged)")
    p.add_argument("--cir-max-range-m", type=float, default=None, metavar="M",
                   help="CIR taps shown on /cir: one-way range 0..M (default 30)")
    p.add_argument("--timeout", type=float, default=s.DEFAULT_SNAPSHOT_TIMEOUT_S, metavar="S",
                   help="seconds to wait for each stream to answer at start")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until interrupted)")
    p.set_defaults(func=cmd_foxglove)


def _streams(args: argparse.Namespace) -> list[tuple[str, str | None]]:
    out = []
    for spec in args.stream or [f"{s.DEFAULT_MAP_ENDPOINT},{s.DEFAULT_MAP_SNAPSHOT_ENDPOINT}"]:
        pub, _, snap = spec.partition(",")
        if not pub:
            raise ConfigError(f"--stream {spec!r}: give PUB[,SNAPSHOT]", key="stream",
                              value=spec)
        out.append((pub, None if not snap or snap.lower() == "none" else snap))
    return out


def _ask_cirs(client, n: int) -> None:  # noqa: ANN001 - a StreamClient
    try:
        client.request("CIRS?", {"sweeps": n})
    except StreamError as exc:
        log.warning("stream %s gives no CIRs: %s", client.pub_endpoint, exc)


def cmd_foxglove(args: argparse.Namespace) -> int:
    try:
        import foxglove as fg

        from sectormap.tools.foxglove.bridge import FoxgloveBridge, start_server
        from sectormap.tools.foxglove.messages import FoxgloveChannels
    except ImportError as exc:
        raise ConfigError(f"foxglove {FOXGLOVE_HINT} ({exc})", key="foxglove",
                          value=None) from exc
    from sectormap.tools.stream.net import StreamClient
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0..65535, got {args.port}", key="port",
                          value=args.port)
    if args.cirs < 0 or args.cirs > 1000:
        raise ConfigError(f"--cirs must be 0..1000, got {args.cirs}", key="cirs",
                          value=args.cirs)
    clients: list = []
    server = None
    with stop_on_signals() as stop:
        try:
            for pub, snap in _streams(args):
                c = StreamClient(pub, snap, heartbeat_events=True)
                clients.append(c)
                c.sync(args.timeout)
                if args.cirs:
                    _ask_cirs(c, args.cirs)
            ctx = fg.Context()
            kw = {} if args.cir_max_range_m is None else {
                "cir_max_range_m": args.cir_max_range_m}
            channels = FoxgloveChannels(ctx, status=True, **kw)
            try:
                server = start_server(args.host, args.port, ctx)
            except Exception as exc:  # the SDK raises its own error types
                raise ConfigError(f"cannot serve on {args.host}:{args.port}: {exc}",
                                  key="port", value=args.port) from exc
            bridge = FoxgloveBridge(clients, channels)
            url = f"ws://{args.host}:{server.port}"
            print_ready(role="foxglove", url=url, port=server.port,
                        streams=[c.pub_endpoint for c in clients])
            asked = {id(c): 0 for c in clients}
            t_end = None if args.duration is None else time.monotonic() + args.duration
            while not stop() and (t_end is None or time.monotonic() < t_end):
                bridge.step(0.2)
                for c in clients if args.cirs else ():
                    got = c.counters.get("updates_cirs", 0)
                    if got - asked[id(c)] >= args.cirs:
                        asked[id(c)] = got
                        _ask_cirs(c, args.cirs)
        finally:
            if server is not None:
                server.stop()
            for c in clients:
                c.close()
    return 0
