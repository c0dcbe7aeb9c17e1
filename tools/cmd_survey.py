"""``sectormap survey | replay | calibrate | info``: field measurement sessions.

The commands parse arguments and the session file and print results; the session itself
(nodes, calibration, processing, estimation, recording, streaming) is
:mod:`sectormap.tools.survey_session`.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sectormap.firmware_iface.errors import ConfigError

from . import session_config as sc
from .survey_session import (
    CALIBRATION_SWEEPS,
    LiveEstimatorAdapter,
    MapPublisher,
    SessionPipeline,
    StopFlag,
    close_session,
    format_walls,
    make_processor,
    map_errors,
    measure_node_calibration,
    open_real_nodes,
    open_sim_nodes,
    processing_code_sha256,
    replay_pipeline,
    run_session,
    safe_step,
    sequence_spec,
    session_calibrations,
)

log = logging.getLogger(__name__)

SIM_DEFAULT_SWEEPS = 10  # sweeps per node of `survey --sim` when no limit is given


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
        entry = next((d for d in nodes if d.get("id") == nid), None)
        if entry is None:
            entry = {"id": nid}
            nodes.append(entry)
        entry["calibration"] = path
    if args.node or any("calibration" in d for d in nodes):
        overrides["nodes"] = nodes
    return sc.with_overrides(base, overrides)


NODE_ARG_KEYS = ("radio", "switch", "pose", "calibration")  # keys of --node ID key=value,…
SESSION_NODE_IDS = (1, 2)  # a session has node 1 (the map's frame) and node 2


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
        if key == "pose":
            try:
                d["pose"] = [float(v) for v in value.split(",")]
            except ValueError as exc:
                raise ConfigError(f"--node {node_id} pose must be x,y[,heading], got "
                                  f"{value!r}", key="nodes.pose", value=value) from exc
        else:
            if not value:
                raise ConfigError(f"--node {node_id}: {key}= is empty in {text!r}",
                                  key=f"nodes.{key}", value=value)
            d[key] = value
    return d


def _is_sim(config: sc.SessionConfig) -> bool:
    """A session on the built-in simulated pair: no node names a transceiver, a switch or
    a pose (a node that does is opened exactly as addressed, whatever its args)."""
    return not any(n.radio or n.switch or n.pose is not None for n in config.nodes)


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


def cmd_survey(args: argparse.Namespace) -> int:
    from .cli import print_json
    from .recording import SessionRecorder

    if args.write_config:
        path = sc.write_default(args.write_config)
        print(f"wrote default session file {path}")  # noqa: T201 - command output
        return 0
    config = _config_from_args(args)
    spec = sequence_spec(config.sequence, config.radio)
    if config.recording_path:
        from .recording import check_new_recording_path
        check_new_recording_path(config.recording_path)
    _check_sim_request(args, config)
    from sectormap.dsp.detect import warm_up
    warm_up()  # compile the echo detector before the radios start, not on the first sweep
    simulated = bool(args.sim) or _is_sim(config)
    if simulated:
        setup = open_sim_nodes(config, spec)
        max_sweeps = config.sweeps or (0 if config.duration_s else SIM_DEFAULT_SWEEPS)
    else:
        setup = open_real_nodes(config, spec)
        max_sweeps = config.sweeps
    recorder = publisher = None
    status = None if args.json or args.quiet else _status_printer()
    try:
        calibrations, cal_ref = session_calibrations(config, setup, spec, simulated=simulated)
        pipeline = SessionPipeline(make_processor(spec, calibrations),
                                   LiveEstimatorAdapter(config.method, config.radio,
                                                        setup.poses), setup.poses)
        if config.stream_enabled:
            from sectormap.firmware_iface.errors import StreamError
            try:
                publisher = MapPublisher(config, setup.truth or None, setup.poses)
                if status is not None:
                    sys.stderr.write(f"map stream on {publisher.server.pub_endpoint} "
                                     f"(snapshots {publisher.server.snapshot_endpoint}); "
                                     "watch it with `sectormap listen` or "
                                     "`sectormap view`\n")
            except StreamError as exc:  # e.g. the port is taken: map still printed, recorded
                log.warning("map stream not published: %s", exc)
        if config.recording_path:
            recorder = SessionRecorder(
                config.recording_path, radio=config.radio, sequence=spec.to_dict(),
                poses=setup.poses, calibration=cal_ref,
                session_config={**config.to_dict(), "truth": setup.truth or None},
                durable=config.recording_durable,
                sweeps_per_segment=config.recording_sweeps_per_segment,
                derived_flush_entries=config.recording_derived_flush_sweeps,
                antenna=setup.antenna,
                extra_global={"sectormap:processing_code_sha256": processing_code_sha256()})
        with StopFlag() as stop:
            summary = run_session(setup.nodes, pipeline, recorder=recorder,
                                  max_sweeps=max_sweeps, duration_s=config.duration_s,
                                  status=status, stop=stop, publish=publisher)
        summary["estimator_counters"] = pipeline.estimator.counters
    except BaseException:
        close_session(status, recorder, publisher, setup, failing=True)
        raise
    close_session(status, recorder, publisher, setup, failing=False)
    room_map = summary.pop("map")
    out: dict[str, Any] = {"summary": summary, "map": room_map.to_dict() if room_map else None,
                           "recording": str(recorder.path) if recorder else None}
    if setup.truth_walls_m is not None and room_map is not None:
        out["truth"] = setup.truth
        out["error"] = map_errors(room_map, setup.truth_walls_m)
    if args.json:
        print_json(out)
    else:
        _print_map(out)
    return 0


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
        from sectormap.estimator.types import WALL_NAMES
        lines.append(f"map ({m['method']}, node-1 frame, m): width {m['width_m']:.3f}  "
                     f"length {m['length_m']:.3f}  quality {m['quality_flags'] or ['OK']}")
        err = out.get("error")
        for i, name in enumerate(WALL_NAMES):
            row = f"  {name:9s} {m['walls_m'][i]:+8.3f} ± {m['sigma_m'][i]:.3f}"
            if err is not None:
                e = err["wall_error_m"][name]
                row += f"   truth {out['truth']['walls_m'][i]:+8.3f}   error " + \
                    (f"{e:+.3f}" if e is not None else "n/a")
            lines.append(row)
        for p in m["poses"]:
            lines.append(f"  node {p['node_id']}: x {p['x_m']:+.3f}  y {p['y_m']:+.3f}  "
                         f"heading {p['heading_deg']:.1f}°")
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


# --------------------------------------------------------------------------------------
# replay
# --------------------------------------------------------------------------------------
def cmd_replay(args: argparse.Namespace) -> int:
    from .recording import RecordingReader

    reader = RecordingReader(args.recording)
    pipeline = replay_pipeline(reader)
    publisher = None
    if args.stream:
        cfg = sc.with_overrides(sc.SessionConfig(), {"stream.map_endpoint": args.endpoint,
                                                      "stream.snapshot_endpoint": args.snapshot})
        truth = (reader.global_info.get("sectormap:session_config") or {}).get("truth")
        publisher = MapPublisher(cfg, truth, pipeline.poses)
    try:
        return _replay_loop(args, reader, pipeline, publisher)
    finally:
        if publisher is not None:
            publisher.close()


def _replay_loop(args: argparse.Namespace, reader: Any, pipeline: SessionPipeline,
                 publisher: MapPublisher | None) -> int:
    from .cli import print_json, software_version
    from .recording_derived import entry_digest, load_derived

    code_digest = processing_code_sha256()
    recorded = {e.session_seq: e for e in load_derived(Path(reader.path) / "derived")}
    total = sum(s.sweeps for s in reader.segments)
    t0 = time.monotonic()
    first_ts = None
    compared = identical = 0
    mismatches: list[int] = []
    errors: dict[str, int] = {"processing_errors": 0}
    differing: dict[str, int] = {}
    room_map = None
    for i, sweep in enumerate(reader.sweeps()):
        if args.speed == "recorded":
            ts = sweep.captures[-1].timestamp_s
            first_ts = ts if first_ts is None else first_ts
            wait = (ts - first_ts) - (time.monotonic() - t0)
            if wait > 0:
                time.sleep(wait)
        result = safe_step(pipeline, list(sweep.captures), errors)
        if result is None:
            continue
        if publisher is not None:
            publisher(result)
        room_map = result.room_map if result.room_map is not None else room_map
        live = recorded.get(sweep.session_seq)
        if live is not None:
            compared += 1
            if entry_digest(live.cir, live.sector_echoes, live.room_map) == \
                    entry_digest(result.cir, result.sector_echoes, result.room_map):
                identical += 1
            else:
                mismatches.append(sweep.session_seq)
                for part, a, b in (("cir", (live.cir, None, None), (result.cir, None, None)),
                                   ("echoes", (None, live.sector_echoes, None),
                                    (None, result.sector_echoes, None)),
                                   ("map", (None, None, live.room_map),
                                    (None, None, result.room_map))):
                    if entry_digest(*a) != entry_digest(*b):
                        differing[part] = differing.get(part, 0) + 1
        if not args.json and (i + 1) % max(1, total // 20) == 0:
            el = time.monotonic() - t0
            eta = el / (i + 1) * (total - i - 1)
            sys.stderr.write(f"\rreplay {i + 1}/{total} sweeps  {el:.1f} s  ETA {eta:.1f} s")
            sys.stderr.flush()
    if not args.json:
        sys.stderr.write("\n")
    out = {"recording": str(reader.path), "sweeps": total, "compared": compared,
           "recorded_entries": len(recorded),
           "identical": identical, "mismatched_session_seq": mismatches[:20],
           "processing_errors": errors["processing_errors"],
           "mismatched_parts": differing,
           "recorded_with": reader.global_info.get("sectormap:software_version"),
           "replayed_with": software_version(),
           "processing_code_changed": reader.global_info.get(
               "sectormap:processing_code_sha256") not in (None, code_digest),
           "elapsed_s": time.monotonic() - t0,
           "map": room_map.to_dict() if room_map is not None else None}
    if args.json:
        print_json(out)
    else:
        print(f"replayed {total} sweeps of {reader.path} in {out['elapsed_s']:.1f} s; "  # noqa: T201
              f"{identical}/{compared} recorded entries reproduced bit for bit" +
              (f" (differing: {differing})" if differing else ""))
        if out["processing_code_changed"]:
            print("note: the DSP/estimator code differs from the code that made the "  # noqa: T201
                  "recording (sectormap:processing_code_sha256), so results may differ")
        if room_map is not None:
            print(f"final map: {format_walls(room_map)}")  # noqa: T201
    return 0 if identical == compared == len(recorded) else 3


# --------------------------------------------------------------------------------------
# info, calibrate
# --------------------------------------------------------------------------------------
def cmd_info(args: argparse.Namespace) -> int:
    from .cli import print_json
    from .recording import RecordingReader

    reader = RecordingReader(args.recording)
    if args.verify:
        reader.verify_checksums()
    info = reader.info()
    if args.json:
        print_json(info)
        return 0
    r = info["radio"] or {}
    lines = [f"recording {info['path']}  (session {info['session_id']}, schema "
             f"{info['schema_version']}, sectormap {info['software_version']})",
             f"  {'complete' if info['complete'] else 'INTERRUPTED (not finalised)'}; "
             f"{info['sweeps']} sweeps over {info['duration_s']:.1f} s from "
             f"{info['start_utc']}; {info['data_bytes'] / 1e6:.2f} MB of samples",
             f"  radio: {r.get('carrier_hz', 0) / 1e9:.3f} GHz, "
             f"{r.get('sample_rate_hz', 0) / 1e6:.1f} Msps, "
             f"{r.get('bandwidth_hz', 0) / 1e6:.1f} MHz, N={r.get('sequence_length')} "
             f"M={r.get('periods')} (+{r.get('discard_periods')} discarded), "
             f"TX {r.get('tx_power_dbm')} dBm, RX gain {r.get('rx_gain_db')} dB",
             f"  sequence: {json.dumps(info['sequence'])}",
             f"  calibration: {json.dumps(info['calibration'])}"]
    for nid, n in info["nodes"].items():
        pose = n.get("pose") or {}
        flags = ", ".join(f"{name} {c}" for name, c in sorted(n["flag_counts"].items()))
        lines.append(f"  node {nid}: {n['sweeps']} sweeps, {n['captures']} captures "
                     f"({n['flagged_captures']} not good; flags: {flags or 'none'}), "
                     f"{n['segments']} segment(s) "
                     f"{'/'.join(n['datatypes'])}, pose x {pose.get('x_m')} y {pose.get('y_m')}"
                     f" heading {pose.get('heading_deg')}" +
                     (f", {n['uncommitted_bytes']} bytes after the last committed sweep"
                      if n["uncommitted_bytes"] else ""))
    d = info["derived"]
    lines.append(f"  derived: {d['entries']} entries in {d['chunks']} chunk(s), "
                 f"{d['bytes'] / 1e6:.2f} MB")
    print("\n".join(lines))  # noqa: T201 - command output
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Measure one node's calibration and save it (never over an existing file)."""
    from .cli import print_json
    out = Path(args.out)
    if out.exists():
        raise ConfigError(f"{out} already exists; not overwriting a calibration", key="--out",
                          value=str(out))
    base = sc.load(args.config) if args.config else sc.SessionConfig()
    config = sc.with_overrides(base, {"sim.pair": args.pair, "sim.seed": args.seed,
                                      **({"sim.scenario": args.sim} if args.sim else {})})
    spec = sequence_spec(config.sequence, config.radio)
    if args.radio:
        from sectormap.firmware_iface.node import Node
        if not args.switch:
            raise ConfigError("--radio needs --switch URL", key="--switch", value=None)
        node = Node.open(args.node, args.radio, args.switch)
        try:
            node.configure(config.radio, spec.generate())
            cal = measure_node_calibration(node, spec, sweeps=args.sweeps)
        finally:
            node.close()
    else:
        setup = open_sim_nodes(config, spec)
        try:
            node = next((n for n in setup.nodes if n.node_id == args.node), None)
            if node is None:
                raise ConfigError(f"--node must be 1 or 2, got {args.node}", key="--node",
                                  value=args.node)
            cal = measure_node_calibration(node, spec, sweeps=args.sweeps,
                                           system_gain=setup.system_gains[args.node])
        finally:
            setup.close()
    try:
        with open(out, "x", encoding="utf-8") as fp:
            fp.write(json.dumps(cal.to_dict(), indent=1) + "\n")
    except OSError as exc:
        raise ConfigError(f"cannot write calibration {out}: {exc.strerror or exc}",
                          key="--out", value=str(out)) from exc
    summary = {"path": str(out), "node": args.node, "device": cal.device,
               "system_delay_s": cal.system_delay_s,
               "system_delay_method": cal.system_delay_method,
               "leakage_sectors": [t.sector for t in cal.leakage]}
    if args.json:
        print_json(summary)
    else:
        print(f"calibration of node {args.node} ({cal.device}) saved to {out}: system delay "  # noqa: T201
              f"{cal.system_delay_s * 1e9:.3f} ns ({cal.system_delay_method}), leakage "
              f"templates for sectors {summary['leakage_sectors']}")
    return 0


# --------------------------------------------------------------------------------------
# registration
# --------------------------------------------------------------------------------------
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
    p.add_argument("--seed", type=int, help="simulator noise seed")
    p.add_argument("--node", action="append", nargs="+", metavar="ID radio=..,switch=..,pose=x,y,h",
                   help="a real node, e.g. --node 1 radio=usb:serial=A1,switch=/dev/ttyUSB0,"
                   "pose=0,0,0 (repeat for node 2)")
    p.add_argument("--sweeps", type=int, help=f"sweeps per node (--sim default "
                   f"{SIM_DEFAULT_SWEEPS}; 0 = until Ctrl-C)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--method", choices=sc.ESTIMATOR_METHODS, help="estimator")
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
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override any session-file setting (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_survey)

    r = sub.add_parser("replay", help="rerun DSP and estimator on a recording",
                       description="Reprocess a recording through the live code path and "
                       "compare with the derived data recorded live.")
    r.add_argument("recording", metavar="REC")
    r.add_argument("--speed", choices=("full", "recorded"), default="full",
                   help="as fast as possible, or at the recorded pace")
    r.add_argument("--stream", action="store_true",
                   help="publish echoes and maps on the map stream while replaying")
    r.add_argument("--endpoint", metavar="ENDPOINT", default=None,
                   help=f"stream publisher endpoint (default {sc.DEFAULT_MAP_ENDPOINT})")
    r.add_argument("--snapshot", metavar="ENDPOINT", default=None,
                   help=f"stream snapshot endpoint (default {sc.DEFAULT_SNAPSHOT_ENDPOINT})")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=cmd_replay)

    i = sub.add_parser("info", help="summarise a recording",
                       description="Validate a recording and summarise it.")
    i.add_argument("recording", metavar="REC")
    i.add_argument("--verify", action="store_true", help="check the data files' SHA-512")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_info)

    c = sub.add_parser("calibrate", help="measure leakage and system-delay calibration",
                       description="Measure a node's calibration (leakage templates, system "
                       "delay by loopback) and save it as JSON for --calibration.")
    c.add_argument("--out", metavar="FILE", required=True, help="calibration file to write")
    c.add_argument("--node", type=int, default=1, help="node id (default 1)")
    c.add_argument("--radio", metavar="ARGS", help="real transceiver args (default: simulated)")
    c.add_argument("--switch", metavar="URL", help="real switch URL")
    c.add_argument("--sim", metavar="SCENARIO", help="simulated scenario (default paper-room)")
    c.add_argument("--pair", type=int, help="simulated node-pair placement")
    c.add_argument("--seed", type=int, help="simulator noise seed")
    c.add_argument("--config", metavar="FILE", help="TOML session file (radio settings)")
    c.add_argument("--sweeps", type=int, default=CALIBRATION_SWEEPS,
                   help=f"calibration sweeps averaged (default {CALIBRATION_SWEEPS})")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=cmd_calibrate)
