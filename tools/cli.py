"""The ``sectormap`` command: one entry point, one sub-command per program.

Each sub-command is a module of :mod:`sectormap.tools.commands` with
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from sectormap.firmware_iface.base import SectormapError
from sectormap.tools import software_version
from sectormap.tools.commands import COMMANDS

log = logging.getLogger("sectormap")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sectormap",
        description="Room mapping and self-positioning with two full-duplex sectorized radios.")
    parser.add_argument("--version", action="version", version=f"sectormap {software_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except SectormapError as exc:
        log.debug("command failed", exc_info=True)
        sys.stderr.write(f"sectormap {args.command}: error: {exc}\n")
        return 1
    except BrokenPipeError:
        # output piped into a command that stopped reading (e.g. `| head`): not an error in
        # itself; a command that had decided its result (replay: 3, records differ) says so
        sys.stderr.close()
        return int(getattr(args, "exit_status", 0))
    except OSError as exc:
        log.debug("command failed", exc_info=True)
        where = f" {exc.filename}" if exc.filename else ""
        sys.stderr.write(f"sectormap {args.command}: error:{where}: {exc.strerror or exc}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"sectormap {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
