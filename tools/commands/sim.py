"""``sectormap sim``: inspect the simulated radio's channel for a scenario and pair.

Prints the propagation paths of a node and the ground truth; ``--plot FILE.png`` draws the
eight ideal per-sector channel responses laid out like the paper's Figure 2 (each
sub-image sits in the direction its sector points), with the true wall and corner ranges
marked; ``--export-paths FILE.json`` writes the built-in model's paths as a paths file.
"""

from __future__ import annotations

import argparse
import logging
import math

import numpy as np

from sectormap.firmware_iface.base import (
    CORNER_SECTORS,
    N_SECTORS,
    SECTOR_SPACING_DEG,
    SPEED_OF_LIGHT_M_S,
    ConfigError,
    RadioConfig,
)
from sectormap.firmware_iface.sim.channel import ChannelSimulator
from sectormap.firmware_iface.sim.paths import export_paths
from sectormap.firmware_iface.sim.scene import SCENARIO_NAMES, load_scene
from sectormap.tools.commands.common import print_json

log = logging.getLogger(__name__)
PLOT_MAX_RANGE_M = 15.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="inspect the simulated channel of a scenario",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="paper-room",
                   help=f"shipped scenario ({', '.join(SCENARIO_NAMES)}) or a scene/paths file")
    p.add_argument("--pair", type=int, default=0, help="pair placement index (default 0)")
    p.add_argument("--node", type=int, choices=(1, 2), default=1, help="node of the pair")
    p.add_argument("--plot", metavar="FILE.png", help="draw the per-sector CIRs (Figure 2 layout)")
    p.add_argument("--plot-antennas", metavar="FILE.png",
                   help="draw the sector and TX antenna patterns (azimuth and elevation)")
    p.add_argument("--export-paths", metavar="FILE.json",
                   help="write the built-in model's paths of this pair as a paths file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def expected_ranges_m(truth) -> dict[int, list[tuple[str, float]]]:
    """Per sector, the (label, range in m) of the wall or corner its boresight faces,
    for the node's heading (room frame: right wall at 0°, top 90°, left 180°, bottom 270°)."""
    left, right, bottom, top = truth.wall_distances_m
    targets = [("right", right), ("top-right", math.hypot(right, top)), ("top", top),
               ("top-left", math.hypot(left, top)), ("left", left),
               ("bottom-left", math.hypot(left, bottom)), ("bottom", bottom),
               ("bottom-right", math.hypot(right, bottom))]
    out = {}
    for k in range(N_SECTORS):
        azimuth = truth.placement.heading_deg + k * SECTOR_SPACING_DEG
        out[k] = [targets[round(azimuth / SECTOR_SPACING_DEG) % N_SECTORS]]
    return out


def _db(amplitude: complex) -> float | None:
    """20 log10 |amplitude|, or None for a zero amplitude."""
    magnitude = abs(amplitude)
    return 20 * math.log10(magnitude) if magnitude > 0 else None


def run(args: argparse.Namespace) -> int:
    if args.pair < 0:
        raise ConfigError(f"--pair must be >= 0, got {args.pair}", key="pair", value=args.pair)
    scene = load_scene(args.scenario)
    radio = RadioConfig()
    sim = ChannelSimulator(scene, radio, pair=args.pair, node=args.node)
    truth = sim.truth
    if args.export_paths:
        export_paths(scene, [args.pair], radio.carrier_hz, args.export_paths)
        log.info("wrote %s", args.export_paths)
    if args.plot:
        plot_sector_cirs(sim, args.plot)
    if args.plot_antennas:
        plot_antenna_patterns(sim, args.plot_antennas)
    if args.json:
        print_json({
            "scenario": scene.name, "pair": args.pair, "node": args.node,
            "placement": vars(truth.placement), "walls_node1_m": truth.walls_node1_m,
            "wall_distances_m": truth.wall_distances_m, "room_size_m": truth.room_size_m,
            "poses": truth.poses,
            "paths": [{"range_m": p.delay_s * SPEED_OF_LIGHT_M_S / 2, "delay_s": p.delay_s,
                       "power_db": _db(p.gain), "azimuth_deg": p.azimuth_deg,
                       "elevation_deg": p.elevation_deg, "order": p.order, "kind": p.kind,
                       "label": p.label} for p in sim.paths]})
        return 0
    pl = truth.placement
    print(f"{scene.name}: pair {args.pair}, node {args.node} at x={pl.x_m:.2f} m "  # noqa: T201
          f"y={pl.y_m:.2f} m z={pl.z_m:.2f} m heading {pl.heading_deg:.1f} deg")
    print("wall distances (left, right, bottom, top): "  # noqa: T201
          + ", ".join(f"{d:.3f} m" for d in truth.wall_distances_m))
    print(f"{'range m':>8} {'gain dB':>8} {'az deg':>7} {'el deg':>7} {'ord':>3}  kind / surfaces")  # noqa: T201
    for p in sim.paths:
        gain_db = _db(p.gain)
        gain_text = f"{gain_db:8.1f}" if gain_db is not None else f"{'-inf':>8}"
        print(f"{p.delay_s * SPEED_OF_LIGHT_M_S / 2:8.3f} {gain_text} "  # noqa: T201
              f"{p.azimuth_deg:7.1f} {p.elevation_deg:7.1f} {p.order:3d}  {p.kind:12s} {p.label}")
    if args.plot:
        print(f"wrote {args.plot}")  # noqa: T201
    return 0


def figure2_cell(sector: int) -> tuple[int, int]:
    """(row, column) of a sector's sub-image in a 3 x 3 grid: the sector's direction."""
    az = math.radians(sector * SECTOR_SPACING_DEG)
    return 1 - round(math.sin(az)), 1 + round(math.cos(az))


def plot_sector_cirs(sim: ChannelSimulator, path: str) -> None:
    """Draw the 8 ideal per-sector CIRs in the paper's Figure 2 layout to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fs = sim.radio.sample_rate_hz
    n_taps = min(sim.radio.sequence_length, int(2 * PLOT_MAX_RANGE_M / SPEED_OF_LIGHT_M_S * fs) + 1)
    # 8x FFT upsampling of the band-limited response to show the true peak shapes
    up = 8
    n = sim.radio.sequence_length
    range_m = np.arange(n * up) / (fs * up) * SPEED_OF_LIGHT_M_S / 2
    keep = range_m <= PLOT_MAX_RANGE_M
    expected = expected_ranges_m(sim.truth)
    fig, axes = plt.subplots(3, 3, figsize=(12, 9), sharex=True, sharey=True)
    floor_ceiling = [r for label, r in sim.path_delays_m(("floor", "ceiling"))]
    for k in range(N_SECTORS):
        row, col = figure2_cell(k)
        ax = axes[row][col]
        spectrum = np.fft.fft(sim.ideal_cir(k, n))
        padded = np.zeros(n * up, complex)
        half = n // 2
        padded[:half] = spectrum[:half]
        padded[-half:] = spectrum[-half:]
        cir = np.fft.ifft(padded) * up
        power_db = 20 * np.log10(np.abs(cir[keep]) + 1e-15)
        ax.plot(range_m[keep], power_db, lw=1.0, color="C0")
        ax.plot(np.arange(n_taps) / fs * SPEED_OF_LIGHT_M_S / 2,
                20 * np.log10(np.abs(sim.ideal_cir(k, n_taps)) + 1e-15), ".", ms=3, color="C0",
                alpha=0.6)
        for label, r in expected[k]:
            ax.axvline(r, color="C3" if k in CORNER_SECTORS else "C2", ls="--", lw=1.2,
                       label=f"{label} {r:.2f} m")
        for r in floor_ceiling:
            ax.axvline(r, color="0.6", ls=":", lw=1.0)
        ax.set_title(f"sector {k} ({k * SECTOR_SPACING_DEG:.0f}°)", fontsize=10)
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
        ax.set_ylim(-130, -40)
    centre = axes[1][1]
    centre.axis("off")
    pl, t = sim.truth.placement, sim.truth
    centre.text(0.5, 0.5, f"{sim.scene.name}\npair {sim.pair_index}, node {sim.node_id}\n"
                f"x = {pl.x_m:.2f} m, y = {pl.y_m:.2f} m\n"
                f"walls L/R/B/T:\n" + " / ".join(f"{d:.2f}" for d in t.wall_distances_m) + " m\n"
                "dashed: true wall (green) / corner (red)\ndotted: floor, ceiling",
                ha="center", va="center", fontsize=10, transform=centre.transAxes)
    for ax in axes[2]:
        ax.set_xlabel("range c·τ/2 (m)")
    for row in axes:
        row[0].set_ylabel("|h|² (dB)")
    fig.suptitle("Self-to-self CIR per sector (ideal, 100 MHz band-limited)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_antenna_patterns(sim: ChannelSimulator, path: str) -> None:
    """Draw the eight sector patterns in azimuth (polar, dBi) and the sector and TX
    elevation patterns to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    az = np.arange(-180.0, 180.0, 0.25)
    el = np.arange(-90.0, 90.25, 0.25)
    gains = sim.sectors.all_gains_dbi(az, np.zeros_like(az))
    fig = plt.figure(figsize=(12, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="polar")
    floor_dbi = sim.sectors.peak_gain_dbi + sim.sectors.sidelobe_db - 5
    for k in range(N_SECTORS):
        ax.plot(np.radians(az), gains[k] - floor_dbi, lw=1.2, label=f"sector {k}")
    ax.plot(np.radians(az), gains.max(axis=0) - floor_dbi, "k:", lw=1.0, label="best sector")
    ticks = np.arange(floor_dbi + 5, sim.sectors.peak_gain_dbi + 1, 5.0)
    ax.set_rticks(ticks - floor_dbi)
    ax.set_yticklabels([f"{t:.0f}" for t in ticks], fontsize=8)
    ax.set_title("Sector gain vs azimuth (dBi, node frame)", fontsize=10)
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.25, -0.12))
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.plot(el, sim.sectors.gain_dbi(0, 0.0, el), label="sector, at boresight azimuth")
    ax2.plot(el, sim.tx_antenna.gain_dbi(el), label="TX omni (any azimuth)")
    ax2.axvline(-90, color="0.5", ls=":")
    ax2.axvline(90, color="0.5", ls=":")
    ax2.text(-88, sim.sectors.peak_gain_dbi - 2, "floor", fontsize=8)
    ax2.text(75, sim.sectors.peak_gain_dbi - 2, "ceiling", fontsize=8)
    ax2.set_xlabel("elevation above the horizon (deg)")
    ax2.set_ylabel("gain (dBi)")
    ax2.set_title("Elevation patterns", fontsize=10)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
