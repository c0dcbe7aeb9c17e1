"""``sectormap fusion``: the agents' echoes → the live estimator → the map stream."""

from __future__ import annotations

import argparse
from pathlib import Path

from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.tools.commands.common import (
    add_foxglove_arguments,
    add_server_arguments,
    check_foxglove_arguments,
    open_live_foxglove,
    open_server,
    print_ready,
    stop_on_signals,
)
from sectormap.tools.record.inputs import InputRecorder
from sectormap.tools.session.estimators import (
    DEFAULT_FUSION_ESTIMATOR,
    ESTIMATORS,
    make_estimator,
)
from sectormap.tools.session.fusion import Fusion, connect_agents
from sectormap.tools.session.pipeline import processing_code_sha256
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import CurveClientKeys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fusion", help="run the fusion process (agents -> estimator -> map)",
                       description="Subscribe to every node agent, run the live estimator on "
                                   "each sweep and publish map, poses and echoes. Prints one "
                                   "JSON line with its endpoints when ready.")
    p.add_argument("--agent", action="append", default=None, metavar="PUB[,SNAPSHOT]",
                   help="an agent's endpoints (repeat per agent; default: nodes 1 and 2 on "
                        "their default ports)")
    p.add_argument("--estimator", default=DEFAULT_FUSION_ESTIMATOR, choices=tuple(ESTIMATORS),
                   help="live-robust (live estimator, robust joint method; default), live "
                        "(live estimator, the paper's method), paper or robust (latest sweep "
                        "of each node)")
    p.add_argument("--record", metavar="DIR", type=Path, default=None,
                   help="record every estimator input and map to DIR (must not exist); "
                        "`sectormap replay DIR` reproduces the maps")
    p.add_argument("--no-fsync", action="store_true",
                   help="with --record: do not fsync after every chunk")
    p.add_argument("--no-forward-echoes", action="store_true",
                   help="do not republish the agents' echoes on the map stream")
    p.add_argument("--agent-curve-secret", type=Path, default=None,
                   help="this process's secret certificate for CURVE agents")
    p.add_argument("--agent-curve-server-key", type=Path, default=None,
                   help="the agents' public certificate")
    add_server_arguments(p, default=(s.DEFAULT_MAP_ENDPOINT, s.DEFAULT_MAP_SNAPSHOT_ENDPOINT))
    add_foxglove_arguments(p)
    p.set_defaults(func=cmd_fusion)


def _agent_curve(args: argparse.Namespace) -> CurveClientKeys | None:
    if args.agent_curve_secret is None and args.agent_curve_server_key is None:
        return None
    if args.agent_curve_secret is None or args.agent_curve_server_key is None:
        raise ConfigError("agent CURVE needs --agent-curve-secret and "
                          "--agent-curve-server-key", key="curve", value=None)
    return CurveClientKeys(args.agent_curve_secret, args.agent_curve_server_key)


def cmd_fusion(args: argparse.Namespace) -> int:
    agents = []
    for spec in args.agent or []:
        pub, _, snap = spec.partition(",")
        agents.append((pub, snap or None))
    if not agents:
        agents = [s.agent_endpoints(1), s.agent_endpoints(2)]
    agent_curve = _agent_curve(args)
    serve = check_foxglove_arguments(args)
    radio = RadioConfig()
    estimator = make_estimator(args.estimator, radio=radio)
    inputs = live = None
    failing: str | None = None
    if args.record is not None:
        inputs = InputRecorder(args.record, estimator=args.estimator, radio=radio,
                               durable=not args.no_fsync,
                               extra={"processing_code_sha256": processing_code_sha256()})
    try:
        live = open_live_foxglove(args, serve, source="fusion", metadata={
            "recording": inputs.path if inputs is not None else None,
            "estimator": args.estimator})
        with stop_on_signals() as stop, open_server(args, s.DEFAULT_MAP_ENDPOINT,
                                                    s.DEFAULT_MAP_SNAPSHOT_ENDPOINT) as server:
            clients = connect_agents(agents, curve=agent_curve)
            try:
                fusion = Fusion(clients, server, estimator, inputs=inputs,
                                forward_echoes=not args.no_forward_echoes, on_step=live)
                print_ready(role="fusion", pub=server.pub_endpoint,
                            snapshot=server.snapshot_endpoint, publisher=server.publisher_id,
                            estimator=args.estimator,
                            record=str(inputs.path) if inputs is not None else None,
                            mcap=str(args.mcap) if args.mcap is not None else None,
                            foxglove=live.url if live is not None else None)
                fusion.run(duration_s=args.duration, stop=stop)
            finally:
                for c in clients:
                    c.close()
    except BaseException as exc:
        failing = repr(exc)
        raise
    finally:
        try:
            if live is not None:
                live.close(error=failing)
        finally:
            if inputs is not None:
                inputs.close()
    return 0
