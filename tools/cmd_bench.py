"""``sectormap bench TARGET``: benchmark programs that print figures and an in-run baseline.

Each target is a module ``sectormap.tools.bench_<target>`` with ``add_arguments(parser)``
and ``run(args) -> dict``; the dict is printed as one JSON object with ``--json`` and as
``key: value`` lines otherwise.
"""

from __future__ import annotations

import argparse
import importlib

BENCH_TARGETS = {
    "sim": "synthesis of one 8-sector sweep by the channel simulator",
    "dsp": "captures -> calibrated CIRs -> echoes, against scipy.signal.correlate",
    "sweep": "sweeps per second of a node against the simulated devices",
    "stream": "map rate and latency through node agents, fusion and a subscriber",
    "record": "sweeps per second the SigMF recorder commits, with and without fsync",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures",
                       description=__doc__)
    targets = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, help_text in BENCH_TARGETS.items():
        try:
            module = importlib.import_module(f"sectormap.tools.bench_{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"sectormap.tools.bench_{name}":
                continue
            raise
        tp = targets.add_parser(name, help=help_text, description=module.__doc__)
        tp.add_argument("--json", action="store_true", help="print one JSON object")
        module.add_arguments(tp)
        tp.set_defaults(func=_runner(module))


def _runner(module):
    def run(args: argparse.Namespace) -> int:
        from .cli import print_json
        result = module.run(args)
        if args.json:
            print_json(result)
        else:
            for key, value in result.items():
                print(f"{key}: {value}")  # noqa: T201 - the command's output
        return 0
    return run
