"""Live map streaming commands: ``listen``, ``view``, ``keys``, ``agent``, ``fusion``.

``agent`` runs one node agent (publishes echoes per sweep, CIRs on request); ``fusion``
subscribes to the agents, runs the live estimator and publishes the map; ``listen`` prints
what a stream carries; ``view`` draws the live map; ``keys`` creates CURVE key pairs.
Every socket binds to 127.0.0.1 unless an endpoint says otherwise. The schema is in
``docs/stream.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from sectormap.firmware_iface.errors import ConfigError, StreamError

from . import stream as s

if TYPE_CHECKING:
    from .stream_net import StreamEvent


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("listen", help="print the updates of a map stream",
                       description="Subscribe to a stream (snapshot first, then sequenced "
                                   "updates) and print every update, gap, restart and "
                                   "missing heartbeat.")
    _client_args(p)
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--count", type=int, default=None, help="stop after N updates")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds")
    p.set_defaults(func=cmd_listen)

    p = sub.add_parser("view", help="draw the live map of a stream",
                       description="Live matplotlib map: room rectangle with wall σ, node "
                                   "poses, sector rays coloured by echo strength, and the "
                                   "error against ground truth when the source is simulated.")
    _client_args(p)
    p.add_argument("--save", type=Path, default=None, metavar="FILE.png|FILE.gif",
                   help="write the map to a file instead of opening a window (headless)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S",
                   help="with --save: seconds of stream to draw (a .gif gets one frame per "
                        "--frame-interval)")
    p.add_argument("--frame-interval", type=float, default=0.5, metavar="S",
                   help="seconds between drawn frames")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("keys", help="create CURVE key pairs for the map stream",
                       description="Create NAME.key (public) and NAME.key_secret in DIR for "
                                   "each NAME. Give servers the clients' .key files in their "
                                   "authorised directory; give clients the server's .key.")
    p.add_argument("directory", type=Path)
    p.add_argument("names", nargs="+", metavar="NAME")
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("agent", help="run a node agent (publishes the node's sweeps)",
                       description="Own one node, publish every sweep's echoes and, on a "
                                   "CIRS? request, CIRs. Prints one JSON line with its "
                                   "endpoints when ready.")
    p.add_argument("--node", type=int, required=True, help="node id (1 or 2)")
    p.add_argument("--source", default="synthetic", choices=("synthetic", "sim"),
                   help="synthetic: geometric echoes of the built-in room; sim: the simulated "
                        "node through driver layer and DSP")
    p.add_argument("--sweep-rate-hz", type=float, default=None,
                   help="at most this many sweeps per second (synthetic default 20; sim "
                        "default: back to back)")
    p.add_argument("--scenario", default="paper-room", help="sim: scenario name or file")
    p.add_argument("--pair", type=int, default=0, help="sim: node-pair placement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-sweeps", type=int, default=None)
    _server_args(p, default=None)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("fusion", help="run the fusion process (agents -> estimator -> map)",
                       description="Subscribe to every node agent, run the live estimator on "
                                   "each sweep and publish map, poses and echoes. Prints one "
                                   "JSON line with its endpoints when ready.")
    p.add_argument("--agent", action="append", default=None, metavar="PUB[,SNAPSHOT]",
                   help="an agent's endpoints (repeat per agent; default: nodes 1 and 2 on "
                        "their default ports)")
    p.add_argument("--estimator", default="auto",
                   help="auto (live if installed, else paper), live (live estimator, paper "
                        "method), live-robust (live estimator, robust method: ~17 ms an "
                        "update), paper or robust (latest sweep of each node)")
    p.add_argument("--no-forward-echoes", action="store_true",
                   help="do not republish the agents' echoes on the map stream")
    p.add_argument("--agent-curve-secret", type=Path, default=None,
                   help="this process's secret certificate for CURVE agents")
    p.add_argument("--agent-curve-server-key", type=Path, default=None,
                   help="the agents' public certificate")
    _server_args(p, default=(s.DEFAULT_MAP_ENDPOINT, s.DEFAULT_MAP_SNAPSHOT_ENDPOINT))
    p.set_defaults(func=cmd_fusion)


def _client_args(p: argparse.ArgumentParser) -> None:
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


def _server_args(p: argparse.ArgumentParser, default: tuple[str, str] | None) -> None:
    p.add_argument("--pub", default=None,
                   help="publisher bind endpoint" + (f" (default {default[0]})" if default
                                                     else " (default per node)"))
    p.add_argument("--snapshot", default=None,
                   help="snapshot/request bind endpoint, or 'none'")
    p.add_argument("--hwm", type=int, default=s.DEFAULT_SNDHWM,
                   help="messages queued per subscriber before dropping for it")
    p.add_argument("--heartbeat-s", type=float, default=s.DEFAULT_HEARTBEAT_INTERVAL_S)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until interrupted)")
    p.add_argument("--curve-secret", type=Path, default=None,
                   help="server secret certificate; enables CURVE")
    p.add_argument("--curve-authorized", type=Path, default=None,
                   help="directory of authorised client public certificates")


def _client_curve(args: argparse.Namespace):
    from .stream_net import CurveClientKeys
    if (args.curve_secret is None) != (args.curve_server_key is None):
        raise ConfigError("CURVE needs both --curve-secret and --curve-server-key",
                          key="curve", value=None)
    if args.curve_secret is None:
        return None
    return CurveClientKeys(args.curve_secret, args.curve_server_key)


def _server_curve(args: argparse.Namespace):
    from .stream_net import CurveServerKeys
    if (args.curve_secret is None) != (args.curve_authorized is None):
        raise ConfigError("CURVE needs both --curve-secret and --curve-authorized",
                          key="curve", value=None)
    if args.curve_secret is None:
        return None
    return CurveServerKeys(args.curve_secret, args.curve_authorized)


def _open_client(args: argparse.Namespace, heartbeat_events: bool = False):
    from .stream_net import StreamClient
    topics = [t for t in args.topics.split(",") if t]
    snapshot = None if args.snapshot.lower() == "none" else args.snapshot
    client = StreamClient(args.endpoint, snapshot, topics=topics, curve=_client_curve(args),
                          heartbeat_events=s.TOPIC_HEARTBEAT in topics and heartbeat_events)
    try:
        client.sync(args.timeout)
    except BaseException:
        client.close()
        raise
    return client


@contextlib.contextmanager
def _stop_on_signals():
    """Yield a callable that turns true on SIGTERM or SIGINT; restore the handlers after."""
    state = {"stop": False}

    def handler(signum, frame):
        state["stop"] = True
    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield lambda: state["stop"]
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _ready(**fields) -> None:
    print(json.dumps({"event": "ready", **fields}), flush=True)  # noqa: T201 - output


# --- listen ----------------------------------------------------------------------------------
def event_record(ev: StreamEvent, now_wall_s: float | None = None) -> dict:
    """The JSON-lines record ``sectormap listen --json`` prints for one event."""
    if ev.message is None:
        return {"event": ev.kind, **ev.detail}
    m = ev.message
    rec = {"event": ev.kind, "topic": m.topic, "key": m.key, "seq": m.seq,
           "publisher": m.publisher, "t_wall_s": m.t_wall_s,
           "frames": {n: {"dtype": a.dtype.str, "shape": list(a.shape)}
                      for n, a in m.arrays.items()}}
    if m.topic in (s.TOPIC_MAP, s.TOPIC_POSES, s.TOPIC_HEARTBEAT):
        rec["body"] = m.body
    else:
        rec["body"] = {k: v for k, v in m.body.items() if k in ("node_id", "sweep_id",
                                                                "sweep_end_wall_s", "pose")}
    src = m.body.get("source_wall_s")
    if m.topic == s.TOPIC_MAP and isinstance(src, float) and now_wall_s is not None:
        rec["latency_ms"] = round((now_wall_s - src) * 1e3, 3)
    return rec


def _event_line(ev: StreamEvent) -> str:
    if ev.message is None:
        return f"{ev.kind}: " + ", ".join(f"{k}={v}" for k, v in ev.detail.items())
    m = ev.message
    head = f"{ev.kind} {m.topic}{'/' + m.key if m.key else ''} #{m.seq}"
    try:
        if m.topic == s.TOPIC_MAP:
            r = s.room_map_from_message(m)
            walls = " ".join(f"{n}={w:.2f}±{sd:.2f}" for n, w, sd in
                             zip(s.WALLS, r.walls_m, r.sigma_m, strict=True))
            return f"{head} {walls} m  {r.width_m:.2f} x {r.length_m:.2f} m ({r.method})"
        if m.topic == s.TOPIC_ECHOES:
            f = s.echo_frame_from_message(m)
            return f"{head} node {f.node_id} sweep {f.sweep_id}: " + " ".join(
                f"s{se.sector}:{len(se.echoes)}" for se in f.sectors)
        if m.topic == s.TOPIC_POSES:
            return head + " " + " ".join(f"node{p.node_id}=({p.x_m:.2f},{p.y_m:.2f})"
                                         for p in s.poses_from_message(m))
        if m.topic == s.TOPIC_HEARTBEAT:
            last, _ = s.heartbeat_fields(m)
            groups = m.body.get("counters", {})
            extra = "; ".join(f"{g}: " + " ".join(f"{k}={v}" for k, v in sorted(c.items()))
                              for g, c in groups.items() if g != "stream" and isinstance(c, dict))
            return (f"{head} last " + " ".join(f"{t}={n}" for t, n in last.items())
                    + (f"; {extra}" if extra else ""))
        if m.topic == s.TOPIC_CIRS:
            c = s.cir_from_message(m)
            return f"{head} node {c.node_id} sweep {c.sweep_id} taps {list(c.taps.shape)}"
    except StreamError as exc:
        return f"{head} (malformed body: {exc})"
    return head


def cmd_listen(args: argparse.Namespace) -> int:
    with _stop_on_signals() as stop:
        return _listen(args, stop)


def _listen(args: argparse.Namespace, stop: Callable[[], bool]) -> int:
    client = _open_client(args, heartbeat_events=True)
    t_end = time.monotonic() + args.duration if args.duration is not None else None
    n = 0
    try:
        while not stop():
            left = 0.5 if t_end is None else min(0.5, t_end - time.monotonic())
            if left <= 0:
                break
            ev = client.recv(left)
            if ev is None:
                continue
            if args.json:
                print(json.dumps(event_record(ev, time.time()), default=str))  # noqa: T201
            else:
                print(_event_line(ev))  # noqa: T201
            sys.stdout.flush()
            if ev.kind in ("update", "snapshot"):
                n += 1
                if args.count is not None and n >= args.count:
                    break
    finally:
        client.close()
    return 0


# --- view ------------------------------------------------------------------------------------
def cmd_view(args: argparse.Namespace) -> int:
    from . import stream_view
    if args.save is not None:
        suffix = args.save.suffix.lower()
        if suffix not in (".png", ".gif"):
            raise ConfigError(f"--save needs a .png or .gif file, got {args.save}",
                              key="save", value=str(args.save))
        import matplotlib
        matplotlib.use("Agg")
    client = _open_client(args)
    try:
        with _stop_on_signals() as stop:
            return stream_view.run_view(client, save=args.save, duration_s=args.duration,
                                        frame_interval_s=args.frame_interval, stop=stop)
    finally:
        client.close()


# --- keys ------------------------------------------------------------------------------------
def cmd_keys(args: argparse.Namespace) -> int:
    from .stream_net import create_key_pair
    for name in args.names:
        pub, sec = create_key_pair(args.directory, name)
        print(f"{name}: public {pub}  secret {sec}")  # noqa: T201 - the command's output
    return 0


# --- agent and fusion ------------------------------------------------------------------------
def cmd_agent(args: argparse.Namespace) -> int:
    from sectormap.dsp.detect import warm_up

    from .stream_net import StreamServer
    from .stream_nodes import NodeAgent, make_sweep_source
    pub_default, snap_default = s.agent_endpoints(args.node)
    snapshot = args.snapshot or snap_default
    warm_up()  # compile the echo detector before sweeping, not on the first sweep
    source = make_sweep_source(args.source, args.node, seed=args.seed,
                               sweep_rate_hz=args.sweep_rate_hz, scenario=args.scenario,
                               pair=args.pair)
    with _stop_on_signals() as stop, StreamServer(args.pub or pub_default,
                      None if snapshot.lower() == "none" else snapshot, sndhwm=args.hwm,
                      heartbeat_interval_s=args.heartbeat_s,
                      curve=_server_curve(args)) as server:
        agent = NodeAgent(args.node, source, server)
        _ready(role="agent", node=args.node, pub=server.pub_endpoint,
               snapshot=server.snapshot_endpoint, publisher=server.publisher_id)
        agent.run(duration_s=args.duration, max_sweeps=args.max_sweeps, stop=stop)
    return 0


def cmd_fusion(args: argparse.Namespace) -> int:
    from .stream_net import CurveClientKeys, StreamServer
    from .stream_nodes import Fusion, connect_agents, make_estimator
    agents = []
    for spec in args.agent or []:
        pub, _, snap = spec.partition(",")
        agents.append((pub, snap or None))
    if not agents:
        agents = [s.agent_endpoints(1), s.agent_endpoints(2)]
    agent_curve = None
    if args.agent_curve_secret is not None or args.agent_curve_server_key is not None:
        if args.agent_curve_secret is None or args.agent_curve_server_key is None:
            raise ConfigError("agent CURVE needs --agent-curve-secret and "
                              "--agent-curve-server-key", key="curve", value=None)
        agent_curve = CurveClientKeys(args.agent_curve_secret, args.agent_curve_server_key)
    estimator = make_estimator(args.estimator)
    snapshot = args.snapshot or s.DEFAULT_MAP_SNAPSHOT_ENDPOINT
    with _stop_on_signals() as stop, StreamServer(args.pub or s.DEFAULT_MAP_ENDPOINT,
                      None if snapshot.lower() == "none" else snapshot, sndhwm=args.hwm,
                      heartbeat_interval_s=args.heartbeat_s,
                      curve=_server_curve(args)) as server:
        clients = connect_agents(agents, curve=agent_curve)
        try:
            fusion = Fusion(clients, server, estimator,
                            forward_echoes=not args.no_forward_echoes)
            _ready(role="fusion", pub=server.pub_endpoint, snapshot=server.snapshot_endpoint,
                   publisher=server.publisher_id, estimator=type(estimator).__name__)
            fusion.run(duration_s=args.duration, stop=stop)
        finally:
            for c in clients:
                c.close()
    return 0
