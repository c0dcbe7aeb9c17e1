"""``sectormap export REC --mcap OUT``: a recording's derived data as MCAP for Foxglove."""

from __future__ import annotations

import argparse
from pathlib import Path

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.commands.common import FOXGLOVE_HINT, print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a recording's derived data (MCAP for Foxglove)",
                       description="Write a recording's derived data (maps, poses, echoes, "
                                   "CIRs) as an MCAP file with Foxglove schemas, every message "
                                   "at its sweep's capture time (docs/foxglove.md).")
    p.add_argument("recording", metavar="REC",
                   help="a survey recording, or a `fusion --record` directory")
    p.add_argument("--mcap", type=Path, required=True, metavar="OUT",
                   help="the MCAP file to write (refused if it exists, unless --force)")
    p.add_argument("--force", action="store_true", help="overwrite OUT")
    p.add_argument("--cir-max-range-m", type=float, default=None, metavar="M",
                   help="CIR taps exported on /cir: one-way range 0..M (default 30)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    try:
        from sectormap.tools.foxglove.export import export_mcap
    except ImportError as exc:
        raise ConfigError(f"export --mcap {FOXGLOVE_HINT} ({exc})", key="mcap",
                          value=str(args.mcap)) from exc
    summary = export_mcap(args.recording, args.mcap, overwrite=args.force,
                          cir_max_range_m=args.cir_max_range_m)
    if args.json:
        print_json(summary)
    else:
        counts = ", ".join(f"{t} {n}" for t, n in summary["messages"].items())
        print(f"{summary['mcap']}: {summary['entries']} entries of {summary['recording']}, "  # noqa: T201
              f"{summary['last_s'] - summary['first_s']:.1f} s of capture time; {counts}")
        for d in summary["damage"]:
            print(f"  damage: {d['path']}: {d['problem']}")  # noqa: T201
    return 0
