"""``sectormap evaluate``: simulator → echoes → estimator over many node pairs, with the
paper's statistics (relative room-dimension error p50/p85, node-to-wall error
p70/p75/p95/max), the errors of walls 0.3–0.7 m from their node, the wall errors of
unflagged and flagged maps, and optional CDF plots like the paper's Figs. 5 and 6.

By default the live chain runs: simulated ADC dwells → DSP → estimator (--chain full)."""

from __future__ import annotations

import argparse
import json
import math
import textwrap
from pathlib import Path

import numpy as np

from sectormap.estimator.evaluate import (
    CHAINS,
    DEFAULT_CHAIN,
    DETECTORS,
    EXTRA_SCENARIOS,
    METHODS,
    RELATIVE_POSE_MODES,
    RTT_BINNINGS,
    SEED_SETS,
    near_wall_errors,
    run_evaluation,
    stderr_progress,
)
from sectormap.estimator.types import MapQuality
from sectormap.firmware_iface.base import RadioConfig
from sectormap.firmware_iface.sim.scene import SCENARIO_NAMES
from sectormap.tools.commands.common import print_json

_EPILOG = "\n".join([
    textwrap.fill("scenarios: " + ", ".join(SCENARIO_NAMES + EXTRA_SCENARIOS)
                  + " (or --paths FILE for externally ray-traced paths)", 86,
                  subsequent_indent="  ", break_on_hyphens=False),
    "",
    "seeds: pair i of a run with --seed K uses seed K + i for its noise and, with",
    "  random-furnished, for its room. Seed sets keep tuning and reporting apart:",
    *(f"  --seed-set {name}: seeds {r.start}..{r.stop - 1}" for name, r in SEED_SETS.items()),
    "  Choose parameters on the tune set only; run the heldout set once, to report.",
    "",
    "JSON: wall_error_m (all walls), near_wall_error_m (walls 0.3-0.7 m from their node),",
    "  unflagged_wall_error_m / flagged_wall_error_m (maps without / with a MapQuality",
    "  flag; no unflagged wall may be off by more than 1.5 m), sigma_coverage, and for",
    "  random-furnished by_placement (errors per pair-placement rule); with",
    "  --relative-pose, node2_pose_error (node 2's position / heading errors, all pairs,",
    "  pairs not flagged RELATIVE_POSE_AMBIGUOUS, the candidate nearest the truth).",
])


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="evaluate an estimator over simulated node pairs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=_EPILOG)
    p.add_argument("--scenario", default="paper-room",
                   help="shipped scenario, random-rooms, random-furnished, empty-room, or a "
                        "scene file (default: paper-room)")
    p.add_argument("--pairs", type=int, default=200, help="node pairs to evaluate (default 200)")
    p.add_argument("--method", choices=METHODS, default="robust",
                   help="estimator (default: robust)")
    p.add_argument("--rtt-binning", choices=RTT_BINNINGS, default="none",
                   help="'floor': bin path delays down into 1/B taps, as the paper's ray "
                        "tracer did (default: none, band-limited receiver)")
    p.add_argument("--chain", choices=CHAINS, default=None,
                   help=f"'full': simulated ADC dwells through the DSP, what a survey runs "
                        f"(default: {DEFAULT_CHAIN}, or cir with --rtt-binning floor); "
                        "'cir': simulator CIR + post-correlation noise (fast)")
    p.add_argument("--detector", choices=DETECTORS, default="dsp",
                   help="echo detector for the robust method on the 'cir' chain: the DSP "
                        "package's (default) or the estimator's built-in CLEAN")
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, default=0,
                       help="first seed: pair i uses seed K + i for its noise and, with "
                            "random-furnished, its room (default 0)")
    seeds.add_argument("--seed-set", choices=tuple(SEED_SETS), default=None,
                       help="the first --pairs seeds of a seed set: "
                            + ", ".join(f"{n} {r.start}..{r.stop - 1}"
                                        for n, r in SEED_SETS.items())
                            + " (tune parameters on tune; report held-out figures once)")
    p.add_argument("--joint-leakage", action=argparse.BooleanOptionalAction, default=None,
                   help="full chain: the DSP's joint fit of the leakage with the echoes near "
                        "it (DetectorConfig.joint_leakage, the default; docs/dsp.md, near zero "
                        "delay); --no-joint-leakage fits the leakage and those echoes in turn")
    p.add_argument("--headings", type=_headings, default=None, metavar="random|scene|DEG",
                   help="turn the nodes: 'random' (uniform per node, seeded), DEG (both; "
                        "22.5 puts every wall normal on a sector boundary) or 'scene' (the "
                        "scenario file's per-pair heading_deg); the estimator "
                        "is told only node 2's pose relative to node 1 and finds the "
                        "room's orientation (heading_error_deg in the JSON)")
    p.add_argument("--known-headings", action="store_true",
                   help="with --headings: tell the estimator the true headings (the "
                        "known-heading baseline for the same pairs)")
    p.add_argument("--relative-pose", choices=RELATIVE_POSE_MODES, default=None,
                   help="with --headings: 'unknown' tells the estimator nothing of node 2's "
                        "pose (it is found); 'guess' gives it a coarse guess too (the truth "
                        "with a seeded 0.5 m / 20 deg error), used only to choose among "
                        "candidate poses (node2_position_error_m, node2_heading_error_deg "
                        "in the JSON)")
    p.add_argument("--paths", metavar="FILE", default=None,
                   help="evaluate on an external paths file (sectormap.paths/1)")
    p.add_argument("--periods", type=int, default=None,
                   help="averaged periods M per dwell (default: the radio default)")
    p.add_argument("--plot", metavar="DIR", default=None,
                   help="write CDF plots (Figs. 5 and 6 style) into DIR")
    p.add_argument("--per-pair", metavar="FILE", default=None,
                   help="write per-pair results as JSON lines into FILE")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    p.set_defaults(func=run)


def _headings(text: str) -> str | float:
    """``--headings``: ``random``, ``scene`` or a finite number of degrees."""
    if text in ("random", "scene"):
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be 'random', 'scene' or degrees, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number of degrees, got {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    radio = RadioConfig() if args.periods is None else RadioConfig(periods=args.periods)
    chain = args.chain or ("cir" if args.rtt_binning != "none" else DEFAULT_CHAIN)
    summary, results = run_evaluation(
        args.scenario, args.pairs, args.method, rtt_binning=args.rtt_binning, seed=args.seed,
        seed_set=args.seed_set, paths_file=args.paths, chain=chain, radio=radio,
        detector=args.detector, joint_leakage=args.joint_leakage, headings=args.headings,
        known_headings=args.known_headings, relative_pose=args.relative_pose,
        progress=None if args.quiet else stderr_progress)
    if args.per_pair:
        with open(args.per_pair, "w") as fh:
            for r in results:
                fh.write(json.dumps(_jsonable({
                    "pair": r.pair, "truth_walls_m": r.truth_walls_m, "walls_m": r.walls_m,
                    "sigma_m": r.sigma_m, "rel_dim_error": r.rel_dim_error,
                    "wall_errors_m": r.wall_errors_m,
                    "truth_wall_distances_m": r.truth_wall_distances_m, "quality": r.quality,
                    "error": r.error, "heading_error_deg": r.heading_error_deg,
                    "heading_sigma_deg": r.heading_sigma_deg,
                    "node2_position_error_m": r.node2_position_error_m,
                    "node2_heading_error_deg": r.node2_heading_error_deg,
                    "node2_pose_sigma": r.node2_pose_sigma,
                    "node2_nearest_candidate_error_m": r.node2_nearest_candidate_error_m,
                    **{k: v for k, v in r.extras.items() if k != "notes"}})) + "\n")
    if args.plot:
        summary["plots"] = plot_cdfs(results, summary, Path(args.plot))
    if args.json:
        print_json(_jsonable(summary))
    else:
        _print_table(summary)
    return 0


def _jsonable(obj: object) -> object:
    """Replace inf/NaN (not valid JSON) by strings "inf"/"nan"."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def _print_table(s: dict) -> None:
    rel, wall = s["rel_dim_error"], s["wall_error_m"]
    print(f"method {s['method']}  scenario {s['scenario']}  pairs {s['pairs']}  "  # noqa: T201
          f"rtt_binning {s['rtt_binning']}  chain {s['chain']}  detector {s['detector']}  "
          f"seed {s['seed']}")
    print(f"relative room-dimension error: p50 {100 * rel['p50']:.1f} %  "  # noqa: T201
          f"p85 {100 * rel['p85']:.1f} %   (paper: 7 %, 15 %)")
    print(f"node-to-wall error: p70 {wall['p70']:.2f} m  p75 {wall['p75']:.2f} m  "  # noqa: T201
          f"p95 {wall['p95']:.2f} m  max {wall['max']:.2f} m   (paper: 0.6, 0.7, 1.2, 1.8 m)")
    near, ok = s["near_wall_error_m"], s["unflagged_wall_error_m"]
    print(f"walls {near['range_m'][0]}-{near['range_m'][1]} m from their node: "  # noqa: T201
          f"{near['count']}, error median {near['median']:.2f} m  p95 {near['p95']:.2f} m  "
          f"max {near['max']:.2f} m")
    print(f"unflagged maps {ok['pairs']}: wall error max {ok['max']:.2f} m, "  # noqa: T201
          f"{ok['pairs_over_limit']} maps with a wall off by more than {ok['limit_m']} m")
    print(f"failed pairs {s['failed_pairs']}  flagged pairs {s['flagged_pairs']}  "  # noqa: T201
          f"unobserved walls {s['unobserved_walls']}  elapsed {s['elapsed_s']:.1f} s  "
          f"seeds {s['seeds'][0]}..{s['seeds'][1]} ({s['seed_set']})")
    if "heading_error_deg" in s:
        h = s["heading_error_deg"]
        print(f"heading error: p50 {h['p50']:.2f} deg  p95 {h['p95']:.2f} deg  "  # noqa: T201
              f"max {h['max']:.2f} deg  ({h['flagged_pairs']} pairs flagged "
              f"HEADING_UNCERTAIN; unflagged max {h['unflagged_max']:.2f} deg)")
    if "node2_pose_error" in s:
        n2 = s["node2_pose_error"]
        pos, hd, ok = n2["position_m"], n2["heading_deg"], n2["unflagged"]
        print(f"node 2 pose error: position p50 {pos['p50']:.2f} m  p95 {pos['p95']:.2f} m  "  # noqa: T201
              f"max {pos['max']:.2f} m; heading p50 {hd['p50']:.1f} deg  p95 {hd['p95']:.1f} "
              f"deg  max {hd['max']:.1f} deg  ({n2['ambiguous_pairs']} pairs flagged "
              f"RELATIVE_POSE_AMBIGUOUS; unflagged {ok['pairs']}: position max "
              f"{ok['position_m']['max']:.2f} m)")
    for name in s.get("plots", []):
        print(f"plot: {name}")  # noqa: T201


def plot_cdfs(results: list, summary: dict, out_dir: Path) -> list[str]:
    """Figs. 5 and 6 style CDFs with the paper's reference points; returns the file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = f"{summary['scenario']}-{summary['method']}-{summary['rtt_binning']}"
    if summary.get("seed_set") in SEED_SETS:
        tag += f"-{summary['seed_set']}"
    if summary.get("headings") is not None:  # the nodes turned: say how, and who knew
        tag += f"-headings-{summary['headings']}" + ("-known" if summary.get("known_headings")
                                                     else "")
    files = []

    def cdf(ax, values, label):
        v = np.sort(np.asarray(values, float))
        v = v[np.isfinite(v)]
        n = len(values)
        ax.step(v, np.arange(1, len(v) + 1) / max(n, 1), where="post", label=label)

    def save(name: str, series: list[tuple[list[float], str]], points: tuple, point_label: str,
             xlabel: str, xmax: float, title: str) -> None:
        fig, ax = plt.subplots(figsize=(6, 4))
        for values, label in series:
            cdf(ax, values, label)
        ax.plot(*points, "ko", label=point_label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("CDF")
        ax.set_xlim(0, xmax)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
        ax.set_title(f"{title}\n{tag}, {summary['pairs']} pairs", fontsize=10)
        path = out_dir / f"{name}-{tag}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        files.append(str(path))

    save("fig5", [([100 * r.rel_dim_error[0] for r in results], "horizontal"),
                  ([100 * r.rel_dim_error[1] for r in results], "vertical")],
         ([7, 15], [0.5, 0.85]), "paper: 7 % @ 50 %, 15 % @ 85 %",
         "relative room-dimension error [%]", 40, "room dimensions")
    save("fig6", [([e for r in results for e in r.wall_errors_m], "node-to-wall"),
                  (near_wall_errors(results), "walls 0.3-0.7 m from the node")],
         ([0.6, 0.7, 1.2], [0.70, 0.75, 0.95]),
         "paper: 0.6 m @ 70 %, 0.7 m @ 75 %, 1.2 m @ 95 %",
         "absolute node-to-wall error [m]", 3, "node-to-wall distance")
    found = [r for r in results if r.heading_error_deg is not None]
    if found:
        unflagged = [abs(r.heading_error_deg) for r in found
                     if r.quality >= 0 and not r.quality & MapQuality.HEADING_UNCERTAIN]
        save("heading", [([abs(r.heading_error_deg) for r in found], "node 1, all pairs"),
                         (unflagged, "pairs not flagged HEADING_UNCERTAIN")],
             ([2.0], [0.95]), "target: 2° @ 95 %", "absolute heading error [deg]", 15,
             "heading found")
    return files
