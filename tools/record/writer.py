"""The SigMF recorder of field sessions: raw captures, committed one sweep at a time.

A recording is a directory (see ``docs/formats.md``)::

    REC/
      node1-000.sigmf-meta  node1-000.sigmf-data     one SigMF recording per node and segment
      node2-000.sigmf-meta  node2-000.sigmf-data
      ...
      session.sigmf-collection                       written when the session is finalised
      derived/d-000000.npz ...                       CIRs, echoes and maps (:mod:`.derived`)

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
import hashlib
import json
import logging
import os
import uuid
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sectormap.dsp.recipe import cir_recipe
from sectormap.dsp.sequences import SequenceSpec
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import Capture, ConfigError, RadioConfig
from sectormap.tools import software_version
from sectormap.tools.record.derived import DEFAULT_FLUSH_ENTRIES, DerivedWriter
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.files import atomic_write_text, create_recording_dir
from sectormap.tools.record.format import (
    ANTENNA_ELEVATION_DEG,
    ANTENNA_EXTENSION,
    COLLECTION_NAME,
    DATATYPE_TO_DTYPE,
    DEFAULT_SWEEPS_PER_SEGMENT,
    FORMAT_TO_DATATYPE,
    RECORDING_SCHEMA,
    RECORDING_SCHEMA_VERSION,
    SECTORMAP_EXTENSION,
    UNKNOWN_SAMPLE_OFFSET,
    antenna_fields,
    flag_names,
    iso_utc,
    jsonable,
    pose_dict,
    sigmf_spec_version,
)

log = logging.getLogger(__name__)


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
    * ``node_radios``: ``{node_id: RadioConfig}``, the settings each node's radio really
      applied (a radio coerces its carrier, gains or rate within its tolerances); a node's
      files carry its own as ``sectormap:radio`` (default: ``radio``).
    * ``sequence``: the sounding-sequence definition (``SequenceSpec.to_dict()`` of the DSP
      layer); with it the metadata also carries ``sectormap:cir_recipe``
      (:func:`sectormap.dsp.recipe.cir_recipe`), and a definition the DSP cannot read is
      refused.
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
                 antenna: Mapping[str, float] | None = None,
                 node_radios: Mapping[int, RadioConfig] | None = None) -> None:

        for key in extra_global or {}:
            if not key.startswith("sectormap:"):
                raise RecordingError(f"extra global field {key!r} must be in the sectormap: "
                                     f"namespace")
        if not (isinstance(sweeps_per_segment, int) and sweeps_per_segment >= 1):
            raise RecordingError(f"sweeps_per_segment must be an integer >= 1, got "
                                 f"{sweeps_per_segment!r}")
        recipe = _recipe(sequence, radio)
        self.path = create_recording_dir(path)
        self.radio = radio
        # a node's own settings, as its radio applied them (coerced carrier, gain, rate):
        # its files' sectormap:radio, and what its captures are checked against
        self.node_radios = dict(node_radios or {})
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
            **antenna_fields(antenna),
            "sectormap:schema": RECORDING_SCHEMA,
            "sectormap:schema_version": RECORDING_SCHEMA_VERSION,
            "sectormap:software_version": self.software_version,
            "sectormap:session_id": self.session_id,
            "sectormap:radio": dataclasses.asdict(radio),
            "sectormap:sequence": jsonable(dict(sequence or {}), "sequence"),
            **({} if recipe is None else {"sectormap:cir_recipe": recipe}),
            "sectormap:calibration": jsonable(None if calibration is None
                                               else dict(calibration), "calibration"),
            "sectormap:poses": [pose_dict(nid, p) for nid, p in sorted((poses or {}).items())],
            "sectormap:session_config": jsonable(dict(session_config or {}), "session_config"),
            "sectormap:n_sectors": k.N_SECTORS,
            "sectormap:sector_spacing_deg": k.SECTOR_SPACING_DEG,
            **{key: jsonable(v, key) for key, v in (extra_global or {}).items()},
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
        _check_sweep(caps, self.node_radios.get(caps[0].node_id if caps and isinstance(
            caps[0], Capture) else -1, self.radio))
        node_id = caps[0].node_id
        stream = self._streams.setdefault(node_id, _NodeStream(self, node_id))
        datatype = FORMAT_TO_DATATYPE[caps[0].format]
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
            "sectormap:radio": dataclasses.asdict(self.node_radios.get(stream.node_id,
                                                                        self.radio)),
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
        dtype = DATATYPE_TO_DTYPE[seg.datatype]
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
        # node 1's frame: node 1's heading unknown (null) is 0 in its own frame
        heading = float(pose.get("heading_deg") or 0.0)
        for c, blob in zip(caps, blobs, strict=True):
            n_samples = len(blob) // (2 * dtype.itemsize)
            air_samples = (c.discard_periods + c.periods) * c.period_length
            azimuth = (c.sector * k.SECTOR_SPACING_DEG) % 360.0
            segment = {"core:sample_start": sample_start}
            if c.sample_offset >= 0:  # unknown (-1): SigMF's optional global index omitted
                segment["core:global_index"] = int(c.sample_offset)
            segment["core:frequency"] = carrier
            segment["core:datetime"] = iso_utc(c.timestamp_s - air_samples / c.sample_rate_hz)
            new_caps.append(json.dumps(segment))
            new_annots.append(json.dumps({
                "core:sample_start": sample_start,
                "core:sample_count": n_samples,
                "core:freq_lower_edge": carrier - half_bw,
                "core:freq_upper_edge": carrier + half_bw,
                "core:label": f"node{c.node_id} sweep{c.sweep_id} sector{c.sector}",
                # the antenna extension's azimuth is from North, which a node does not
                # know: the sector's boresight is given in the node frame instead
                "sectormap:sector_azimuth_deg": azimuth,
                "antenna:elevation_angle": ANTENNA_ELEVATION_DEG,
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
                "sectormap:flag_names": flag_names(int(c.flags)),
                "sectormap:crc32": zlib.crc32(blob),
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
        g["core:version"] = sigmf_spec_version()
        text = ('{"global": ' + json.dumps(g, sort_keys=True)
                + ',\n "captures": [\n' + ",\n".join(seg.captures_json)
                + '],\n "annotations": [\n' + ",\n".join(seg.annotations_json) + "]}\n")
        atomic_write_text(seg.meta_path, text, durable=self.durable)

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
            "core:version": sigmf_spec_version(),
            "core:description": self._common_global["core:description"],
            "core:extensions": [dict(SECTORMAP_EXTENSION)],
            "core:streams": streams,
            "sectormap:schema": RECORDING_SCHEMA,
            "sectormap:schema_version": RECORDING_SCHEMA_VERSION,
            "sectormap:session_id": self.session_id,
        }}
        atomic_write_text(self.path / f"{COLLECTION_NAME}.sigmf-collection",
                           json.dumps(coll, indent=2) + "\n", durable=self.durable)


def _recipe(sequence: Mapping | None, radio: RadioConfig) -> dict | None:
    """``sectormap:cir_recipe`` of the session's sequence (None without one)."""
    if not sequence:
        return None
    try:
        spec = SequenceSpec.from_dict(dict(sequence))
    except ConfigError as exc:
        raise RecordingError(f"sequence {dict(sequence)!r} is not a sequence the DSP can "
                             f"regenerate: {exc}") from exc
    return jsonable(cir_recipe(spec, radio.sample_rate_hz), "cir_recipe")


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
        if c.format not in FORMAT_TO_DATATYPE:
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
        want = DATATYPE_TO_DTYPE[FORMAT_TO_DATATYPE[c.format]]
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
