"""``sectormap bench TARGET``: benchmark programs that print figures and an in-run baseline.

Each target is a module of :mod:`sectormap.tools.bench` with ``add_arguments(parser)`` and
``run(args) -> dict``; the dict is printed as one JSON object with ``--json`` and as
``key: value`` lines otherwise.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from types import ModuleType

from sectormap.tools.bench import BENCH_TARGETS
from sectormap.tools.commands.common import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures",
                       description=__doc__)
    targets = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, (module, help_text) in BENCH_TARGETS.items():
        tp = targets.add_parser(name, help=help_text, description=module.__doc__)
        tp.add_argument("--json", action="store_true", help="print one JSON object")
        module.add_arguments(tp)
        tp.set_defaults(func=_runner(module))


def _runner(module: ModuleType) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        result = module.run(args)
        if args.json:
            print_json(result)
        else:
            for key, value in result.items():
                print(f"{key}: {value}")  # noqa: T201 - the command's output
        return 0
    return run
