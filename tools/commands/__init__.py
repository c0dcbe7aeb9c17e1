"""The sub-commands of ``sectormap``: one module per command (or per family of the same
object), each with ``register(subparsers)`` adding its parser and ``func(args) -> int``.
They parse arguments and print; the work is in :mod:`sectormap.tools.session`,
:mod:`~sectormap.tools.record`, :mod:`~sectormap.tools.stream` and the stages below."""

from __future__ import annotations

from types import ModuleType

from sectormap.tools.commands import (
    agent,
    bench,
    calibrate,
    evaluate,
    export,
    foxglove,
    fusion,
    info,
    keys,
    listen,
    probe,
    replay,
    sim,
    survey,
    view,
)

# in the order `sectormap --help` lists them
COMMANDS: tuple[ModuleType, ...] = (survey, replay, info, export, calibrate, probe, sim, evaluate,
                                    listen, view, foxglove, keys, agent, fusion, bench)
