"""``sectormap calibrate``: measure a node's calibration and save it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.commands.common import print_json
from sectormap.tools.session import config as sc
from sectormap.tools.session.pipeline import sequence_spec
from sectormap.tools.session.setup import CALIBRATION_SWEEPS, measure_node_calibration
from sectormap.tools.session.sources import SIM_NODE_IDS, open_source


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="measure leakage and system-delay calibration",
                       description="Measure a node's calibration (leakage templates, system "
                       "delay by loopback) and save it as JSON for --calibration.")
    p.add_argument("--out", metavar="FILE", required=True, help="calibration file to write")
    p.add_argument("--node", type=int, default=1, help="node id (default 1)")
    p.add_argument("--radio", metavar="ARGS", help="real transceiver args (default: simulated)")
    p.add_argument("--switch", metavar="URL", help="real switch address (serial path or URL, "
                   "mcl-usb:serial=X, http://HOST, telnet://HOST)")
    p.add_argument("--sim", metavar="SCENARIO", help="simulated scenario (default paper-room)")
    p.add_argument("--pair", type=int, help="simulated node-pair placement")
    p.add_argument("--seed", type=int, help="simulator noise seed")
    p.add_argument("--config", metavar="FILE", help="TOML session file (radio settings)")
    p.add_argument("--sweeps", type=int, default=CALIBRATION_SWEEPS,
                   help=f"calibration sweeps averaged (default {CALIBRATION_SWEEPS})")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Measure one node's calibration and save it (never over an existing file)."""
    out = Path(args.out)
    if out.exists():
        raise ConfigError(f"{out} already exists; not overwriting a calibration", key="--out",
                          value=str(out))
    base = sc.load(args.config) if args.config else sc.SessionConfig()
    config = sc.with_overrides(base, {"sim.pair": args.pair, "sim.seed": args.seed,
                                      **({"sim.scenario": args.sim} if args.sim else {})})
    spec = sequence_spec(config.sequence, config.radio)
    if args.radio:
        if not args.switch:
            raise ConfigError("--radio needs --switch URL", key="--switch", value=None)
        source = open_source("node", args.node, radio_args=args.radio, switch=args.switch,
                             radio=config.radio, spec=spec)
    elif args.node in SIM_NODE_IDS:
        source = open_source("sim", args.node, scenario=config.sim_scenario,
                             pair=config.sim_pair, seed=config.sim_seed, radio=config.radio,
                             spec=spec)
    else:
        raise ConfigError(f"--node must be 1 or 2, got {args.node}", key="--node",
                          value=args.node)
    with source:
        cal = measure_node_calibration(source, spec, sweeps=args.sweeps)
    try:
        with open(out, "x", encoding="utf-8") as fp:
            fp.write(json.dumps(cal.to_dict(), indent=1) + "\n")
    except OSError as exc:
        raise ConfigError(f"cannot write calibration {out}: {exc.strerror or exc}",
                          key="--out", value=str(out)) from exc
    summary = {"path": str(out), "node": args.node, "device": cal.device,
               "system_delay_s": cal.system_delay_s,
               "system_delay_method": cal.system_delay_method,
               "leakage_sectors": [t.sector for t in cal.leakage]}
    if args.json:
        print_json(summary)
    else:
        print(f"calibration of node {args.node} ({cal.device}) saved to {out}: system delay "  # noqa: T201
              f"{cal.system_delay_s * 1e9:.3f} ns ({cal.system_delay_method}), leakage "
              f"templates for sectors {summary['leakage_sectors']}")
    return 0


