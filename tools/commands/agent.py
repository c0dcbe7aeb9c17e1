"""``sectormap agent``: one node agent of the distributed pipeline."""

from __future__ import annotations

import argparse

from sectormap.dsp.detect import warm_up
from sectormap.tools.commands.common import (
    add_server_arguments,
    open_server,
    print_ready,
    stop_on_signals,
)
from sectormap.tools.session.agent import NodeAgent
from sectormap.tools.session.sources import open_source
from sectormap.tools.stream import schema as s

AGENT_SOURCES = ("synthetic", "sim")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="run a node agent (publishes the node's sweeps)",
                       description="Own one node, publish every sweep's echoes and, on a "
                                   "CIRS? request, CIRs. Prints one JSON line with its "
                                   "endpoints when ready.")
    p.add_argument("--node", type=int, required=True, help="node id (1 or 2)")
    p.add_argument("--source", default="synthetic", choices=AGENT_SOURCES,
                   help="synthetic: geometric echoes of the built-in room; sim: the simulated "
                        "node through driver layer and DSP")
    p.add_argument("--sweep-rate-hz", type=float, default=None,
                   help="at most this many sweeps per second (synthetic default 20; sim "
                        "default: back to back)")
    p.add_argument("--scenario", default="paper-room", help="sim: scenario name or file")
    p.add_argument("--pair", type=int, default=0, help="sim: node-pair placement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-sweeps", type=int, default=None)
    add_server_arguments(p, default=None)
    p.set_defaults(func=cmd_agent)


def cmd_agent(args: argparse.Namespace) -> int:
    pub_default, snap_default = s.agent_endpoints(args.node)
    if args.source == "sim":
        warm_up()  # compile the echo detector before sweeping, not on the first sweep
        source = open_source("sim", args.node, scenario=args.scenario, pair=args.pair,
                             seed=args.seed, sweep_rate_hz=args.sweep_rate_hz,
                             radio_thread=True)
    else:
        source = open_source("synthetic", args.node, seed=args.seed,
                             sweep_rate_hz=args.sweep_rate_hz)
    try:
        with stop_on_signals() as stop, open_server(args, pub_default, snap_default) as server:
            agent = NodeAgent(args.node, source, server)
            print_ready(role="agent", node=args.node, pub=server.pub_endpoint,
                        snapshot=server.snapshot_endpoint, publisher=server.publisher_id)
            agent.run(duration_s=args.duration, max_sweeps=args.max_sweeps, stop=stop)
    finally:
        source.close()
    return 0
