"""``sectormap info``: validate a recording and summarise it."""

from __future__ import annotations

import argparse
import json

from sectormap.tools.commands.common import print_json
from sectormap.tools.record.reader import RecordingReader


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise a recording",
                       description="Validate a recording and summarise it: every file the "
                       "session wrote is there, every dwell matches its CRC-32 and every "
                       "finalised data file its SHA-512. Exit 0: intact; 4: damaged (each "
                       "problem named, with what it costs); 1: not readable at all.")
    p.add_argument("recording", metavar="REC")
    p.add_argument("--quick", action="store_true",
                   help="skip reading the samples (no CRC-32 / SHA-512 check)")
    p.add_argument("--verify", action="store_true",
                   help="check the checksums (the default; kept for scripts)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_info)



EXIT_DAMAGED = 4  # the recording is damaged; the damage is listed


def cmd_info(args: argparse.Namespace) -> int:
    reader = RecordingReader(args.recording, salvage=True)
    if not args.quick:
        reader.verify_checksums()
    info = reader.info()
    rc = EXIT_DAMAGED if info["damage"] else 0
    args.exit_status = rc
    if args.json:
        print_json(info)
        return rc
    r = info["radio"] or {}
    state = ("DAMAGED" if info["damage"] else
             "complete" if info["complete"] else "INTERRUPTED (not finalised)")
    lines = [f"recording {info['path']}  (session {info['session_id']}, schema "
             f"{info['schema_version']}, sectormap {info['software_version']})",
             f"  {state}; "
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
    for d in info["damage"]:
        lines.append(f"  damaged: {d['path']}: {d['problem']} (lost: {d['lost']})")
    for leftover in info["leftover_files"]:
        lines.append(f"  leftover of an interrupted write (safe to delete): {leftover}")
    print("\n".join(lines))  # noqa: T201 - command output
    return rc


