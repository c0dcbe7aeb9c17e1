"""The ``sectormap`` command: one entry point, one sub-command per program.

Each sub-command is a module of :mod:`sectormap.tools.commands` with
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``.

This module imports nothing at its top but the standard library: loading the commands
(numpy, scipy, pyzmq, … — seconds on a busy machine) happens inside :func:`main`, so that a
Ctrl-C at any moment of start-up ends the program with a message and exit status 130, not
a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

log = logging.getLogger("sectormap")
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a Ctrl-C


def build_parser() -> argparse.ArgumentParser:
    """The ``sectormap`` argument parser with every command registered."""
    from sectormap.tools import software_version
    from sectormap.tools.commands import COMMANDS  # the whole stack: see the module doc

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
    """Run one command; returns its exit status (1 for any error it reports)."""
    try:
        from sectormap.firmware_iface.base import SectormapError
        parser = build_parser()
    except KeyboardInterrupt:
        sys.stderr.write("sectormap: interrupted while starting\n")
        return EXIT_INTERRUPTED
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
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
