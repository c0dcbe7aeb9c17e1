"""A recording's derived data as an MCAP file with Foxglove schemas (``sectormap export
REC --mcap OUT``).

Every derived entry (one node's processed sweep, ``tools.record.derived``) becomes
``/echoes`` and ``/rays`` (when it has echoes), ``/cir`` (when it has a CIR) and, when the
estimator produced a map with it, ``/map``, ``/room``, ``/tf`` and ``/poses``, all logged at
the sweep's end on the capture clock: the entry's ``time_s``, or for a survey recording
(whose entries do not carry it) the last dwell's ``sectormap:timestamp_s`` of that sweep in
the raw SigMF recording. Topics and schemas: ``docs/foxglove.md``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import foxglove

from sectormap.estimator.types import NodePose
from sectormap.tools import software_version
from sectormap.tools.foxglove.messages import FoxgloveChannels
from sectormap.tools.foxglove.writer import check_new_mcap_path, open_mcap_file
from sectormap.tools.record.derived import load_derived
from sectormap.tools.record.errors import Damage, RecordingError
from sectormap.tools.record.format import recorded_pose
from sectormap.tools.record.reader import RecordingReader


def _raw_context(rec: Path, damage: list[Damage]) -> tuple[dict, dict, list[NodePose]]:
    """``({session_seq: end time s}, global metadata, poses)`` of a survey recording's raw
    SigMF files (empty when ``rec`` has none: an estimator-input recording)."""
    if not any(rec.glob("*.sigmf-meta")):
        return {}, {}, []
    reader = RecordingReader(rec, salvage=True)
    damage.extend(reader.damage)
    times: dict[int, float] = {}
    for seg in reader.segments:
        for a in seg.annotations:
            seq, t = int(a["sectormap:session_seq"]), float(a["sectormap:timestamp_s"])
            times[seq] = max(t, times.get(seq, t))
    g = reader.global_info
    poses = [recorded_pose(p) for p in g.get("sectormap:poses") or []]
    return times, g, poses


def export_mcap(rec: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False,
                cir_max_range_m: float | None = None) -> dict:
    """Write ``rec``'s derived data to the MCAP file ``out``; return a summary:
    ``entries``, ``messages`` per topic, ``first_s``/``last_s`` (capture clock), ``damage``.

    Refuses (:class:`~sectormap.firmware_iface.base.ConfigError`) an ``out`` that exists unless ``overwrite``;
    :class:`RecordingError` when ``rec`` has no derived data or an entry has no capture
    time."""
    rec, out = Path(rec), Path(out)
    if not rec.is_dir():
        raise RecordingError(f"{rec}: not a recording directory")
    check_new_mcap_path(out, overwrite=overwrite)
    damage: list[Damage] = []
    entries = load_derived(rec / "derived", damage)
    if not entries:
        raise RecordingError(f"{rec}: no derived data (derived/d-*.npz) to export")
    times, g, poses = _raw_context(rec, damage)
    truth = ((g.get("sectormap:session_config") or {}).get("truth") or {}).get("walls_m")
    truth_walls = tuple(float(w) for w in truth) if truth else None
    pose_of = {p.node_id: p for p in poses}

    stamped = []
    for e in entries:
        t = e.time_s if e.time_s is not None else times.get(e.session_seq)
        if t is None:
            raise RecordingError(f"{rec}: derived entry of node {e.node_id} sweep {e.sweep_id} "
                                 f"(session_seq {e.session_seq}) has no capture time: no "
                                 f"time_s and no raw sweep with that sequence number")
        stamped.append((float(t), e))

    ctx = foxglove.Context()
    kwargs = {} if cir_max_range_m is None else {"cir_max_range_m": cir_max_range_m}
    ch = FoxgloveChannels(ctx, **kwargs)
    writer = open_mcap_file(out, ctx, overwrite=overwrite)
    try:
        meta = {"software_version": software_version(), "recording": str(rec),
                "session_id": str(g.get("sectormap:session_id", "")),
                "entries": str(len(entries))}
        if truth_walls is not None:
            meta["truth_walls_m"] = json.dumps(list(truth_walls))
        writer.write_metadata("sectormap", meta)
        for t, e in stamped:
            ch.log_sweep(e.node_id, e.sweep_id, t, sector_echoes=e.sector_echoes, cir=e.cir,
                         room_map=e.room_map, pose=e.pose or pose_of.get(e.node_id),
                         truth_walls=truth_walls)
    finally:
        writer.close()
    return {"recording": str(rec), "mcap": str(out), "entries": len(entries),
            "messages": {t: n for t, n in ch.counts.items() if n},
            "first_s": stamped[0][0], "last_s": stamped[-1][0],
            "truth": truth_walls is not None,
            "damage": [d.to_dict() for d in damage]}
