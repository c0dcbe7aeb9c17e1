"""Field-session recordings: raw captures as SigMF, derived data beside them.

A recording is a directory (see ``docs/formats.md``)::

    REC/
      node1-000.sigmf-meta  node1-000.sigmf-data     one SigMF recording per node and segment
      node2-000.sigmf-meta  node2-000.sigmf-data
      ...
      session.sigmf-collection                       written when the session is finalised
      derived/d-000000.npz ...                       CIRs, echoes and maps (:mod:`.recording_derived`)

Each node gets its own SigMF recordings because each node has its own sample counter
(``core:global_index`` is only meaningful within one device's sample stream) and its own
antenna; a SigMF collection groups them. A segment holds one datatype (``ci16_le`` for raw
periods, ``ci32_le`` for on-device accumulation) and one sample rate; a sweep in another
format or at another rate starts a new segment, and so does reaching
``sweeps_per_segment`` (this bounds the size of the metadata rewritten after each sweep).

Commit policy, after every completed sweep of a node: append the sweep's samples to the
segment's ``.sigmf-data`` (``os.write``), ``fsync`` it, write the whole ``.sigmf-meta`` to a
temporary file in the same directory, ``fsync`` it, ``os.replace`` it over the old one and
``fsync`` the directory. A process killed at any moment therefore leaves a metadata file
that describes exactly the sweeps committed so far, and a data file that holds at least
those samples (a killed append leaves extra bytes after the last committed sweep; readers
ignore them). The data file's SHA-512 goes into the metadata only when the session is
finalised, so sigmf's own reader opens an interrupted recording without a checksum error.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import errno
import hashlib
import json
import logging
import os
import re
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from sectormap.firmware_iface import constants as k
from sectormap.firmware_iface.capture import BAD_CAPTURE_FLAGS, Capture, CaptureFlags
from sectormap.firmware_iface.errors import RecordingError
from sectormap.firmware_iface.radio import RadioConfig

log = logging.getLogger(__name__)

# Schema of the sectormap fields inside the SigMF metadata. Readers accept the same major
# version and refuse any other; bump the minor version for additive changes only.
RECORDING_SCHEMA = "sectormap.recording"
RECORDING_SCHEMA_VERSION = "1.0"
SECTORMAP_EXTENSION = {"name": "sectormap", "version": "1.0.0", "optional": True}
ANTENNA_EXTENSION = {"name": "antenna", "version": "1.0.0", "optional": True}
DEFAULT_SWEEPS_PER_SEGMENT = 256  # ~13 s of one node at 20 sweeps/s; bounds meta rewrites
COLLECTION_NAME = "session"
UNKNOWN_SAMPLE_OFFSET = -1  # Capture.sample_offset when no frame header of the dwell arrived

_FORMAT_TO_DATATYPE = {"ci16": "ci16_le", "ci32": "ci32_le"}
_DATATYPE_TO_DTYPE = {"ci16_le": np.dtype("<i2"), "ci32_le": np.dtype("<i4")}
_NOT_GOOD_FLAGS = int(BAD_CAPTURE_FLAGS | CaptureFlags.SECTOR_UNVERIFIED)  # as Capture.good
_SEGMENT_RE = re.compile(r"^node(\d+)-(\d{3,})\.sigmf-meta$")


def _iso_utc(timestamp_s: float) -> str:
    """ISO 8601 UTC with microseconds, as SigMF's ``core:datetime`` wants it."""
    t = dt.datetime.fromtimestamp(timestamp_s, tz=dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _flag_names(flags: int) -> list[str]:
    return [f.name for f in CaptureFlags if f and (flags & f) == f and f.name]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[BinaryIO], object], *, durable: bool) -> None:
    """Write ``path`` through ``write(binary file)`` into a temporary file in the same
    directory, then ``os.replace`` it into place: the file is either the old or the new
    complete version. With ``durable`` the file and then the directory are ``fsync``ed.
    Raises :class:`RecordingError` naming the file; no temporary file is left behind."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as fp:
            write(fp)
            fp.flush()
            if durable:
                os.fsync(fp.fileno())
        os.replace(tmp, path)
        if durable:
            _fsync_dir(path.parent)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise RecordingError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _atomic_write_text(path: Path, text: str, *, durable: bool) -> None:
    """:func:`atomic_write` of UTF-8 ``text``."""
    atomic_write(path, lambda fp: fp.write(text.encode("utf-8")), durable=durable)


def create_recording_dir(path: str | os.PathLike) -> Path:
    """Create a new, empty recording directory; refuse one that already exists.

    A session never overwrites an earlier recording: ``os.mkdir`` fails atomically when the
    name is taken. Raises :class:`RecordingError` naming the path.
    """
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.mkdir()
    except FileExistsError as exc:
        raise RecordingError(
            f"recording {p} already exists; refusing to overwrite it (choose another --record "
            f"path, or use {next_free_path(p)})") from exc
    except OSError as exc:
        raise RecordingError(f"cannot create recording directory {p}: "
                             f"{exc.strerror or exc}") from exc
    return p


def check_new_recording_path(path: str | os.PathLike) -> Path:
    """Raise :class:`RecordingError` now if ``path`` exists or its parent is not a
    directory, before a session spends time opening devices (the recorder repeats the
    check atomically when it creates the directory)."""
    p = Path(path)
    if p.exists():
        raise RecordingError(
            f"recording {p} already exists; refusing to overwrite it (choose another --record "
            f"path, or use {next_free_path(p)})")
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise RecordingError(f"cannot create recording directory {p}: {parent} is not a "
                             f"directory")
    return p


def next_free_path(path: str | os.PathLike) -> Path:
    """``path`` if free, else the first free ``path-2``, ``path-3``, … (a suggestion only)."""
    p = Path(path)
    if not p.exists():
        return p
    n = 2
    while True:
        candidate = p.with_name(f"{p.name}-{n}")
        if not candidate.exists():
            return candidate
        n += 1


# --------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------
@dataclass
class _Segment:
    """One SigMF recording being written: a data file and its metadata in memory."""

    meta_path: Path
    data_path: Path
    fd: int
    datatype: str
    sample_rate_hz: float
    global_info: dict
    captures_json: list[str] = field(default_factory=list)
    annotations_json: list[str] = field(default_factory=list)
    committed_bytes: int = 0
    committed_samples: int = 0
    committed_sweeps: int = 0
    sweep_ids: list[int] = field(default_factory=list)
    sha512: hashlib._Hash = field(default_factory=hashlib.sha512)  # type: ignore[name-defined]
    closed: bool = False


class _NodeStream:
    """All segments of one node."""

    def __init__(self, recorder: SessionRecorder, node_id: int) -> None:
        self.recorder = recorder
        self.node_id = node_id
        self.segments: list[_Segment] = []

    @property
    def current(self) -> _Segment | None:
        seg = self.segments[-1] if self.segments else None
        return None if seg is None or seg.closed else seg


class SessionRecorder:
    """Records the raw captures of a two-node session as SigMF, one sweep at a time.

    Parameters (all stored in every segment's global metadata):

    * ``path``: the recording directory, created here; an existing one is refused.
    * ``radio``: the :class:`RadioConfig` of the session (frequency, rate, bandwidth, gains).
    * ``sequence``: the sounding-sequence definition (a JSON-ready dict from the DSP layer).
    * ``poses``: node poses in node 1's frame, ``{node_id: NodePose-like}``.
    * ``calibration``: a reference to the calibration in use (path, digest, …) or ``None``.
    * ``session_config``: the effective session configuration (JSON-ready dict).
    * ``durable``: ``fsync`` data, metadata and directory at every commit (power-loss
      safety). Without it a commit still survives SIGKILL of this process, not an OS crash.
    * ``extra_global``: more ``sectormap:`` fields for the global metadata (JSON-ready).
    * ``antenna``: the sector antennas actually used, ``{"gain_dbi", "beamwidth_deg",
      "elevation_beamwidth_deg"}`` (e.g. a simulated scene's override); missing keys are
      the design defaults of :mod:`sectormap.firmware_iface.constants`.

    Use as a context manager or call :meth:`close`; :meth:`write_sweep` commits one node's
    sweep. Any I/O failure raises :class:`RecordingError` naming the file; the committed
    sweeps stay readable and the recorder refuses further writes.
    """

    def __init__(self, path: str | os.PathLike, *, radio: RadioConfig,
                 sequence: Mapping | None = None, poses: Mapping[int, object] | None = None,
                 calibration: Mapping | None = None, session_config: Mapping | None = None,
                 description: str = "", durable: bool = True,
                 sweeps_per_segment: int = DEFAULT_SWEEPS_PER_SEGMENT,
                 derived_flush_entries: int | None = None,
                 extra_global: Mapping[str, object] | None = None,
                 antenna: Mapping[str, float] | None = None) -> None:
        from .cli import software_version
        from .recording_derived import DEFAULT_FLUSH_ENTRIES, DerivedWriter

        for key in extra_global or {}:
            if not key.startswith("sectormap:"):
                raise RecordingError(f"extra global field {key!r} must be in the sectormap: "
                                     f"namespace")
        if not (isinstance(sweeps_per_segment, int) and sweeps_per_segment >= 1):
            raise RecordingError(f"sweeps_per_segment must be an integer >= 1, got "
                                 f"{sweeps_per_segment!r}")
        self.path = create_recording_dir(path)
        self.radio = radio
        self.durable = durable
        self.sweeps_per_segment = sweeps_per_segment
        self.session_id = uuid.uuid4().hex
        self.software_version = software_version()
        self._session_seq = 0
        self._streams: dict[int, _NodeStream] = {}
        self._failed: RecordingError | None = None
        self._closed = False
        self.bytes_written = 0
        self._common_global = {
            "core:description": description or "sectormap field session",
            "core:recorder": f"sectormap {self.software_version}",
            "core:hw": "sectormap two-node full-duplex sector radio",
            "core:num_channels": 1,
            "core:extensions": [dict(ANTENNA_EXTENSION), dict(SECTORMAP_EXTENSION)],
            "antenna:type": "switched sector array",
            **_antenna_fields(antenna),
            "sectormap:schema": RECORDING_SCHEMA,
            "sectormap:schema_version": RECORDING_SCHEMA_VERSION,
            "sectormap:software_version": self.software_version,
            "sectormap:session_id": self.session_id,
            "sectormap:radio": dataclasses.asdict(radio),
            "sectormap:sequence": _jsonable(dict(sequence or {}), "sequence"),
            "sectormap:calibration": _jsonable(None if calibration is None
                                               else dict(calibration), "calibration"),
            "sectormap:poses": [_pose_dict(nid, p) for nid, p in sorted((poses or {}).items())],
            "sectormap:session_config": _jsonable(dict(session_config or {}), "session_config"),
            "sectormap:n_sectors": k.N_SECTORS,
            "sectormap:sector_spacing_deg": k.SECTOR_SPACING_DEG,
            **{key: _jsonable(v, key) for key, v in (extra_global or {}).items()},
        }
        self.derived = DerivedWriter(
            self.path / "derived",
            flush_entries=derived_flush_entries or DEFAULT_FLUSH_ENTRIES,
            durable=durable, software_version=self.software_version,
            session_id=self.session_id)
        log.info("recording session %s to %s", self.session_id, self.path)

    # -- context manager ---------------------------------------------------------------
    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- writing -----------------------------------------------------------------------
    def write_sweep(self, captures: Iterable[Capture]) -> int:
        """Append and commit one node's sweep (its sector dwells, in order).

        Returns the session sequence number given to the sweep (the order in which sweeps
        of both nodes were recorded, used by replay). Raises :class:`RecordingError` for
        an invalid sweep (empty, mixed nodes or sweep ids, wrong sample shape/dtype) or an
        I/O failure; nothing of a failed sweep becomes part of the recording.
        """
        if self._closed:
            raise RecordingError(f"recording {self.path} is closed")
        if self._failed is not None:
            raise RecordingError(f"recording {self.path} stopped after an earlier error: "
                                 f"{self._failed}")
        caps = list(captures)
        _check_sweep(caps, self.radio)
        node_id = caps[0].node_id
        stream = self._streams.setdefault(node_id, _NodeStream(self, node_id))
        datatype = _FORMAT_TO_DATATYPE[caps[0].format]
        rate = float(caps[0].sample_rate_hz)
        seg = stream.current
        if seg is None or seg.datatype != datatype or seg.sample_rate_hz != rate or \
                seg.committed_sweeps >= self.sweeps_per_segment:
            if seg is not None:
                self._finish_segment(seg)
            seg = self._open_segment(stream, datatype, rate)
        seq = self._session_seq
        try:
            self._append(seg, caps, seq)
        except RecordingError as exc:
            self._failed = exc
            raise
        self._session_seq += 1
        return seq

    def write_derived(self, node_id: int, sweep_id: int, session_seq: int, cir: object = None,
                      sector_echoes: object = None, room_map: object = None) -> None:
        """Buffer the derived data of one processed sweep (see :mod:`.recording_derived`)."""
        try:
            self.derived.add(node_id=node_id, sweep_id=sweep_id, session_seq=session_seq,
                             cir=cir, sector_echoes=sector_echoes, room_map=room_map)
        except RecordingError as exc:
            self._failed = exc
            raise

    def close(self) -> None:
        """Finalise: flush derived data, add data checksums, write the SigMF collection."""
        if self._closed:
            return
        self._closed = True
        errors: list[RecordingError] = []
        try:
            self.derived.close()
        except RecordingError as exc:
            errors.append(exc)
        for stream in self._streams.values():
            seg = stream.current
            if seg is not None:
                try:
                    self._finish_segment(seg, final=self._failed is None)
                except RecordingError as exc:
                    errors.append(exc)
        if self._failed is None and not errors:
            try:
                self._write_collection()
            except RecordingError as exc:
                errors.append(exc)
        log.info("recording %s closed: %d bytes", self.path, self.bytes_written)
        if errors:
            raise errors[0]

    @property
    def sweeps_written(self) -> int:
        """Committed sweeps of all nodes."""
        return self._session_seq

    # -- internals ---------------------------------------------------------------------
    def _open_segment(self, stream: _NodeStream, datatype: str, rate: float) -> _Segment:
        index = len(stream.segments)
        base = self.path / f"node{stream.node_id}-{index:03d}"
        meta_path = base.with_name(base.name + ".sigmf-meta")
        data_path = base.with_name(base.name + ".sigmf-data")
        try:
            fd = os.open(data_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except OSError as exc:
            err = RecordingError(f"cannot create {data_path}: {exc.strerror or exc}")
            self._failed = err
            raise err from exc
        pose = next((p for p in self._common_global["sectormap:poses"]
                     if p["node_id"] == stream.node_id), None)
        global_info = dict(self._common_global)
        global_info.update({
            "core:datatype": datatype,
            "core:sample_rate": rate,
            "sectormap:node_id": stream.node_id,
            "sectormap:node_pose": pose,
            "sectormap:segment": index,
            "sectormap:complete": False,
        })
        seg = _Segment(meta_path=meta_path, data_path=data_path, fd=fd, datatype=datatype,
                       sample_rate_hz=rate, global_info=global_info)
        stream.segments.append(seg)
        try:
            self._write_meta(seg)
        except RecordingError as exc:
            self._failed = exc
            raise
        return seg

    def _append(self, seg: _Segment, caps: list[Capture], seq: int) -> None:
        dtype = _DATATYPE_TO_DTYPE[seg.datatype]
        blobs = [np.ascontiguousarray(c.samples, dtype=dtype).tobytes() for c in caps]
        start_bytes = seg.committed_bytes
        try:
            for blob in blobs:
                view = memoryview(blob)
                while view:
                    n = os.write(seg.fd, view)
                    view = view[n:]
            if self.durable:
                os.fsync(seg.fd)
        except OSError as exc:
            self._rollback(seg, start_bytes)
            raise RecordingError(f"cannot write {seg.data_path}: {exc.strerror or exc} "
                                 f"(the {seg.committed_sweeps} sweeps committed before are "
                                 f"intact)") from exc
        new_caps: list[str] = []
        new_annots: list[str] = []
        sample_start = seg.committed_samples
        carrier = float(self.radio.carrier_hz)
        half_bw = float(self.radio.bandwidth_hz) / 2.0
        pose = seg.global_info.get("sectormap:node_pose") or {}
        heading = float(pose.get("heading_deg", 0.0))
        for c, blob in zip(caps, blobs, strict=True):
            n_samples = len(blob) // (2 * dtype.itemsize)
            air_samples = (c.discard_periods + c.periods) * c.period_length
            azimuth = (c.sector * k.SECTOR_SPACING_DEG) % 360.0
            segment = {"core:sample_start": sample_start}
            if c.sample_offset >= 0:  # unknown (-1): SigMF's optional global index omitted
                segment["core:global_index"] = int(c.sample_offset)
            segment["core:frequency"] = carrier
            segment["core:datetime"] = _iso_utc(c.timestamp_s - air_samples / c.sample_rate_hz)
            new_caps.append(json.dumps(segment))
            new_annots.append(json.dumps({
                "core:sample_start": sample_start,
                "core:sample_count": n_samples,
                "core:freq_lower_edge": carrier - half_bw,
                "core:freq_upper_edge": carrier + half_bw,
                "core:label": f"node{c.node_id} sweep{c.sweep_id} sector{c.sector}",
                "antenna:azimuth_angle": azimuth,
                "antenna:elevation_angle": 0.0,
                "sectormap:node_id": int(c.node_id),
                "sectormap:sweep_id": int(c.sweep_id),
                "sectormap:sector": int(c.sector),
                "sectormap:capture_id": int(c.capture_id),
                "sectormap:session_seq": seq,
                "sectormap:sample_offset": int(c.sample_offset),
                "sectormap:timestamp_s": float(c.timestamp_s),
                "sectormap:period_length": int(c.period_length),
                "sectormap:periods": int(c.periods),
                "sectormap:discard_periods": int(c.discard_periods),
                "sectormap:full_scale": float(c.full_scale),
                "sectormap:flags": int(c.flags),
                "sectormap:flag_names": _flag_names(int(c.flags)),
                "sectormap:azimuth_room_deg": (azimuth + heading) % 360.0,
            }))
            sample_start += n_samples
        old_state = (seg.committed_bytes, seg.committed_samples, seg.committed_sweeps)
        seg.captures_json.extend(new_caps)
        seg.annotations_json.extend(new_annots)
        seg.committed_bytes += sum(len(b) for b in blobs)
        seg.committed_samples = sample_start
        seg.committed_sweeps += 1
        seg.sweep_ids.append(int(caps[0].sweep_id))
        try:
            self._write_meta(seg)
        except RecordingError:
            del seg.captures_json[-len(new_caps):]
            del seg.annotations_json[-len(new_annots):]
            seg.sweep_ids.pop()
            seg.committed_bytes, seg.committed_samples, seg.committed_sweeps = old_state
            self._rollback(seg, start_bytes)
            raise
        for blob in blobs:
            seg.sha512.update(blob)
        self.bytes_written += seg.committed_bytes - start_bytes

    def _rollback(self, seg: _Segment, length: int) -> None:
        """Cut an uncommitted tail off the data file (best effort: readers ignore it anyway)."""
        try:
            os.ftruncate(seg.fd, length)
        except OSError:
            log.warning("could not truncate %s back to %d bytes", seg.data_path, length)

    def _write_meta(self, seg: _Segment, *, sha512: str | None = None) -> None:
        g = dict(seg.global_info)
        g["sectormap:committed"] = {"sweeps": seg.committed_sweeps,
                                    "samples": seg.committed_samples,
                                    "bytes": seg.committed_bytes,
                                    "first_sweep_id": seg.sweep_ids[0] if seg.sweep_ids else None,
                                    "last_sweep_id": seg.sweep_ids[-1] if seg.sweep_ids else None}
        if sha512 is not None:
            g["core:sha512"] = sha512
        g["core:version"] = _sigmf_spec_version()
        text = ('{"global": ' + json.dumps(g, sort_keys=True)
                + ',\n "captures": [\n' + ",\n".join(seg.captures_json)
                + '],\n "annotations": [\n' + ",\n".join(seg.annotations_json) + "]}\n")
        _atomic_write_text(seg.meta_path, text, durable=self.durable)

    def _finish_segment(self, seg: _Segment, *, final: bool = True) -> None:
        if seg.closed:
            return
        seg.closed = True
        try:
            os.close(seg.fd)
        except OSError as exc:
            raise RecordingError(f"cannot close {seg.data_path}: {exc.strerror}") from exc
        if final:
            seg.global_info["sectormap:complete"] = True
            self._write_meta(seg, sha512=seg.sha512.hexdigest())

    def _write_collection(self) -> None:
        streams = []
        for stream in self._streams.values():
            for seg in stream.segments:
                digest = hashlib.sha512(seg.meta_path.read_bytes()).hexdigest()
                streams.append({"name": seg.meta_path.name[:-len(".sigmf-meta")],
                                "hash": digest})
        coll = {"collection": {
            "core:version": _sigmf_spec_version(),
            "core:description": self._common_global["core:description"],
            "core:extensions": [dict(SECTORMAP_EXTENSION)],
            "core:streams": streams,
            "sectormap:schema": RECORDING_SCHEMA,
            "sectormap:schema_version": RECORDING_SCHEMA_VERSION,
            "sectormap:session_id": self.session_id,
        }}
        _atomic_write_text(self.path / f"{COLLECTION_NAME}.sigmf-collection",
                           json.dumps(coll, indent=2) + "\n", durable=self.durable)


_ANTENNA_KEYS = {  # SessionRecorder(antenna=...) key -> (SigMF antenna field, default)
    "gain_dbi": ("antenna:gain", k.DEFAULT_SECTOR_PEAK_GAIN_DBI),
    "beamwidth_deg": ("antenna:horizontal_beam_width", k.DEFAULT_SECTOR_BEAMWIDTH_DEG),
    "elevation_beamwidth_deg": ("antenna:vertical_beam_width",
                                k.DEFAULT_ELEVATION_BEAMWIDTH_DEG),
}


def _antenna_fields(antenna: Mapping[str, float] | None) -> dict[str, float]:
    """The global ``antenna:*`` gain and beam widths of the sector antennas in use."""
    given = dict(antenna or {})
    unknown = sorted(set(given) - set(_ANTENNA_KEYS))
    if unknown:
        raise RecordingError(f"antenna has unknown field(s) {unknown}; known: "
                             f"{sorted(_ANTENNA_KEYS)}")
    out = {}
    for key, (field_name, default) in _ANTENNA_KEYS.items():
        value = given.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
            raise RecordingError(f"antenna.{key} must be a number, got {value!r}")
        out[field_name] = float(value)
    return out


def _sigmf_spec_version() -> str:
    from sigmf import __specification__
    return __specification__


def _pose_dict(node_id: int, pose: object) -> dict:
    if isinstance(pose, Mapping):
        d = dict(pose)
    elif dataclasses.is_dataclass(pose):
        d = dataclasses.asdict(pose)
    else:
        raise RecordingError(f"pose of node {node_id} must be a NodePose or a dict, got "
                             f"{type(pose).__name__}")
    d["node_id"] = int(node_id)
    return _jsonable(d, f"poses[{node_id}]")


def _jsonable(obj: object, name: str) -> object:
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{name} cannot be stored in the recording metadata: {exc}") from exc


def _check_sweep(caps: list[Capture], radio: RadioConfig) -> None:
    """A sweep the reader will accept: one node and sweep id, one format, the session's
    rate and period length, a sector 0..7 and samples matching each dwell's layout."""
    if not caps:
        raise RecordingError("a sweep must hold at least one capture, got none")
    first = caps[0]
    for c in caps:
        if not isinstance(c, Capture):
            raise RecordingError(f"sweep items must be Capture, got {type(c).__name__}")
        if c.node_id != first.node_id or c.sweep_id != first.sweep_id:
            raise RecordingError(
                f"one sweep must come from one node and sweep id; got node {c.node_id} sweep "
                f"{c.sweep_id} after node {first.node_id} sweep {first.sweep_id}")
        if c.format != first.format or c.sample_rate_hz != first.sample_rate_hz:
            raise RecordingError(
                f"captures of one sweep must share format and rate; got {c.format} at "
                f"{c.sample_rate_hz:g} Hz after {first.format} at {first.sample_rate_hz:g} Hz")
        if c.format not in _FORMAT_TO_DATATYPE:
            raise RecordingError(f"capture format must be 'ci16' or 'ci32', got {c.format!r}")
        if c.sample_rate_hz != radio.sample_rate_hz or c.period_length != radio.sequence_length:
            raise RecordingError(
                f"capture node {c.node_id} sweep {c.sweep_id} sector {c.sector}: rate "
                f"{c.sample_rate_hz:g} Hz and period length {c.period_length} must be the "
                f"session's radio.sample_rate_hz {radio.sample_rate_hz:g} Hz and "
                f"radio.sequence_length {radio.sequence_length}")
        if not (isinstance(c.sector, int) and 0 <= c.sector < k.N_SECTORS) or c.periods < 1 \
                or c.sample_offset < UNKNOWN_SAMPLE_OFFSET:
            raise RecordingError(
                f"capture node {c.node_id} sweep {c.sweep_id}: sector must be 0.."
                f"{k.N_SECTORS - 1}, periods >= 1 and sample_offset >= 0 (or "
                f"{UNKNOWN_SAMPLE_OFFSET}, unknown); got sector {c.sector!r}, periods "
                f"{c.periods}, sample_offset {c.sample_offset}")
        arr = np.asarray(c.samples)
        want = _DATATYPE_TO_DTYPE[_FORMAT_TO_DATATYPE[c.format]]
        if arr.dtype.kind != "i" or arr.dtype.itemsize != want.itemsize or arr.ndim != 2 \
                or arr.shape[1] != 2:
            raise RecordingError(
                f"capture node {c.node_id} sweep {c.sweep_id} sector {c.sector}: {c.format} "
                f"samples must be {want.name} [n, 2], got {arr.dtype} {list(arr.shape)}")
        expected = c.period_length if c.format == "ci32" else \
            (c.discard_periods + c.periods) * c.period_length
        if arr.shape[0] != expected:
            raise RecordingError(
                f"capture node {c.node_id} sweep {c.sweep_id} sector {c.sector}: {c.format} "
                f"needs {expected} samples for its period layout, got {arr.shape[0]}")


# --------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------
_REQUIRED_GLOBAL = {
    "core:datatype": str, "core:sample_rate": (int, float), "sectormap:schema": str,
    "sectormap:schema_version": str, "sectormap:node_id": int, "sectormap:radio": dict,
    "sectormap:committed": dict,
}
_REQUIRED_ANNOTATION = {
    "core:sample_start": int, "core:sample_count": int, "sectormap:node_id": int,
    "sectormap:sweep_id": int, "sectormap:sector": int, "sectormap:capture_id": int,
    "sectormap:session_seq": int, "sectormap:sample_offset": int,
    "sectormap:timestamp_s": (int, float), "sectormap:period_length": int,
    "sectormap:periods": int, "sectormap:discard_periods": int,
    "sectormap:full_scale": (int, float), "sectormap:flags": int,
}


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

    Every problem raises :class:`RecordingError` naming the file and the field: a missing
    or unreadable data file, data shorter than the metadata says (truncated), a field of
    the wrong type or value, or a schema major version this software does not read.
    Bytes after the last committed sweep (left by an interrupted session) are ignored and
    reported in :attr:`SegmentInfo.uncommitted_bytes`.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        p = Path(path)
        if p.is_dir():
            self.path = p
            metas = sorted(m for m in p.iterdir() if _SEGMENT_RE.match(m.name))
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
        self.segments: tuple[SegmentInfo, ...] = tuple(
            sorted((self._read_segment(m) for m in metas), key=lambda s: (s.node_id, s.index)))
        ids = {s.global_info.get("sectormap:session_id") for s in self.segments}
        if len(ids) > 1:
            raise RecordingError(f"{self.path} mixes segments of different sessions: "
                                 f"{sorted(str(i) for i in ids)}")

    # -- validation --------------------------------------------------------------------
    def _read_segment(self, meta_path: Path) -> SegmentInfo:
        try:
            text = meta_path.read_text(encoding="utf-8")
        except OSError as exc:
            raise RecordingError(f"cannot read {meta_path}: {exc.strerror or exc}") from exc
        try:
            meta = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{meta_path} is not valid JSON (line {exc.lineno}: "
                                 f"{exc.msg})") from exc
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
        _check_fields(g, _REQUIRED_GLOBAL, f"{meta_path}: global")
        captures = meta.get("captures")
        if not isinstance(captures, list):
            raise RecordingError(f"{meta_path}: 'captures' must be a list")
        # the SigMF schema check of every entry costs ~50 µs each; entries are uniform, so
        # the schema checks the global object and the first entries, and the loops below
        # check every entry's fields
        self._sigmf_validate({"global": g, "captures": captures[:2],
                              "annotations": (meta.get("annotations") or [])[:2]}, meta_path)
        datatype = g["core:datatype"]
        if datatype not in _DATATYPE_TO_DTYPE:
            raise RecordingError(f"{meta_path}: core:datatype {datatype!r} is not one this "
                                 f"software records (ci16_le or ci32_le)")
        rate = float(g["core:sample_rate"])
        if not rate > 0:
            raise RecordingError(f"{meta_path}: core:sample_rate must be > 0, got {rate!r}")
        radio = _radio_config(g, meta_path)
        if rate != radio.sample_rate_hz:
            raise RecordingError(f"{meta_path}: core:sample_rate {rate:g} Hz differs from "
                                 f"sectormap:radio.sample_rate_hz {radio.sample_rate_hz:g} Hz")
        committed = g["sectormap:committed"]
        _check_fields(committed, {"sweeps": int, "samples": int, "bytes": int},
                      f"{meta_path}: sectormap:committed")
        annotations = meta.get("annotations")
        if not isinstance(annotations, list):
            raise RecordingError(f"{meta_path}: 'annotations' must be a list")
        sample_size = 2 * _DATATYPE_TO_DTYPE[datatype].itemsize
        if len(captures) != len(annotations):
            raise RecordingError(f"{meta_path}: {len(captures)} capture segments but "
                                 f"{len(annotations)} annotations (one each per dwell)")
        expected_start = 0
        for i, a in enumerate(annotations):
            where = f"{meta_path}: annotations[{i}]"
            if not isinstance(a, dict):
                raise RecordingError(f"{where} must be an object")
            _check_fields(a, _REQUIRED_ANNOTATION, where)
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
            _check_layout(a, datatype, radio, where)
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
        if size < committed["bytes"]:
            raise RecordingError(
                f"data file {data_path} is truncated: {size} bytes, the metadata describes "
                f"{committed['bytes']} bytes ({committed['sweeps']} sweeps)")
        complete = bool(g.get("sectormap:complete", False))
        if complete and size != committed["bytes"]:
            raise RecordingError(f"data file {data_path} is {size} bytes but the finalised "
                                 f"metadata describes {committed['bytes']} bytes")
        sweeps = len({(a["sectormap:sweep_id"], a["sectormap:session_seq"]) for a in annotations})
        if sweeps != committed["sweeps"]:
            raise RecordingError(f"{meta_path}: sectormap:committed says {committed['sweeps']} "
                                 f"sweeps but the annotations hold {sweeps}")
        m = _SEGMENT_RE.match(meta_path.name)
        index = int(m.group(2)) if m else int(g.get("sectormap:segment", 0))
        return SegmentInfo(node_id=g["sectormap:node_id"], index=index, meta_path=meta_path,
                           data_path=data_path, datatype=datatype, sample_rate_hz=rate,
                           sweeps=committed["sweeps"], samples=committed["samples"],
                           data_bytes=committed["bytes"],
                           uncommitted_bytes=size - committed["bytes"], complete=complete,
                           global_info=g, annotations=tuple(annotations))

    @staticmethod
    def _sigmf_validate(meta: dict, meta_path: Path) -> None:
        """Check the core fields against the SigMF schema with the ``sigmf`` package."""
        import warnings

        from sigmf import SigMFFile
        from sigmf.error import SigMFError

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
        """True when the session was finalised (closed normally)."""
        return all(s.complete for s in self.segments)

    def radio(self) -> RadioConfig:
        """The session's radio settings (validated when the recording was opened)."""
        return _radio_config(self.global_info, self.segments[0].meta_path)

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
            caps = tuple(self._capture(seg, a) for a in annots)
            yield RecordedSweep(node_id=seg.node_id, sweep_id=caps[0].sweep_id,
                                session_seq=seq, captures=caps)

    def captures(self) -> Iterator[Capture]:
        """Every capture, in recorded order."""
        for sweep in self.sweeps():
            yield from sweep.captures

    def _capture(self, seg: SegmentInfo, a: dict) -> Capture:
        dtype = _DATATYPE_TO_DTYPE[seg.datatype]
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

    def verify_checksums(self) -> None:
        """Recompute the SHA-512 of every finalised data file against ``core:sha512``."""
        for seg in self.segments:
            want = seg.global_info.get("core:sha512")
            if want is None:
                continue
            h = hashlib.sha512()
            with open(seg.data_path, "rb") as fp:
                for chunk in iter(lambda fp=fp: fp.read(1 << 20), b""):
                    h.update(chunk)
            if h.hexdigest() != want:
                raise RecordingError(f"data file {seg.data_path} does not match its "
                                     f"core:sha512 (modified or corrupted)")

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
                                         if a["sectormap:flags"] & _NOT_GOOD_FLAGS)
            for a in seg.annotations:
                for name in _flag_names(a["sectormap:flags"]):
                    n["flag_counts"][name] = n["flag_counts"].get(name, 0) + 1
            for a in seg.annotations:
                ts = float(a["sectormap:timestamp_s"])
                t_first = ts if t_first is None else min(t_first, ts)
                t_last = ts if t_last is None else max(t_last, ts)
        from .recording_derived import derived_summary
        return {
            "path": str(self.path),
            "session_id": g.get("sectormap:session_id"),
            "schema_version": g.get("sectormap:schema_version"),
            "software_version": g.get("sectormap:software_version"),
            "complete": self.complete,
            "nodes": nodes,
            "sweeps": sum(s.sweeps for s in self.segments),
            "duration_s": (t_last - t_first) if t_first is not None else 0.0,
            "start_utc": _iso_utc(t_first) if t_first is not None else None,
            "data_bytes": sum(s.data_bytes for s in self.segments),
            "radio": g.get("sectormap:radio"),
            "sequence": g.get("sectormap:sequence"),
            "calibration": _calibration_summary(g.get("sectormap:calibration")),
            "derived": derived_summary(self.path / "derived"),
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


def _radio_config(g: Mapping, meta_path: Path) -> RadioConfig:
    """``sectormap:radio`` as a :class:`RadioConfig`; :class:`RecordingError` naming the
    field when a value is missing, unknown or of the wrong type or range."""
    from sectormap.firmware_iface.errors import ConfigError
    fields = g["sectormap:radio"]
    try:
        return RadioConfig(**fields)
    except ConfigError as exc:
        raise RecordingError(f"{meta_path}: sectormap:radio invalid: {exc}") from exc
    except TypeError as exc:  # a key RadioConfig does not have
        known = [f.name for f in dataclasses.fields(RadioConfig)]
        unknown = sorted(set(fields) - set(known))
        raise RecordingError(f"{meta_path}: sectormap:radio has unknown field(s) {unknown}; "
                             f"known: {known}") from exc


def _check_layout(a: Mapping, datatype: str, radio: RadioConfig, where: str) -> None:
    """A dwell's sector, period layout and sample count agree with each other and with
    the session's radio settings."""
    sector = a["sectormap:sector"]
    if not 0 <= sector < k.N_SECTORS:
        raise RecordingError(f"{where}: sectormap:sector must be 0..{k.N_SECTORS - 1}, got "
                             f"{sector}")
    n = a["sectormap:period_length"]
    if n != radio.sequence_length:
        raise RecordingError(f"{where}: sectormap:period_length {n} differs from "
                             f"sectormap:radio.sequence_length {radio.sequence_length}")
    if a["sectormap:periods"] < 1:
        raise RecordingError(f"{where}: sectormap:periods must be >= 1, got "
                             f"{a['sectormap:periods']}")
    expected = n if datatype == "ci32_le" else \
        (a["sectormap:discard_periods"] + a["sectormap:periods"]) * n
    if a["core:sample_count"] != expected:
        raise RecordingError(
            f"{where}: core:sample_count {a['core:sample_count']} does not match the period "
            f"layout ({datatype}, period_length {n}, periods {a['sectormap:periods']}, "
            f"discard_periods {a['sectormap:discard_periods']}: {expected} samples)")


def _check_fields(obj: Mapping, spec: Mapping[str, type | tuple[type, ...]], where: str) -> None:
    for key, types in spec.items():
        if key not in obj:
            raise RecordingError(f"{where}: required field {key!r} is missing")
        value = obj[key]
        if isinstance(value, bool) or not isinstance(value, types):
            want = types.__name__ if isinstance(types, type) else \
                " or ".join(t.__name__ for t in types)
            raise RecordingError(f"{where}: field {key!r} must be {want}, got {value!r}")
        if key == "sectormap:sample_offset":
            if value < UNKNOWN_SAMPLE_OFFSET:
                raise RecordingError(f"{where}: field {key!r} must be >= 0 (or "
                                     f"{UNKNOWN_SAMPLE_OFFSET}, unknown), got {value!r}")
        elif isinstance(value, int | float) and key != "sectormap:timestamp_s" and value < 0:
            raise RecordingError(f"{where}: field {key!r} must be >= 0, got {value!r}")


def is_disk_full(exc: BaseException) -> bool:
    """True when ``exc`` (or its cause) is a no-space or file-too-large error."""
    cause = exc.__cause__ if isinstance(exc, RecordingError) else exc
    return isinstance(cause, OSError) and cause.errno in (errno.ENOSPC, errno.EFBIG,
                                                          errno.EDQUOT)
