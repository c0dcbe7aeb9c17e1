"""``sectormap view``: draw the live map of a stream (a window, or a PNG/GIF file)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.commands.common import add_client_arguments, open_client, stop_on_signals
from sectormap.tools.stream import view as stream_view


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="draw the live map of a stream",
                       description="Live matplotlib map: room rectangle with wall σ, node "
                                   "poses, sector rays coloured by echo strength, and the "
                                   "error against ground truth when the source is simulated.")
    add_client_arguments(p)
    p.add_argument("--save", type=Path, default=None, metavar="FILE.png|FILE.gif",
                   help="write the map to a file instead of opening a window (headless)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S",
                   help="with --save: seconds of stream to draw (a .gif gets floor(S / "
                        "--frame-interval) + 1 frames, at 0, 1, 2 … intervals, however slowly "
                        "the host draws)")
    p.add_argument("--frame-interval", type=float, default=0.5, metavar="S",
                   help="seconds between drawn frames")
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:

    if args.save is not None:
        suffix = args.save.suffix.lower()
        if suffix == ".gif":
            stream_view.gif_frame_count(args.duration, args.frame_interval)  # refuses nonsense
        if suffix not in (".png", ".gif"):
            raise ConfigError(f"--save needs a .png or .gif file, got {args.save}",
                              key="save", value=str(args.save))
        import matplotlib
        matplotlib.use("Agg")
    client = open_client(args)
    try:
        with stop_on_signals() as stop:
            return stream_view.run_view(client, save=args.save, duration_s=args.duration,
                                        frame_interval_s=args.frame_interval, stop=stop)
    finally:
        client.close()
