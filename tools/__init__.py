"""The ``sectormap`` programs, shaped like the data flow (``docs/architecture.md``):
``cli`` and ``commands`` (argparse and printing), ``session`` (sources, pipeline,
estimators, agent and fusion), ``record`` (SigMF recordings and derived data), ``stream``
(the ZeroMQ map stream and its viewer) and ``bench`` (the benchmark programs)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version


def software_version() -> str:
    """The installed sectormap version (``0+unknown`` when run from an uninstalled tree)."""
    try:
        return version("sectormap")
    except PackageNotFoundError:
        return "0+unknown"
