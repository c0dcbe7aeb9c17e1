"""``sectormap survey``: a field measurement session on simulated or real nodes.

This module parses the arguments and the session file and prints the result; the session
itself (sources, calibration, processing, estimation, recording, streaming) is
:mod:`sectormap.tools.session`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Callable
from typing import Any

from sectormap.dsp.detect import warm_up
from sectormap.estimator.evaluate import RELATIVE_POSE_MODES, map_errors
from sectormap.estimator.types import WALL_NAMES
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.commands.common import (
    add_foxglove_arguments,
    add_server_arguments,
    check_foxglove_arguments,
    open_live_foxglove,
    open_server,
    print_json,
)
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.files import check_new_recording_path
from sectormap.tools.record.writer import SessionRecorder
from sectormap.tools.session import config as sc
from sectormap.tools.session.pipeline import (
    SessionPipeline,
    StopFlag,
    SweepProcessor,
    format_walls,
    pose_guess_global,
    processing_code_sha256,
    run_session,
    sequence_spec,
    session_estimator,
)
from sectormap.tools.session.publish import MapPublisher
from sectormap.tools.session.setup import (
    SessionNodes,
    is_simulated,
    open_real_nodes,
    open_sim_nodes,
    session_calibrations,
)
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.frames import (
    heading_error_deg,
    relative_pose_error,
    truth_as_named_by,
)
from sectormap.tools.stream.gnuradio import GnuRadioCirPublisher, parse_endpoints

log = logging.getLogger(__name__)

SIM_DEFAULT_SWEEPS = sc.SIM_DEFAULT_SWEEPS


def _status_printer(stream: Any = sys.stderr) -> Callable[[dict], None]:
    tty = hasattr(stream, "isatty") and stream.isatty()

    def show(s: dict) -> None:
        rec = s["recorded_bytes"]
        line = (f"{s['elapsed_s']:6.1f} s  sweeps {sum(s['sweeps'].values()):5d} "
                f"({s['rate']:.1f}/s)  faults " +
                ",".join(f"n{n}:{v}" for n, v in s["faults"].items()) +
                f"  {format_walls(s['map'])}" +
                (f"  rec {rec / 1e6:.1f} MB" if rec is not None else ""))
        if tty:
            stream.write("\r\x1b[2K" + line)
        else:
            stream.write(line + "\n")
        stream.flush()
    return show


def _config_from_args(args: argparse.Namespace) -> sc.SessionConfig:
    base = sc.load(args.config) if args.config else sc.SessionConfig()
    overrides: dict[str, Any] = dict(sc.parse_override(o) for o in args.set or [])
    overrides.update({
        "session.sweeps": args.sweeps, "session.duration_s": args.duration,
        "session.method": args.method, "recording.path": args.record,
        "sim.pair": args.pair, "sim.seed": args.seed,
    })
    if args.sim:
        overrides["sim.scenario"] = args.sim
    if args.headings is not None:
        overrides["sim.headings"] = _headings_arg(args.headings)
    if args.relative_pose is not None:
        overrides["sim.relative_pose"] = args.relative_pose
    if args.accumulate:
        overrides["session.accumulate"] = True
    if args.no_fsync:
        overrides["recording.durable"] = False
    if args.stream is not None:
        overrides["stream.enabled"] = args.stream
    nodes = [_parse_node_arg(" ".join(n)) for n in args.node] if args.node else \
        [dict(d) for d in base.to_dict()["nodes"]]
    for item in args.calibration or []:
        node_id, eq, path = item.partition("=")
        if not eq:  # one file for every node without its own
            overrides["calibration.path"] = item
            continue
        try:
            nid = int(node_id)
        except ValueError as exc:
            raise ConfigError(f"--calibration must be FILE or NODE=FILE, got {item!r}",
                              key="--calibration", value=item) from exc
        if nid not in SESSION_NODE_IDS:
            raise ConfigError(f"--calibration {item!r}: there is no node {nid} (a session "
                              f"has nodes {SESSION_NODE_IDS[0]} and {SESSION_NODE_IDS[1]})",
                              key="--calibration", value=item)
        entry = next((d for d in nodes if d.get("id") == nid), None)
        if entry is None:
            entry = {"id": nid}
            nodes.append(entry)
        entry["calibration"] = path
    if args.node or any("calibration" in d for d in nodes):
        overrides["nodes"] = nodes
    return sc.with_overrides(base, overrides)


def _headings_arg(text: str) -> str | float:
    """``--headings random|DEG`` → the session file's ``sim.headings``."""
    if text in sc.HEADING_MODES:
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ConfigError(f"--headings must be 'random' or a heading in degrees, got "
                          f"{text!r}", key="--headings", value=text)
    return value


NODE_ARG_KEYS = ("radio", "switch", "pose", "calibration")  # keys of --node ID key=value,…
SESSION_NODE_IDS = sc.SESSION_NODE_IDS


def _parse_node_arg(text: str) -> dict:
    """``--node ID radio=…,switch=…,pose=x,y[,h][,calibration=FILE]`` → a ``[[nodes]]``
    table. Values may contain commas (``radio=sim:scenario=office,node=1``): an item that
    does not start a known key continues the previous value. Anything else — no id, an id
    other than 1 or 2, no key at all, text before the first key, a repeated key — is a
    :class:`ConfigError` naming the bad part."""
    parts = text.split(None, 1)
    try:
        node_id = int(parts[0]) if parts else None
    except ValueError:
        node_id = None
    if node_id not in SESSION_NODE_IDS:
        raise ConfigError(f"--node must start with the node id (1 or 2), got {text!r}",
                          key="--node", value=text)
    rest = parts[1].strip() if len(parts) > 1 else ""
    if not rest:
        raise ConfigError(f"--node {node_id}: give the node as "
                          f"'{node_id} radio=ARGS,switch=URL,pose=x,y,heading', got {text!r}",
                          key="--node", value=text)
    values: dict[str, list[str]] = {}
    current: str | None = None
    for item in rest.replace(" ", ",").split(","):
        key, eq, value = item.partition("=")
        if eq and key in NODE_ARG_KEYS:
            if key in values:
                raise ConfigError(f"--node {node_id}: {key}= given twice in {text!r}",
                                  key=f"nodes.{key}", value=text)
            current = key
            values[key] = [value]
        elif current is None:
            raise ConfigError(f"--node {node_id}: {item!r} is not one of "
                              f"{[f'{k}=' for k in NODE_ARG_KEYS]} (in {text!r})",
                              key="--node", value=item)
        else:
            values[current].append(item)
    d: dict[str, Any] = {"id": node_id}
    for key, pieces in values.items():
        value = ",".join(pieces).strip(",")
        if key == "pose" and value == sc.UNKNOWN_POSE:  # node 2's whole pose (checked later)
            d["pose"] = sc.UNKNOWN_POSE
        elif key == "pose":
            try:  # x,y[,heading]; heading "unknown": the room's orientation (node 1 only)
                d["pose"] = [v.strip() if i == 2 and v.strip() == sc.UNKNOWN_HEADING
                             else float(v) for i, v in enumerate(value.split(","))]
            except ValueError as exc:
                raise ConfigError(f"--node {node_id} pose must be x,y[,heading] (heading in "
                                  f"degrees, or '{sc.UNKNOWN_HEADING}' for node 1), got "
                                  f"{value!r}", key="nodes.pose", value=value) from exc
        else:
            if not value:
                raise ConfigError(f"--node {node_id}: {key}= is empty in {text!r}",
                                  key=f"nodes.{key}", value=value)
            d[key] = value
    return d


def _check_sim_request(args: argparse.Namespace, config: sc.SessionConfig) -> None:
    """``--sim`` runs the scenario's own pair: refuse node addresses it would ignore."""
    if not args.sim:
        return
    if args.node:
        raise ConfigError("--sim runs the scenario's simulated pair and --node opens nodes "
                          "as addressed; give one or the other", key="--node",
                          value=[" ".join(n) for n in args.node])
    for n in config.nodes:
        given = {key: v for key, v in (("radio", n.radio), ("switch", n.switch),
                                       ("pose", n.pose)) if v}
        if given:
            raise ConfigError(f"--sim: node {n.id} of the session file sets {sorted(given)}, "
                              f"which the simulated pair would ignore; remove them or drop "
                              f"--sim", key=f"nodes[{n.id}]", value=given)




def _check_heading_request(config: sc.SessionConfig, simulated: bool) -> None:
    """``sim.headings`` and ``sim.relative_pose`` concern simulated nodes only; an unknown
    heading (and so an unknown relative pose) needs the robust method (the paper's takes
    the headings as given)."""
    if config.sim_relative_pose is not None and not simulated:
        raise ConfigError("--relative-pose / sim.relative_pose hides the simulated pair's "
                          "relative pose; this session opens real nodes (give node 2's pose "
                          "as pose=unknown instead)", key="sim.relative_pose",
                          value=config.sim_relative_pose)
    if config.sim_headings is not None and not simulated:
        raise ConfigError("--headings / sim.headings turns the simulated nodes; this session "
                          "opens real nodes (give node 1's pose as 0,0,unknown instead)",
                          key="sim.headings", value=config.sim_headings)
    unknown = config.sim_headings is not None if simulated else any(
        n.pose is not None and n.pose[2] is None for n in config.nodes)
    if unknown and config.method != "robust":
        raise ConfigError(f"node 1's heading unknown needs the robust estimator; method "
                          f"{config.method!r} takes the headings as given",
                          key="session.method", value=config.method)


def cmd_survey(args: argparse.Namespace) -> int:
    if args.write_config:
        path = sc.write_default(args.write_config)
        print(f"wrote default session file {path}")  # noqa: T201 - command output
        return 0
    config = _config_from_args(args)
    spec = sequence_spec(config.sequence, config.radio)
    if config.recording_path:
        check_new_recording_path(config.recording_path)
    serve = check_foxglove_arguments(args)
    _check_sim_request(args, config)
    simulated = bool(args.sim) or is_simulated(config)
    _check_heading_request(config, simulated)
    warm_up()  # compile the echo detector before the radios start, not on the first sweep
    if simulated:
        nodes = open_sim_nodes(config, spec)
        max_sweeps = config.sweeps if config.sweeps is not None else \
            (0 if config.duration_s else SIM_DEFAULT_SWEEPS)
    else:
        nodes = open_real_nodes(config, spec)
        max_sweeps = config.sweeps or 0
    recorder = publisher = gr_cirs = live = None
    status = None if args.json or args.quiet else _status_printer()
    try:
        calibrations, cal_ref = session_calibrations(config, nodes, spec, simulated=simulated)
        estimator = session_estimator(config.method, nodes.estimator_radio(config.radio),
                                      nodes.poses, pose_guess=nodes.pose_guess)
        pipeline = SessionPipeline(SweepProcessor(spec, calibrations), estimator, nodes.poses)
        if config.stream_enabled:
            try:
                publisher = MapPublisher(open_server(args, config.stream_map_endpoint,
                                                     config.stream_snapshot_endpoint),
                                         truth=nodes.truth, poses=nodes.poses)
                if status is not None:
                    sys.stderr.write(f"map stream on {publisher.server.pub_endpoint} "
                                     f"(snapshots {publisher.server.snapshot_endpoint}); "
                                     "watch it with `sectormap listen` or "
                                     "`sectormap view`\n")
            except StreamError as exc:  # e.g. the port is taken: map still printed, recorded
                log.warning("map stream not published: %s", exc)
        gr_endpoints = parse_endpoints(args.gr_cirs)
        unknown = sorted(set(gr_endpoints) - {s.node_id for s in nodes.sources})
        if unknown:
            raise ConfigError(f"--gr-cirs names node(s) {unknown} that the session does not "
                              f"have", key="gr_cirs", value=unknown)
        if gr_endpoints:
            gr_cirs = GnuRadioCirPublisher(gr_endpoints)
            for nid, where in gr_cirs.endpoints.items():
                log.info("node %d CIRs for GNU Radio on %s", nid, where)
                if status is not None:
                    sys.stderr.write(f"node {nid} CIRs for GNU Radio (ZMQ SUB Source, complex, "
                                     f"vector length {spec.length}) on {where}\n")
        if config.recording_path:
            recorder = SessionRecorder(
                config.recording_path, radio=config.radio, node_radios=nodes.radios,
                sequence=spec.to_dict(),
                poses=nodes.poses, calibration=cal_ref,
                session_config={**config.to_dict(), "truth": nodes.truth_info or None},
                durable=config.recording_durable,
                sweeps_per_segment=config.recording_sweeps_per_segment,
                derived_flush_entries=config.recording_derived_flush_sweeps,
                antenna=nodes.antenna,
                extra_global={"sectormap:processing_code_sha256": processing_code_sha256(),
                              **pose_guess_global(nodes.pose_guess)})
        live = open_live_foxglove(
            args, serve, source="survey",
            truth_walls=None if nodes.truth is None else nodes.truth.walls_m,
            metadata={"recording": recorder.path if recorder else None,
                      "session_config": json.dumps(config.to_dict())})
        sinks = [s for s in (publisher, gr_cirs, live) if s is not None]
        with StopFlag() as stop:
            summary = run_session(nodes.sources, pipeline, recorder=recorder,
                                  max_sweeps=max_sweeps, duration_s=config.duration_s,
                                  status=status, stop=stop,
                                  publish=_fan_out(sinks) if sinks else None)
        if gr_cirs is not None:
            summary["gr_cirs"] = {"sent": dict(gr_cirs.sent), "dropped": dict(gr_cirs.dropped)}
        summary["estimator_counters"] = estimator.counters
    except BaseException as exc:
        _close_session(status, recorder, publisher, nodes, live, failing=repr(exc))
        raise
    finally:
        if gr_cirs is not None:
            gr_cirs.close()
    _close_session(status, recorder, publisher, nodes, live, failing=None)
    room_map = summary.pop("map")
    out: dict[str, Any] = {"summary": summary, "map": room_map.to_dict() if room_map else None,
                           "recording": str(recorder.path) if recorder else None}
    if live is not None:
        out["foxglove"] = live.summary()
    if nodes.truth is not None and room_map is not None:
        out["truth"] = dict(nodes.truth_info)
        h1_true = next(q.heading_deg for q in nodes.truth.poses if q.node_id == 1)
        walls, turns = truth_as_named_by(room_map, nodes.truth.walls_m, h1_true)
        out["error"] = map_errors(room_map, walls)
        if room_map.room_axis_deg is not None:  # the map names its walls from its heading
            out["truth"].update(map_walls_m=list(walls), map_quarter_turns=turns)
            out["error"]["heading_error_deg"] = heading_error_deg(room_map, h1_true)
        if room_map.pose_sigma:  # node 2's pose was found: compare it in the map's naming
            position_m, heading_deg = relative_pose_error(room_map, nodes.truth.poses, turns)
            out["error"].update(node2_position_error_m=position_m,
                                node2_heading_error_deg=heading_deg)
    if args.json:
        print_json(out)
    else:
        _print_map(out)
    return 0


def _fan_out(sinks: list) -> Any:
    """One publish callback that hands each step result to every sink in turn."""
    def publish(result: Any) -> None:
        for sink in sinks:
            sink(result)
    return publish


def _close_session(status: Any, recorder: SessionRecorder | None,
                   publisher: MapPublisher | None, nodes: SessionNodes, live: Any, *,
                   failing: str | None) -> None:
    """Finalise the recording and the MCAP file, close stream, Foxglove server and nodes.
    ``failing``: the error propagating (then a second error from finalising is logged
    instead of hiding the first)."""
    if status is not None:
        sys.stderr.write("\n")
    try:
        if recorder is not None:
            recorder.close()
    except RecordingError as exc:
        if not failing:
            raise
        log.error("finalising the recording failed as well: %s", exc)
    finally:
        try:
            if live is not None:
                live.close(error=failing)
        except Exception as exc:
            if not failing:
                raise
            log.error("finalising the MCAP file failed as well: %s", exc)
        finally:
            if publisher is not None:
                publisher.close()
            nodes.close()


def _sigma_text(v: float | None) -> str:
    """A σ of the map's JSON: ``null`` (the fit gave no bound) printed as "unbounded"."""
    return "unbounded" if v is None else f"{v:.2f}"


def _print_map(out: dict) -> None:
    s = out["summary"]
    lines = [f"session: {sum(s['sweeps'].values())} sweeps in {s['elapsed_s']:.1f} s "
             f"({s['sweep_rate_per_s']:.1f}/s), stopped by {s['stopped_by']}; node "
             f"faults " + ", ".join(
                 f"{n}: {c.get('retries', 0)} retries, {c.get('delivered_bad', 0)} bad captures"
                 for n, c in s["node_counters"].items()) +
             f"; estimator rejected {s['estimator_counters'].get('rejected_sweeps', 0)} sweeps"
             f", {s['estimator_counters'].get('negative_rtt_dropped', 0)} echoes before "
             f"time zero not used; failed sweeps " +
             " ".join(f"n{n}:{v}" for n, v in s["sweep_errors"].items()) + ", dropped nodes "
             f"{s['dropped_nodes'] or 'none'}, sweeps not processed {s['processing_errors']}"]
    m = out["map"]
    if m is None:
        lines.append("no map")
    else:
        lines.append(f"map ({m['method']}, node-1 frame, m): width {m['width_m']:.3f}  "
                     f"length {m['length_m']:.3f}  quality {m['quality_flags'] or ['OK']}")
        err = out.get("error")
        for i, name in enumerate(WALL_NAMES):
            row = f"  {name:9s} {m['walls_m'][i]:+8.3f} ± {m['sigma_m'][i]:.3f}"
            if err is not None:
                e = err["wall_error_m"][name]
                truth_walls = out["truth"].get("map_walls_m", out["truth"]["walls_m"])
                row += f"   truth {truth_walls[i]:+8.3f}   error " + \
                    (f"{e:+.3f}" if e is not None else "n/a")
            lines.append(row)
        for p in m["poses"]:
            sigma = m.get("heading_sigma_deg", {}).get(str(p["node_id"]))
            pose_sigma = m.get("pose_sigma", {}).get(str(p["node_id"]))
            lines.append(f"  node {p['node_id']}: x {p['x_m']:+.3f}  y {p['y_m']:+.3f}  "
                         f"heading {p['heading_deg']:.1f}°" +
                         (f" ± {sigma:.1f}° (found)" if sigma is not None else "") +
                         (f"; position ± {_sigma_text(pose_sigma[0])}, "
                          f"{_sigma_text(pose_sigma[1])} m (found)"
                          if pose_sigma is not None else ""))
        if (err or {}).get("node2_position_error_m") is not None:
            lines.append(f"  node 2's found pose: position error "
                         f"{err['node2_position_error_m']:.3f} m, heading error "
                         f"{err['node2_heading_error_deg']:+.1f}°")
        if m.get("room_axis_deg") is not None:
            he = (err or {}).get("heading_error_deg")
            lines.append(f"  room axis in node 1's frame {m['room_axis_deg']:.1f}°" +
                         (f"; heading error {he:+.1f}° (mod 90°)" if he is not None else ""))
        if err is not None:
            rw, rl = err["rel_width_error"], err["rel_length_error"]
            lines.append("  room-size error: width " +
                         (f"{rw * 100:+.2f} %" if rw is not None else "n/a") + ", length " +
                         (f"{rl * 100:+.2f} %" if rl is not None else "n/a") +
                         (f"; max wall error {err['max_abs_wall_error_m']:.3f} m"
                          if err["max_abs_wall_error_m"] is not None else ""))
    if out.get("recording"):
        lines.append(f"recording: {out['recording']}")
    print("\n".join(lines))  # noqa: T201 - command output




def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("survey", help="run a measurement session (simulated or real nodes)",
                       description="Sweep both nodes, record, estimate and show the map live. "
                       "Ctrl-C stops after the current sweep and finalises the recording.")
    p.add_argument("--config", metavar="FILE", help="TOML session file (flags override it)")
    p.add_argument("--write-config", metavar="FILE",
                   help="write a commented default session file and exit")
    p.add_argument("--sim", metavar="SCENARIO", nargs="?", const=sc.DEFAULT_SCENARIO,
                   help="use the simulated radio on SCENARIO (default paper-room)")
    p.add_argument("--pair", type=int, help="node-pair placement of the scenario")
    p.add_argument("--headings", metavar="random|DEG",
                   help="simulated nodes turned: random (each uniform in [0, 360), seeded by "
                        "--seed and --pair) or both at DEG (room frame); the estimator gets "
                        "only node 2's pose relative to node 1 (node 1's heading unknown) and "
                        "finds the room's orientation (session file: sim.headings)")
    p.add_argument("--relative-pose", choices=RELATIVE_POSE_MODES,
                   help="with --headings: node 2's pose unknown to the estimator too (found; "
                        "unknown), or with a seeded coarse guess of it (guess, as `sectormap "
                        "evaluate --relative-pose guess`; session file: sim.relative_pose)")
    p.add_argument("--seed", type=int, help="simulator noise seed")
    p.add_argument("--node", action="append", nargs="+", metavar="ID radio=..,switch=..,pose=x,y,h",
                   help="a real node, e.g. --node 1 radio=usb:serial=A1,switch=/dev/ttyUSB0,"
                   "pose=0,0,0 (repeat for node 2); pose=x,y is heading 0; node 1's "
                   "pose=0,0,unknown: the room's orientation unknown (node 2's pose then "
                   "relative to node 1, or node 2's pose=unknown: found too)")
    p.add_argument("--sweeps", type=int, help=f"sweeps per node (--sim default "
                   f"{SIM_DEFAULT_SWEEPS}; 0 = until Ctrl-C)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--method", choices=sc.ESTIMATOR_METHODS,
                   help="estimator method, run live: robust (the session file's default) or "
                        "paper")
    p.add_argument("--record", metavar="DIR", help="record to DIR (must not exist)")
    p.add_argument("--no-fsync", action="store_true",
                   help="do not fsync after every sweep (still safe against a killed "
                   "process, not against power loss)")
    p.add_argument("--calibration", action="append", metavar="[NODE=]FILE",
                   help="calibration file of node NODE (repeat per node), or of every node "
                   "without its own")
    p.add_argument("--accumulate", action="store_true",
                   help="on-device accumulation (ci32 captures)")
    p.add_argument("--stream", action=argparse.BooleanOptionalAction, default=None,
                   help="publish the map stream on stream.map_endpoint (default: on; "
                   "--no-stream to disable)")
    p.add_argument("--gr-cirs", action="append", metavar="NODE=ENDPOINT",
                   help="publish node NODE's CIRs for a GNU Radio 'ZMQ SUB Source' (complex, "
                        "vector length = sequence length, no tags) on ENDPOINT or a port of "
                        "127.0.0.1 (repeatable; docs/gnuradio.md)")
    add_server_arguments(p, None, default_help=("the session file's stream.map_endpoint",
                                                 "the session file's stream.snapshot_endpoint"),
                         duration=False)
    add_foxglove_arguments(p, cirs=True)
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override any session-file setting (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_survey)

