"""What several commands share: JSON output, signal handling and the stream options."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import (
    CurveClientKeys,
    CurveServerKeys,
    StreamClient,
    StreamServer,
)


def print_json(obj: object) -> None:
    """Print one JSON object on stdout (the ``--json`` output of every command)."""
    sys.stdout.write(json.dumps(obj, indent=None, sort_keys=True, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def print_ready(**fields: object) -> None:
    """The one JSON line a server process prints when its sockets are bound."""
    print(json.dumps({"event": "ready", **fields}), flush=True)  # noqa: T201 - output


@contextlib.contextmanager
def stop_on_signals() -> Iterator[Callable[[], bool]]:
    """Yield a callable that turns true on SIGTERM or SIGINT; restore the handlers after."""
    state = {"stop": False}

    def handler(signum: int, frame: object) -> None:
        state["stop"] = True
    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield lambda: state["stop"]
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


# --- stream options ----------------------------------------------------------------------
def add_client_arguments(p: argparse.ArgumentParser) -> None:
    """Options of a command that subscribes to a map stream."""
    p.add_argument("--endpoint", default=s.DEFAULT_MAP_ENDPOINT,
                   help=f"publisher endpoint (default {s.DEFAULT_MAP_ENDPOINT})")
    p.add_argument("--snapshot", default=s.DEFAULT_MAP_SNAPSHOT_ENDPOINT,
                   help="snapshot endpoint, or 'none' "
                        f"(default {s.DEFAULT_MAP_SNAPSHOT_ENDPOINT})")
    p.add_argument("--topics", default=",".join(s.TOPICS),
                   help="comma-separated topics (default all)")
    p.add_argument("--curve-secret", type=Path, default=None,
                   help="this client's secret certificate (NAME.key_secret)")
    p.add_argument("--curve-server-key", type=Path, default=None,
                   help="the server's public certificate (NAME.key)")
    p.add_argument("--timeout", type=float, default=s.DEFAULT_SNAPSHOT_TIMEOUT_S, metavar="S",
                   help="seconds to wait for the stream to answer")


def add_server_arguments(p: argparse.ArgumentParser, default: tuple[str, str] | None, *,
                         default_help: tuple[str, str] = ("per node", "per node"),
                         duration: bool = True) -> None:
    """Options of a command that publishes a stream (``default``: its endpoints; ``None``:
    the command's own, described by ``default_help``). ``duration``: add ``--duration`` (a
    command that has its own says no)."""
    pub_help, snapshot_help = default or default_help
    p.add_argument("--pub", default=None,
                   help=f"publisher bind endpoint (default {pub_help})")
    p.add_argument("--snapshot", default=None,
                   help=f"snapshot/request bind endpoint, or 'none' (default {snapshot_help})")
    p.add_argument("--hwm", type=int, default=s.DEFAULT_SNDHWM,
                   help="messages queued per subscriber before dropping for it (the kernel's "
                        "TCP buffers hold more on top: see docs/stream.md)")
    p.add_argument("--heartbeat-s", type=float, default=s.DEFAULT_HEARTBEAT_INTERVAL_S,
                   help="seconds between heartbeats "
                        f"(default {s.DEFAULT_HEARTBEAT_INTERVAL_S:g})")
    if duration:
        p.add_argument("--duration", type=float, default=None, metavar="S",
                       help="stop after S seconds (default: until interrupted)")
    p.add_argument("--curve-secret", type=Path, default=None,
                   help="server secret certificate; enables CURVE")
    p.add_argument("--curve-authorized", type=Path, default=None,
                   help="directory of authorised client public certificates")


def client_curve(args: argparse.Namespace) -> CurveClientKeys | None:
    if (args.curve_secret is None) != (args.curve_server_key is None):
        raise ConfigError("CURVE needs both --curve-secret and --curve-server-key",
                          key="curve", value=None)
    if args.curve_secret is None:
        return None
    return CurveClientKeys(args.curve_secret, args.curve_server_key)


def server_curve(args: argparse.Namespace) -> CurveServerKeys | None:
    if (args.curve_secret is None) != (args.curve_authorized is None):
        raise ConfigError("CURVE needs both --curve-secret and --curve-authorized",
                          key="curve", value=None)
    if args.curve_secret is None:
        return None
    return CurveServerKeys(args.curve_secret, args.curve_authorized)


def open_server(args: argparse.Namespace, pub_default: str, snapshot_default: str
                ) -> StreamServer:
    """The stream server of a publishing command's options."""
    snapshot = args.snapshot or snapshot_default
    return StreamServer(args.pub or pub_default,
                        None if snapshot.lower() == "none" else snapshot, sndhwm=args.hwm,
                        heartbeat_interval_s=args.heartbeat_s, curve=server_curve(args))


def open_client(args: argparse.Namespace, heartbeat_events: bool = False) -> StreamClient:
    """A synchronised client of a subscribing command's options."""
    topics = [t for t in args.topics.split(",") if t]
    snapshot = None if args.snapshot.lower() == "none" else args.snapshot
    client = StreamClient(args.endpoint, snapshot, topics=topics, curve=client_curve(args),
                          heartbeat_events=s.TOPIC_HEARTBEAT in topics and heartbeat_events)
    try:
        client.sync(args.timeout)
    except BaseException:
        client.close()
        raise
    return client


# --- live Foxglove output of a session (survey, fusion) -----------------------------------
FOXGLOVE_HINT = "needs the foxglove extra: pip install 'sectormap[foxglove]'"
DEFAULT_FOXGLOVE_HOST = "127.0.0.1"


def add_foxglove_arguments(p: argparse.ArgumentParser, *, cirs: bool = False) -> None:
    """``--mcap FILE``, ``--force``, ``--foxglove [HOST:]PORT`` (and ``--cir-max-range-m``
    with ``cirs``) of a command that runs a session."""
    p.add_argument("--mcap", type=Path, default=None, metavar="FILE",
                   help="write the map, poses, echoes" + (" and CIRs" if cirs else "") +
                        " to the MCAP file FILE while running, for Foxglove (refused if it "
                        "exists, unless --force; docs/foxglove.md)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --mcap FILE")
    p.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="serve the live map to Foxglove over its WebSocket protocol on "
                        f"HOST:PORT (HOST default {DEFAULT_FOXGLOVE_HOST}; PORT 0: a free one)")
    if cirs:
        p.add_argument("--cir-max-range-m", type=float, default=None, metavar="M",
                       help="with --mcap/--foxglove: CIR taps on /cir, one-way range 0..M "
                            "(default 30)")


def parse_host_port(text: str, *, option: str = "--foxglove") -> tuple[str, int]:
    """``[HOST:]PORT`` (``[::1]:PORT`` for an IPv6 host) → ``(host, port)``; the host
    defaults to :data:`DEFAULT_FOXGLOVE_HOST`."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_FOXGLOVE_HOST
    try:
        n = int(port)
    except ValueError:
        n = -1
    if not host or not 0 <= n <= 65535:
        raise ConfigError(f"{option} must be [HOST:]PORT with PORT 0..65535, got {text!r}",
                          key=option.lstrip("-"), value=text)
    return host, n


def check_foxglove_arguments(args: argparse.Namespace) -> tuple[str, int] | None:
    """Check ``--mcap``/``--foxglove`` before a session starts: the foxglove extra is
    installed (else the :class:`ConfigError` with the install hint), the MCAP file is new
    (or ``--force``), the address parses. Returns the server address (``None``: none)."""
    serve = None if args.foxglove is None else parse_host_port(args.foxglove)
    if args.mcap is None and serve is None:
        return None
    option = "--mcap" if args.mcap is not None else "--foxglove"
    try:
        from sectormap.tools.foxglove.writer import check_new_mcap_path
    except ImportError as exc:
        raise ConfigError(f"{option} {FOXGLOVE_HINT} ({exc})", key=option.lstrip("-"),
                          value=str(args.mcap if args.mcap is not None else args.foxglove)
                          ) from exc
    if args.mcap is not None:
        check_new_mcap_path(args.mcap, overwrite=args.force)
    return serve


def open_live_foxglove(args: argparse.Namespace, serve: tuple[str, int] | None, *,
                       source: str, truth_walls: object = None,
                       metadata: dict | None = None) -> object:
    """The session's :class:`~sectormap.tools.foxglove.live.LiveFoxglove` (``None``
    without ``--mcap`` and ``--foxglove``); ``serve`` from
    :func:`check_foxglove_arguments`. Announces the server on stderr."""
    if args.mcap is None and serve is None:
        return None
    from sectormap.tools.foxglove.live import LiveFoxglove
    live = LiveFoxglove(source=source, mcap=args.mcap, overwrite=args.force, serve=serve,
                        truth_walls=truth_walls, metadata=metadata,
                        cir_max_range_m=getattr(args, "cir_max_range_m", None))
    if live.url is not None:
        sys.stderr.write(f"foxglove WebSocket on {live.url} (Foxglove: Open connection, "
                         "Foxglove WebSocket)\n")
        sys.stderr.flush()
    return live
