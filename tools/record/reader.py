"""Reading recordings back: validation of every segment, then captures in recorded order.

See ``docs/formats.md`` for the layout; :mod:`.writer` for how a recording is committed.
"""

from __future__ import annotations

import hashlib
import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sigmf import SigMFFile
from sigmf.error import SigMFError

from sectormap.firmware_iface.base import Capture, CaptureFlags, RadioConfig
from sectormap.tools.record.derived import derived_summary
from sectormap.tools.record.errors import Damage, RecordingError
from sectormap.tools.record.files import read_json
from sectormap.tools.record.format import (
    COLLECTION_NAME,
    DATATYPE_TO_DTYPE,
    NOT_GOOD_FLAGS,
    RECORDING_SCHEMA,
    RECORDING_SCHEMA_VERSION,
    REQUIRED_ANNOTATION,
    REQUIRED_GLOBAL,
    SEGMENT_RE,
    UNKNOWN_SAMPLE_OFFSET,
    check_fields,
    check_layout,
    flag_names,
    iso_utc,
    radio_config,
)


@dataclass(frozen=True)
class SegmentInfo:
    """One node's SigMF recording inside a session directory."""

    node_id: int
    index: int
    meta_path: Path
    data_path: Path
    datatype: str
    sample_rate_hz: float
    sweeps: int
    samples: int
    data_bytes: int
    uncommitted_bytes: int
    complete: bool
    described_sweeps: int  # the sweeps its metadata describes (``sweeps``: those readable)
    global_info: dict = field(repr=False)
    annotations: tuple[dict, ...] = field(repr=False)


@dataclass(frozen=True)
class RecordedSweep:
    """One node's sweep read back: its captures in recorded order."""

    node_id: int
    sweep_id: int
    session_seq: int
    captures: tuple[Capture, ...]


class RecordingReader:
    """Validates a session directory (or one ``.sigmf-meta``) and yields its captures.

    By default every problem raises :class:`RecordingError` naming the file and the field:
    a missing or unreadable data file, data shorter than the metadata says (truncated), a
    field of the wrong type or value, a schema major version this software does not read, a
    stream the session's collection names but that is missing, a segment missing between
    two others, a dwell whose CRC-32 does not match its samples. Bytes after the last
    committed sweep (left by an interrupted session) are ignored and reported in
    :attr:`SegmentInfo.uncommitted_bytes`.

    With ``salvage`` the reader keeps what is intact instead: a segment that cannot be read
    is left out, a truncated data file is read up to its last whole sweep, a corrupt dwell
    drops its sweep, and each problem is added to :attr:`damage` (a :class:`Damage`:
    file, problem, what it costs) — ``sectormap info`` and ``replay`` read this way.
    :attr:`leftovers` lists temporary files an interrupted write left behind.
    """

    def __init__(self, path: str | os.PathLike, *, salvage: bool = False) -> None:
        self.salvage = salvage
        self.damage: list[Damage] = []
        p = Path(path)
        if p.is_dir():
            self.path = p
            metas = sorted(m for m in p.iterdir() if SEGMENT_RE.match(m.name))
            if not metas:
                raise RecordingError(f"{p} holds no sectormap SigMF recording "
                                     f"(no node<N>-<seg>.sigmf-meta files)")
        elif p.name.endswith(".sigmf-meta") or p.name.endswith(".sigmf-data"):
            meta = p.with_name(p.name[:-len(".sigmf-data")] + ".sigmf-meta") \
                if p.name.endswith(".sigmf-data") else p
            if not meta.is_file():
                raise RecordingError(f"metadata file {meta} does not exist")
            self.path = meta.parent
            metas = [meta]
        else:
            raise RecordingError(f"recording {p} does not exist or is not a session "
                                 f"directory or .sigmf-meta file")
        segments = []
        for m in metas:
            try:
                segments.append(self._read_segment(m))
            except RecordingError as exc:
                self._damaged(exc, m, "segment skipped: none of its sweeps is read")
        if not segments:
            raise RecordingError(f"{self.path}: no readable segment: " +
                                 "; ".join(str(d) for d in self.damage))
        self.segments: tuple[SegmentInfo, ...] = tuple(
            sorted(segments, key=lambda s: (s.node_id, s.index)))
        self.leftovers: tuple[Path, ...] = tuple(sorted(self.path.glob(".*.tmp")))
        if len(metas) > 1 or p.is_dir():
            self._check_streams()
        ids = {s.global_info.get("sectormap:session_id") for s in self.segments}
        if len(ids) > 1:
            raise RecordingError(f"{self.path} mixes segments of different sessions: "
                                 f"{sorted(str(i) for i in ids)}")

    # -- validation --------------------------------------------------------------------
    def _damaged(self, exc: RecordingError, path: Path, lost: str) -> None:
        """Raise ``exc`` (strict) or note it as damage (salvage)."""
        if not self.salvage:
            raise exc
        problem = str(exc)
        for prefix in (f"{path}: ", f"data file {path} "):  # the path is said once
            if problem.startswith(prefix):
                problem = problem[len(prefix):]
        self.damage.append(Damage(path, problem, lost))

    def _check_streams(self) -> None:
        """Every stream of the session is here: those the finalised collection names (with
        its metadata unchanged since, by the collection's hash), and no segment missing
        between two of one node."""
        coll_path = self.path / f"{COLLECTION_NAME}.sigmf-collection"
        if coll_path.exists():
            try:
                coll = read_json(coll_path)
                streams = coll["collection"]["core:streams"]
                named = {str(st["name"]): str(st["hash"]) for st in streams}
            except (RecordingError, KeyError, TypeError) as exc:
                self._damaged(RecordingError(f"{coll_path}: collection unreadable: {exc}"),
                              coll_path, "the list of the session's streams")
                named = {}
            read = {seg.meta_path.name[:-len(".sigmf-meta")]: seg for seg in self.segments}
            for name, digest in sorted(named.items()):
                meta = self.path / f"{name}.sigmf-meta"
                if not meta.exists():
                    self._damaged(RecordingError(
                        f"{meta}: missing, though the session's collection names it"), meta,
                        "every sweep of that segment")
                elif name in read and hashlib.sha512(meta.read_bytes()).hexdigest() != digest:
                    self._damaged(RecordingError(
                        f"{meta}: changed since the session was finalised (its SHA-512 "
                        f"differs from the collection's)"), meta,
                        "its metadata cannot be trusted")
        by_node: dict[int, list[int]] = {}
        for seg in self.segments:
            by_node.setdefault(seg.node_id, []).append(seg.index)
        for node, indices in sorted(by_node.items()):
            for gap in sorted(set(range(max(indices) + 1)) - set(indices)):
                meta = self.path / f"node{node}-{gap:03d}.sigmf-meta"
                if not any(d.path == meta for d in self.damage):
                    self._damaged(RecordingError(
                        f"{meta}: missing between the node's segments {sorted(indices)}"),
                        meta, "every sweep of that segment")

    def _read_segment(self, meta_path: Path) -> SegmentInfo:
        meta = read_json(meta_path)
        if not isinstance(meta, dict) or not isinstance(meta.get("global"), dict):
            raise RecordingError(f"{meta_path}: no 'global' object in the metadata")
        g = meta["global"]
        schema = g.get("sectormap:schema")
        if schema != RECORDING_SCHEMA:
            raise RecordingError(f"{meta_path}: sectormap:schema is {schema!r}, expected "
                                 f"{RECORDING_SCHEMA!r} (not a sectormap recording)")
        version = g.get("sectormap:schema_version")
        if not isinstance(version, str) or version.split(".")[0] != \
                RECORDING_SCHEMA_VERSION.split(".")[0]:
            raise RecordingError(
                f"{meta_path}: recording schema version {version!r} (written by sectormap "
                f"{g.get('sectormap:software_version', '?')}) cannot be read by this software, "
                f"which reads schema {RECORDING_SCHEMA_VERSION.split('.')[0]}.x")
        check_fields(g, REQUIRED_GLOBAL, f"{meta_path}: global")
        recipe = g.get("sectormap:cir_recipe")  # since 1.3; older files have none
        if recipe is not None and not isinstance(recipe, dict):
            raise RecordingError(f"{meta_path}: sectormap:cir_recipe must be an object, got "
                                 f"{recipe!r}"[:300])
        captures = meta.get("captures")
        if not isinstance(captures, list):
            raise RecordingError(f"{meta_path}: 'captures' must be a list")
        # the SigMF schema check of every entry costs ~50 µs each; entries are uniform, so
        # the schema checks the global object and the first entries, and the loops below
        # check every entry's fields
        self._sigmf_validate({"global": g, "captures": captures[:2],
                              "annotations": (meta.get("annotations") or [])[:2]}, meta_path)
        datatype = g["core:datatype"]
        if datatype not in DATATYPE_TO_DTYPE:
            raise RecordingError(f"{meta_path}: core:datatype {datatype!r} is not one this "
                                 f"software records (ci16_le or ci32_le)")
        rate = float(g["core:sample_rate"])
        if not rate > 0:
            raise RecordingError(f"{meta_path}: core:sample_rate must be > 0, got {rate!r}")
        radio = radio_config(g, meta_path)
        if rate != radio.sample_rate_hz:
            raise RecordingError(f"{meta_path}: core:sample_rate {rate:g} Hz differs from "
                                 f"sectormap:radio.sample_rate_hz {radio.sample_rate_hz:g} Hz")
        committed = g["sectormap:committed"]
        check_fields(committed, {"sweeps": int, "samples": int, "bytes": int},
                      f"{meta_path}: sectormap:committed")
        annotations = meta.get("annotations")
        if not isinstance(annotations, list):
            raise RecordingError(f"{meta_path}: 'annotations' must be a list")
        sample_size = 2 * DATATYPE_TO_DTYPE[datatype].itemsize
        if len(captures) != len(annotations):
            raise RecordingError(f"{meta_path}: {len(captures)} capture segments but "
                                 f"{len(annotations)} annotations (one each per dwell)")
        expected_start = 0
        for i, a in enumerate(annotations):
            where = f"{meta_path}: annotations[{i}]"
            if not isinstance(a, dict):
                raise RecordingError(f"{where} must be an object")
            check_fields(a, REQUIRED_ANNOTATION, where)
            if a["core:sample_start"] != expected_start:
                raise RecordingError(f"{where}: core:sample_start is {a['core:sample_start']}, "
                                     f"expected {expected_start} (dwells must be contiguous)")
            c = captures[i]
            offset = a["sectormap:sample_offset"]
            if not isinstance(c, dict) or c.get("core:sample_start") != a["core:sample_start"] \
                    or c.get("core:global_index", UNKNOWN_SAMPLE_OFFSET) != offset \
                    or isinstance(c.get("core:global_index"), bool) \
                    or not isinstance(c.get("core:global_index", 0), int):
                raise RecordingError(f"{meta_path}: captures[{i}] must have core:sample_start "
                                     f"{a['core:sample_start']} and core:global_index equal to "
                                     f"sectormap:sample_offset {offset} (absent when it is "
                                     f"{UNKNOWN_SAMPLE_OFFSET}, unknown), got {c!r}"[:300])
            check_layout(a, datatype, radio, where)
            if a["sectormap:node_id"] != g["sectormap:node_id"]:
                raise RecordingError(f"{where}: sectormap:node_id {a['sectormap:node_id']} "
                                     f"differs from the recording's {g['sectormap:node_id']}")
            expected_start += a["core:sample_count"]
        if expected_start != committed["samples"] or \
                expected_start * sample_size != committed["bytes"]:
            raise RecordingError(
                f"{meta_path}: sectormap:committed says {committed['samples']} samples / "
                f"{committed['bytes']} bytes but the annotations cover {expected_start} samples")
        data_path = meta_path.with_name(meta_path.name[:-len(".sigmf-meta")] + ".sigmf-data")
        try:
            size = data_path.stat().st_size
        except FileNotFoundError as exc:
            raise RecordingError(f"data file {data_path} is missing (metadata {meta_path} "
                                 f"refers to it)") from exc
        except OSError as exc:
            raise RecordingError(f"cannot read {data_path}: {exc.strerror or exc}") from exc
        sweeps = len({(a["sectormap:sweep_id"], a["sectormap:session_seq"]) for a in annotations})
        if sweeps != committed["sweeps"]:
            raise RecordingError(f"{meta_path}: sectormap:committed says {committed['sweeps']} "
                                 f"sweeps but the annotations hold {sweeps}")
        complete = bool(g.get("sectormap:complete", False))
        data_bytes = committed["bytes"]
        if size < committed["bytes"]:
            exc = RecordingError(
                f"data file {data_path} is truncated: {size} bytes, the metadata describes "
                f"{committed['bytes']} bytes ({committed['sweeps']} sweeps)")
            annotations = _whole_sweeps(annotations, size // sample_size)
            kept = len({a["sectormap:session_seq"] for a in annotations})
            self._damaged(exc, data_path, f"{committed['sweeps'] - kept} of its "
                          f"{committed['sweeps']} sweeps, those after the last whole one")
            sweeps, complete = kept, False
            data_bytes = size = sum(a["core:sample_count"] for a in annotations) * sample_size
        elif complete and size != committed["bytes"]:
            self._damaged(RecordingError(
                f"data file {data_path} is {size} bytes but the finalised metadata describes "
                f"{committed['bytes']} bytes"), data_path, "nothing: the bytes after the "
                "described ones are ignored")
        m = SEGMENT_RE.match(meta_path.name)
        index = int(m.group(2)) if m else int(g.get("sectormap:segment", 0))
        return SegmentInfo(node_id=g["sectormap:node_id"], index=index, meta_path=meta_path,
                           data_path=data_path, datatype=datatype, sample_rate_hz=rate,
                           sweeps=sweeps, samples=data_bytes // sample_size,
                           data_bytes=data_bytes,
                           uncommitted_bytes=max(0, size - data_bytes), complete=complete,
                           described_sweeps=committed["sweeps"],
                           global_info=g, annotations=tuple(annotations))

    @staticmethod
    def _sigmf_validate(meta: dict, meta_path: Path) -> None:
        """Check the core fields against the SigMF schema with the ``sigmf`` package."""
        import warnings


        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                SigMFFile(metadata=meta).validate()
        except SigMFError as exc:
            raise RecordingError(f"{meta_path}: SigMF metadata invalid: "
                                 f"{str(exc).splitlines()[0]}") from exc
        except Exception as exc:  # jsonschema raises its own ValidationError type
            if type(exc).__name__ != "ValidationError":
                raise
            path = "/".join(str(p) for p in getattr(exc, "absolute_path", []))
            raise RecordingError(f"{meta_path}: SigMF metadata invalid at {path or 'top'}: "
                                 f"{getattr(exc, 'message', exc)}") from exc

    # -- access ------------------------------------------------------------------------
    @property
    def global_info(self) -> dict:
        """Global metadata of the first segment (the session-wide fields are equal in all)."""
        return self.segments[0].global_info

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(sorted({s.node_id for s in self.segments}))

    @property
    def complete(self) -> bool:
        """True when the session was finalised (closed normally) and nothing of it is
        missing or damaged."""
        return all(s.complete for s in self.segments) and not self.damage

    def radio(self) -> RadioConfig:
        """The session's radio settings (validated when the recording was opened)."""
        return radio_config(self.global_info, self.segments[0].meta_path)

    def sweeps(self, node_id: int | None = None) -> Iterator[RecordedSweep]:
        """Sweeps in the order they were recorded (session sequence), both nodes interleaved."""
        items: list[tuple[int, SegmentInfo, list[dict]]] = []
        for seg in self.segments:
            if node_id is not None and seg.node_id != node_id:
                continue
            groups: dict[int, list[dict]] = {}
            for a in seg.annotations:
                groups.setdefault(a["sectormap:session_seq"], []).append(a)
            items.extend((seq, seg, annots) for seq, annots in groups.items())
        items.sort(key=lambda t: t[0])
        for seq, seg, annots in items:
            try:
                caps = tuple(self._capture(seg, a) for a in annots)
            except RecordingError as exc:
                self._damaged(exc, seg.data_path,
                              f"sweep {annots[0]['sectormap:sweep_id']} of node {seg.node_id}")
                continue
            yield RecordedSweep(node_id=seg.node_id, sweep_id=caps[0].sweep_id,
                                session_seq=seq, captures=caps)

    def captures(self) -> Iterator[Capture]:
        """Every capture, in recorded order."""
        for sweep in self.sweeps():
            yield from sweep.captures

    def _capture(self, seg: SegmentInfo, a: dict) -> Capture:
        dtype = DATATYPE_TO_DTYPE[seg.datatype]
        count = a["core:sample_count"]
        offset = a["core:sample_start"] * 2 * dtype.itemsize
        try:
            with open(seg.data_path, "rb") as fp:
                fp.seek(offset)
                raw = fp.read(count * 2 * dtype.itemsize)
        except OSError as exc:
            raise RecordingError(f"cannot read {seg.data_path}: {exc.strerror or exc}") from exc
        if len(raw) != count * 2 * dtype.itemsize:
            raise RecordingError(f"data file {seg.data_path} is truncated at sample "
                                 f"{a['core:sample_start']} (changed while reading?)")
        crc = a.get("sectormap:crc32")
        if crc is not None and zlib.crc32(raw) != crc:
            raise RecordingError(
                f"{seg.data_path}: the dwell of node {a['sectormap:node_id']} sweep "
                f"{a['sectormap:sweep_id']} sector {a['sectormap:sector']} (samples "
                f"{a['core:sample_start']}…) fails its CRC-32: the data is corrupt")
        samples = np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("="))
        samples = samples.reshape(count, 2)
        fmt = "ci16" if seg.datatype == "ci16_le" else "ci32"
        try:
            flags = CaptureFlags(a["sectormap:flags"])
        except ValueError as exc:
            raise RecordingError(f"{seg.meta_path}: sectormap:flags "
                                 f"{a['sectormap:flags']!r} is not a valid flag set") from exc
        return Capture(node_id=a["sectormap:node_id"], sector=a["sectormap:sector"],
                       sweep_id=a["sectormap:sweep_id"], capture_id=a["sectormap:capture_id"],
                       sample_offset=a["sectormap:sample_offset"],
                       timestamp_s=float(a["sectormap:timestamp_s"]),
                       sample_rate_hz=seg.sample_rate_hz, format=fmt,
                       period_length=a["sectormap:period_length"],
                       periods=a["sectormap:periods"],
                       discard_periods=a["sectormap:discard_periods"],
                       full_scale=float(a["sectormap:full_scale"]), samples=samples,
                       flags=flags)

    def verify_checksums(self, *, dwells: bool = True) -> None:
        """Check every dwell against its ``sectormap:crc32`` (schema 1.1), which names the
        corrupt sweep and sector, and every finalised data file against its
        ``core:sha512``. A mismatch raises :class:`RecordingError` (strict) or is added to
        :attr:`damage` (salvage). ``dwells=False`` skips the per-dwell check (done anyway
        as :meth:`sweeps` reads them) and hashes only the files whose dwells carry no CRC
        (recordings of schema 1.0)."""
        for seg in self.segments:
            sample_size = 2 * DATATYPE_TO_DTYPE[seg.datatype].itemsize
            has_crc = all("sectormap:crc32" in a for a in seg.annotations)
            bad_dwell = False
            with _open_data(seg) as fp:
                for a in seg.annotations if dwells else ():
                    crc = a.get("sectormap:crc32")
                    if crc is None:
                        continue
                    fp.seek(a["core:sample_start"] * sample_size)
                    if zlib.crc32(fp.read(a["core:sample_count"] * sample_size)) != crc:
                        bad_dwell = True
                        self._damaged(RecordingError(
                            f"{seg.data_path}: the dwell of node {a['sectormap:node_id']} "
                            f"sweep {a['sectormap:sweep_id']} sector {a['sectormap:sector']} "
                            f"fails its CRC-32: the data is corrupt"), seg.data_path,
                            f"sweep {a['sectormap:sweep_id']} of node {seg.node_id}")
            want = seg.global_info.get("core:sha512")
            if want is None or not seg.complete or bad_dwell or (has_crc and not dwells):
                continue
            h = hashlib.sha512()
            with _open_data(seg) as fp:
                for chunk in iter(lambda fp=fp: fp.read(1 << 20), b""):
                    h.update(chunk)
            if h.hexdigest() != want:
                self._damaged(RecordingError(f"data file {seg.data_path} does not match its "
                                             f"core:sha512 (modified or corrupted)"),
                              seg.data_path, "its samples cannot be trusted")

    def info(self) -> dict:
        """A JSON-ready summary: nodes, sweeps, duration, sizes, radio, completeness."""
        g = self.global_info
        nodes: dict[str, dict] = {}
        t_first, t_last = None, None
        for seg in self.segments:
            n = nodes.setdefault(str(seg.node_id), {
                "sweeps": 0, "captures": 0, "segments": 0, "data_bytes": 0,
                "uncommitted_bytes": 0, "datatypes": [], "flagged_captures": 0,
                "flag_counts": {},
                "pose": g.get("sectormap:node_pose") if seg is self.segments[0]
                else seg.global_info.get("sectormap:node_pose")})
            n["sweeps"] += seg.sweeps
            n["captures"] += len(seg.annotations)
            n["segments"] += 1
            n["data_bytes"] += seg.data_bytes
            n["uncommitted_bytes"] += seg.uncommitted_bytes
            if seg.datatype not in n["datatypes"]:
                n["datatypes"].append(seg.datatype)
            n["flagged_captures"] += sum(1 for a in seg.annotations
                                         if a["sectormap:flags"] & NOT_GOOD_FLAGS)
            for a in seg.annotations:
                for name in flag_names(a["sectormap:flags"]):
                    n["flag_counts"][name] = n["flag_counts"].get(name, 0) + 1
            for a in seg.annotations:
                ts = float(a["sectormap:timestamp_s"])
                t_first = ts if t_first is None else min(t_first, ts)
                t_last = ts if t_last is None else max(t_last, ts)
        return {
            "path": str(self.path),
            "session_id": g.get("sectormap:session_id"),
            "schema_version": g.get("sectormap:schema_version"),
            "software_version": g.get("sectormap:software_version"),
            "complete": self.complete,
            "nodes": nodes,
            "sweeps": sum(s.sweeps for s in self.segments),
            "duration_s": (t_last - t_first) if t_first is not None else 0.0,
            "start_utc": iso_utc(t_first) if t_first is not None else None,
            "data_bytes": sum(s.data_bytes for s in self.segments),
            "radio": g.get("sectormap:radio"),
            "sequence": g.get("sectormap:sequence"),
            "calibration": _calibration_summary(g.get("sectormap:calibration")),
            "derived": derived_summary(self.path / "derived",
                                       self.damage if self.salvage else None),
            "damage": [d.to_dict() for d in self.damage],
            "leftover_files": [str(q) for q in self.leftovers],
        }


def _calibration_summary(ref: object) -> object:
    """Per node: where the calibration came from and its key figures (not the templates)."""
    if not isinstance(ref, dict):
        return ref
    out: dict[str, object] = {}
    for node, r in ref.items():
        if not isinstance(r, dict):
            out[node] = r
            continue
        cal = r.get("calibration") if isinstance(r.get("calibration"), dict) else {}
        out[node] = {key: v for key, v in {
            "source": r.get("source"), "path": r.get("path"), "device": cal.get("device"),
            "system_delay_s": cal.get("system_delay_s"),
            "system_delay_method": cal.get("system_delay_method"),
            "gain_calibrated": cal.get("gain_calibrated")}.items() if v is not None}
    return out


def _open_data(seg: SegmentInfo):  # noqa: ANN202 - a binary file object
    """Open a segment's data file; :class:`RecordingError` naming it when that fails."""
    try:
        return open(seg.data_path, "rb")  # noqa: SIM115 - the caller's with closes it
    except OSError as exc:
        raise RecordingError(f"cannot read {seg.data_path}: {exc.strerror or exc}") from exc


def _whole_sweeps(annotations: list[dict], samples: int) -> list[dict]:
    """The leading annotations of the sweeps that lie wholly within the first ``samples``
    samples of a data file (a sweep's dwells are contiguous and in order)."""
    end_of: dict[int, int] = {}
    for a in annotations:
        seq = a["sectormap:session_seq"]
        end_of[seq] = max(end_of.get(seq, 0), a["core:sample_start"] + a["core:sample_count"])
    whole = {seq for seq, end in end_of.items() if end <= samples}
    return [a for a in annotations if a["sectormap:session_seq"] in whole]
