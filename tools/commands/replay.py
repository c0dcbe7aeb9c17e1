"""``sectormap replay``: rerun a recording through the live code path, bit for bit."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from sectormap.tools import software_version
from sectormap.tools.commands.common import print_json
from sectormap.tools.record.derived import (
    REPLAY_ATOL,
    REPLAY_RTOL,
    entry_digest,
    entry_parts_close,
    load_derived,
)
from sectormap.tools.record.inputs import is_input_recording
from sectormap.tools.record.reader import RecordingReader
from sectormap.tools.session import config as sc
from sectormap.tools.session.fusion import replay_inputs
from sectormap.tools.session.pipeline import (
    SessionPipeline,
    format_walls,
    processing_code_sha256,
    replay_pipeline,
    safe_step,
)
from sectormap.tools.session.publish import MapPublisher
from sectormap.tools.session.sources import Sweep, Truth
from sectormap.tools.stream.net import StreamServer

EXIT_DIFFERENT = 3  # replayed results differ from the recorded ones
EXIT_DAMAGED = 4  # the recording is damaged: what is intact was replayed


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="rerun DSP and estimator on a recording",
                       description="Reprocess a recording through the live code path and "
                       "compare with the derived data recorded live. A survey recording "
                       "(SigMF) is reprocessed from its raw captures; an estimator-input "
                       "recording (`sectormap fusion --record`) is fed to the estimator.")
    p.add_argument("recording", metavar="REC")
    p.add_argument("--speed", choices=("full", "recorded"), default="full",
                   help="as fast as possible, or at the recorded pace")
    p.add_argument("--stream", action="store_true",
                   help="publish echoes and maps on the map stream while replaying")
    p.add_argument("--endpoint", metavar="ENDPOINT", default=None,
                   help=f"stream publisher endpoint (default {sc.DEFAULT_MAP_ENDPOINT})")
    p.add_argument("--snapshot", metavar="ENDPOINT", default=None,
                   help=f"stream snapshot endpoint (default {sc.DEFAULT_SNAPSHOT_ENDPOINT})")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_replay)



def cmd_replay(args: argparse.Namespace) -> int:
    if is_input_recording(args.recording):
        return _replay_inputs(args)
    reader = RecordingReader(args.recording, salvage=True)
    pipeline = replay_pipeline(reader)
    publisher = None
    if args.stream:
        truth = (reader.global_info.get("sectormap:session_config") or {}).get("truth")
        publisher = MapPublisher(
            StreamServer(args.endpoint or sc.DEFAULT_MAP_ENDPOINT,
                         args.snapshot or sc.DEFAULT_SNAPSHOT_ENDPOINT),
            truth=Truth(tuple(truth["walls_m"]), tuple(pipeline.poses.values()))
            if isinstance(truth, dict) and "walls_m" in truth else None,
            poses=pipeline.poses)
    try:
        return _replay_loop(args, reader, pipeline, publisher)
    finally:
        if publisher is not None:
            publisher.close()


def _replay_inputs(args: argparse.Namespace) -> int:
    """Replay an estimator-input recording (the fusion's ``--record``)."""
    t0 = time.monotonic()
    r = replay_inputs(args.recording)
    out = {"recording": str(args.recording), "kind": "estimator-inputs",
           "entries": r.entries, "identical": r.identical,
           "mismatched_entries": list(r.mismatched[:20]),
           "estimator_counters": r.estimator_counters,
           "replayed_with": software_version(), "elapsed_s": time.monotonic() - t0,
           "map": r.final_map.to_dict() if r.final_map is not None else None}
    rc = 0 if r.identical == r.entries else EXIT_DIFFERENT
    args.exit_status = rc  # the result even if the reader of stdout has gone (cli.main)
    if args.json:
        print_json(out)
    else:
        print(f"replayed {r.entries} estimator inputs of {args.recording}: "  # noqa: T201
              f"{r.identical}/{r.entries} maps reproduced bit for bit")
        if r.final_map is not None:
            print(f"final map: {format_walls(r.final_map)}")  # noqa: T201
    return rc


def _replay_loop(args: argparse.Namespace, reader: RecordingReader,
                 pipeline: SessionPipeline,
                 publisher: MapPublisher | None) -> int:
    code_digest = processing_code_sha256()
    recorded = {e.session_seq: e for e in load_derived(Path(reader.path) / "derived",
                                                       reader.damage)}
    total = sum(s.described_sweeps for s in reader.segments)
    replayed = 0
    t0 = time.monotonic()
    first_ts = None
    compared = identical = close = 0  # close: within the replay tolerance, not bit for bit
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
        replayed += 1
        result = safe_step(pipeline, Sweep.of_captures(sweep.captures), errors)
        if result is None:
            continue
        if publisher is not None:
            publisher(result)
        room_map = result.room_map if result.room_map is not None else room_map
        live = recorded.get(sweep.session_seq)
        if live is not None:
            compared += 1
            a = (live.cir, live.sector_echoes, live.room_map)
            b = (result.cir, result.sector_echoes, result.room_map)
            if entry_digest(*a) == entry_digest(*b):
                identical += 1
            else:
                parts = entry_parts_close(a, b)
                if not parts:
                    close += 1
                else:
                    mismatches.append(sweep.session_seq)
                    for part in parts:
                        differing[part] = differing.get(part, 0) + 1
        if not args.json and (i + 1) % max(1, total // 20) == 0:
            el = time.monotonic() - t0
            eta = el / (i + 1) * (total - i - 1)
            sys.stderr.write(f"\rreplay {i + 1}/{total} sweeps  {el:.1f} s  ETA {eta:.1f} s")
            sys.stderr.flush()
    if not args.json:
        sys.stderr.write("\n")
    reader.verify_checksums(dwells=False)  # the files whose dwells carry no CRC (schema 1.0)
    damage = reader.damage
    out = {"recording": str(reader.path), "sweeps": total, "replayed": replayed,
           "skipped_sweeps": total - replayed, "damage": [d.to_dict() for d in damage],
           "compared": compared,
           "recorded_entries": len(recorded),
           "identical": identical, "within_tolerance": close,
           "tolerance": {"rtol": REPLAY_RTOL, "atol": REPLAY_ATOL},
           "mismatched_session_seq": mismatches[:20],
           "processing_errors": errors["processing_errors"],
           "mismatched_parts": differing,
           "recorded_with": reader.global_info.get("sectormap:software_version"),
           "replayed_with": software_version(),
           "processing_code_changed": reader.global_info.get(
               "sectormap:processing_code_sha256") not in (None, code_digest),
           "elapsed_s": time.monotonic() - t0,
           "map": room_map.to_dict() if room_map is not None else None}
    rc = (EXIT_DAMAGED if damage else
          0 if identical + close == compared == len(recorded) else EXIT_DIFFERENT)
    args.exit_status = rc  # the result even if the reader of stdout has gone (cli.main)
    if args.json:
        print_json(out)
    else:
        print(f"replayed {replayed} of {total} sweeps of {reader.path} in "  # noqa: T201
              f"{out['elapsed_s']:.1f} s; {identical}/{compared} recorded entries reproduced "
              f"bit for bit" + (f", {close} more within the tolerance (relative "
                                f"{REPLAY_RTOL:g})" if close else "")
              + (f" (differing: {differing})" if differing else ""))
        for d in damage:
            print(f"damaged: {d}")  # noqa: T201
        if damage:
            print(f"{total - replayed} sweeps skipped (and those of any missing segment); "  # noqa: T201
                  f"every intact sweep was replayed (results after a skipped sweep may "
                  f"differ from the live ones)")
        if out["processing_code_changed"]:
            print("note: the DSP/estimator code differs from the code that made the "  # noqa: T201
                  "recording (sectormap:processing_code_sha256), so results may differ")
        if room_map is not None:
            print(f"final map: {format_walls(room_map)}")  # noqa: T201
    return rc


# --------------------------------------------------------------------------------------
# info, calibrate
# --------------------------------------------------------------------------------------
