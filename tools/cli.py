"""The ``sectormap`` command: one entry point, one sub-command per program.

Each sub-command lives in its own module under ``sectormap.tools`` and exposes
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``. Modules
are imported lazily by name so a missing optional dependency of one command never breaks
the others.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from importlib.metadata import PackageNotFoundError, version

from sectormap.firmware_iface.errors import SectormapError

log = logging.getLogger("sectormap")

# name -> module under sectormap.tools; each module registers one or more sub-commands
COMMAND_MODULES = (
    "cmd_sim",
    "cmd_bench",
    "cmd_probe",
    "cmd_evaluate",
    "cmd_survey",
    "cmd_stream",
)


def software_version() -> str:
    """The installed sectormap version (``0+unknown`` when run from an uninstalled tree)."""
    try:
        return version("sectormap")
    except PackageNotFoundError:
        return "0+unknown"


def print_json(obj: object) -> None:
    """Print one JSON object on stdout (the ``--json`` output of every command)."""
    sys.stdout.write(json.dumps(obj, indent=None, sort_keys=True, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(o: object) -> object:
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sectormap",
        description="Room mapping and self-positioning with two full-duplex sectorized radios.")
    parser.add_argument("--version", action="version", version=f"sectormap {software_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"sectormap.tools.{name}")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("sectormap.tools."):
                continue  # command not part of this build
            raise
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
        # output piped into a command that stopped reading (e.g. `| head`): not an error
        sys.stderr.close()
        return 0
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
