"""``sectormap agent``: one node agent of the distributed pipeline."""

from __future__ import annotations

import argparse
import math

from sectormap.dsp.detect import warm_up
from sectormap.estimator.types import NodePose
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.commands.common import (
    add_server_arguments,
    open_server,
    print_ready,
    stop_on_signals,
)
from sectormap.tools.session.agent import NodeAgent
from sectormap.tools.session.config import UNKNOWN_HEADING, UNKNOWN_POSE
from sectormap.tools.session.sources import SOURCES, SweepSource, open_source
from sectormap.tools.stream import schema as s


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="run a node agent (publishes the node's sweeps)",
                       description="Own one node, publish every sweep's echoes and, on a "
                                   "CIRS? request, CIRs. Prints one JSON line with its "
                                   "endpoints when ready.")
    p.add_argument("--node", type=int, required=True, help="node id (1 or 2)")
    p.add_argument("--source", default="synthetic", choices=tuple(SOURCES),
                   help="synthetic: geometric echoes of the built-in room; sim: the simulated "
                        "node through driver layer and DSP; node: a real node (--radio, "
                        "--switch, --pose)")
    p.add_argument("--sweep-rate-hz", type=float, default=None,
                   help="at most this many sweeps per second (synthetic default 20; sim "
                        "default: back to back)")
    p.add_argument("--scenario", default="paper-room", help="sim: scenario name or file")
    p.add_argument("--pair", type=int, default=0, help="sim: node-pair placement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--radio", metavar="ARGS", help="node: transceiver args, e.g. usb:serial=A1")
    p.add_argument("--switch", metavar="URL", help="node: switch address, e.g. /dev/ttyUSB0, "
                   "mcl-usb:serial=X, http://HOST, telnet://HOST")
    p.add_argument("--pose", metavar="X,Y[,HEADING]|unknown",
                   help="node: the node's pose in node 1's frame (m, m, deg; no HEADING: 0); "
                        "node 1's HEADING 'unknown': the room's orientation unknown, node 2's "
                        "pose then relative to node 1, or node 2's pose 'unknown' (found by "
                        "the fusion's estimator; node 1's heading must be unknown too)")
    p.add_argument("--headings", metavar="DEG|H1,H2",
                   help="sim: the pair's nodes turned to these headings (room frame, deg; "
                        "give both agents the same); the node's pose is then in node 1's own "
                        "frame, node 1's heading unknown to the fusion's estimator")
    p.add_argument("--relative-pose", choices=(RELATIVE_POSE_UNKNOWN,),
                   help="sim, with --headings: node 2's pose unknown to the fusion's "
                        "estimator too (found); give both agents the same (node 1's agent "
                        "ignores it). 'guess' is not offered: a guess does not travel on the "
                        "echoes stream")
    p.add_argument("--known-headings", action="store_true",
                   help="sim, with --headings: the node's true pose (headings as if measured) "
                        "instead")
    p.add_argument("--max-sweeps", type=int, default=None)
    add_server_arguments(p, default=None)
    p.set_defaults(func=cmd_agent)


RELATIVE_POSE_UNKNOWN = "unknown"  # --relative-pose: node 2's pose unknown to the fusion


def _pose(node_id: int, text: str | None) -> NodePose:
    """``X,Y[,HEADING]`` (m, m, deg; no heading: 0); node 1's HEADING ``unknown``: the
    room's orientation unknown (the fusion's estimator finds it); node 2's ``unknown``:
    its whole pose unknown (all None, found by the fusion's estimator)."""
    if (text or "").strip() == UNKNOWN_POSE:
        if node_id == 1:
            raise ConfigError(f"--pose {text!r}: node 1's pose can never be unknown (the map "
                              f"is in its frame); give 0,0,{UNKNOWN_HEADING} for an unknown "
                              f"room orientation", key="--pose", value=text)
        return NodePose(node_id, None, None, None)
    try:
        parts = [v.strip() for v in (text or "").split(",")]
        if len(parts) not in (2, 3):
            raise ValueError(text)
        heading = None if len(parts) == 3 and parts[2] == UNKNOWN_HEADING else \
            float(parts[2]) if len(parts) == 3 else 0.0
        x, y = float(parts[0]), float(parts[1])
    except ValueError as exc:
        raise ConfigError(f"--pose must be X,Y[,HEADING] in m, m, deg (HEADING "
                          f"'{UNKNOWN_HEADING}' for node 1); got {text!r}",
                          key="--pose", value=text) from exc
    if heading is None and node_id != 1:
        raise ConfigError(f"--pose {text!r}: only node 1's heading may be unknown (the "
                          f"room's orientation); give node {node_id}'s heading relative to "
                          f"node 1", key="--pose", value=text)
    return NodePose(node_id, x, y, heading)


def _headings(text: str | None) -> tuple[float, float] | None:
    """``--headings H1,H2`` or ``DEG`` (both): the simulated pair turned (room frame)."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
        if len(values) not in (1, 2) or not all(math.isfinite(v) for v in values):
            raise ValueError(text)
    except ValueError as exc:
        raise ConfigError(f"--headings must be DEG or H1,H2 (node 1's, node 2's heading in "
                          f"the room frame, deg; both agents of a pair get the same), got "
                          f"{text!r}", key="--headings", value=text) from exc
    return (values[0], values[-1])


def _open(args: argparse.Namespace) -> SweepSource:
    if args.headings is not None and args.source != "sim":
        raise ConfigError("--headings turns the simulated pair (--source sim)",
                          key="--headings", value=args.headings)
    if args.relative_pose is not None and (args.headings is None or args.known_headings):
        raise ConfigError("--relative-pose hides the simulated pair's relative pose: it needs "
                          "--source sim --headings (node 1's heading unknown too) and not "
                          "--known-headings (a real node 2: --pose unknown)",
                          key="--relative-pose", value=args.relative_pose)
    if args.source == "synthetic":
        return open_source("synthetic", args.node, seed=args.seed,
                           sweep_rate_hz=args.sweep_rate_hz)
    if args.source == "node" and not (args.radio and args.switch):
        raise ConfigError("--source node needs --radio ARGS and --switch URL",
                          key="--radio", value=args.radio)
    warm_up()  # compile the echo detector before sweeping, not on the first sweep
    if args.source == "sim":
        return open_source("sim", args.node, scenario=args.scenario, pair=args.pair,
                           seed=args.seed, sweep_rate_hz=args.sweep_rate_hz,
                           radio_thread=True, headings_deg=_headings(args.headings),
                           known_headings=args.known_headings,
                           relative_pose=args.relative_pose)
    return open_source("node", args.node, radio_args=args.radio, switch=args.switch,
                       pose=_pose(args.node, args.pose), sweep_rate_hz=args.sweep_rate_hz,
                       radio_thread=True)


def cmd_agent(args: argparse.Namespace) -> int:
    pub_default, snap_default = s.agent_endpoints(args.node)
    source = _open(args)
    try:
        with stop_on_signals() as stop, open_server(args, pub_default, snap_default) as server:
            agent = NodeAgent(args.node, source, server)
            print_ready(role="agent", node=args.node, pub=server.pub_endpoint,
                        snapshot=server.snapshot_endpoint, publisher=server.publisher_id)
            agent.run(duration_s=args.duration, max_sweeps=args.max_sweeps, stop=stop)
    finally:
        source.close()
    return 0
