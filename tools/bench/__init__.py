"""The benchmark programs of ``sectormap bench TARGET``: one module per target, each with
``add_arguments(parser)`` and ``run(args) -> dict`` (figures and the baseline measured in
the same run). No test helper lives here."""

from __future__ import annotations

from types import ModuleType

from sectormap.tools.bench import dsp, record, sim, stream, sweep

BENCH_TARGETS: dict[str, tuple[ModuleType, str]] = {
    "sim": (sim, "synthesis of one 8-sector sweep by the channel simulator"),
    "dsp": (dsp, "captures -> calibrated CIRs -> echoes, against scipy.signal.correlate"),
    "sweep": (sweep, "sweeps per second of a node against the simulated devices"),
    "stream": (stream, "map rate and latency through node agents, fusion and a subscriber"),
    "record": (record, "sweeps per second the SigMF recorder commits, with and without fsync"),
}
