"""Derived data of a session (CIRs, echoes, map estimates) in versioned ``.npz`` chunks.

Format (``docs/formats.md``): ``REC/derived/d-NNNNNN.npz`` is a zip archive readable by
``numpy.load(path, allow_pickle=False)`` and by any zip tool. It holds

* ``manifest.json`` — UTF-8 JSON: ``schema`` (``"sectormap.derived"``), ``schema_version``
  (``"MAJOR.MINOR"``), ``software_version``, ``session_id``, ``chunk`` (index), ``entries``
  (one per processed sweep, in processing order). An entry holds ``node_id``, ``sweep_id``,
  ``session_seq`` (the raw recording's sequence number of the sweep), ``cir`` (the
  :class:`~sectormap.dsp.types.CIR` fields; array fields name a member of the archive),
  ``sector_echoes`` (list of :class:`~sectormap.dsp.types.SectorEchoes`, every
  :class:`~sectormap.dsp.types.Echo` as JSON) and ``map`` (``RoomMap.to_dict()`` after the
  estimator's update with this sweep, or ``null``); since schema 1.1 optionally ``pose``
  (the :class:`~sectormap.estimator.types.NodePose` the estimator was given) and
  ``time_s`` (the sweep's end on the capture clock, s), which an estimator-input recording
  (:mod:`.inputs`) needs to replay the estimator alone.
* ``eK_<field>.npy`` — the array fields of entry K's CIR (``taps`` complex64
  ``[sector, delay]``, ``delay_s`` float64 ``[delay]``, ``noise_power`` ``[sector]``).

Why this format: arrays stay binary and exact (npy is a one-page spec with readers in
every language), everything else is plain JSON, nothing is pickled, and each chunk is
written once via a temporary file and ``os.replace`` so a chunk is either complete or
absent. Floats in JSON are written with Python's shortest round-trip repr, so values read
back are bit-identical. Entries are buffered and written every ``flush_entries`` entries
and at close; a killed session loses at most the unwritten entries, which
``sectormap replay`` recomputes from the raw recording.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import io
import json
import logging
import os
import re
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sectormap.dsp.types import CIR, Echo, SectorEchoes
from sectormap.estimator.types import MapQuality, NodePose, RoomMap
from sectormap.tools.record.errors import Damage, RecordingError
from sectormap.tools.record.files import atomic_write

log = logging.getLogger(__name__)

DERIVED_SCHEMA = "sectormap.derived"
DERIVED_SCHEMA_VERSION = "1.1"  # 1.1: an entry's pose and time_s
DEFAULT_FLUSH_ENTRIES = 16  # processed sweeps buffered before a chunk is written
_CHUNK_RE = re.compile(r"^d-(\d{6,})\.npz$")


@dataclass(frozen=True)
class DerivedEntry:
    """The derived data of one processed sweep of one node."""

    node_id: int
    sweep_id: int
    session_seq: int
    cir: Any = None  # sectormap.dsp.types.CIR | None
    sector_echoes: tuple | None = None  # tuple[SectorEchoes, ...] | None
    room_map: Any = None  # sectormap.estimator.types.RoomMap | None
    pose: Any = None  # sectormap.estimator.types.NodePose | None: the pose the estimator got
    time_s: float | None = None  # the sweep's end on the capture clock (s since epoch)


# --- generic, exact JSON encoding of frozen dataclasses ---------------------------------
def _encode_value(value: Any, name: str, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise RecordingError(f"derived field {name}: object arrays cannot be stored")
        arrays[name] = value
        return {"__array__": name}
    if isinstance(value, enum.Enum):
        return int(value.value)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        if not np.isfinite(value):
            return {"__float__": repr(value)}
        return value
    if isinstance(value, complex):
        return {"__complex__": [_encode_value(value.real, name, arrays),
                                _encode_value(value.imag, name, arrays)]}
    if isinstance(value, list | tuple):
        return [_encode_value(v, f"{name}_{i}", arrays) for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {str(k): _encode_value(v, f"{name}_{k}", arrays) for k, v in value.items()}
    if dataclasses.is_dataclass(value):
        return {f.name: _encode_value(getattr(value, f.name), f"{name}_{f.name}", arrays)
                for f in dataclasses.fields(value)}
    raise RecordingError(f"derived field {name}: cannot store a {type(value).__name__}")


def _decode_value(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__array__"}:
            key = value["__array__"]
            if key not in arrays:
                raise RecordingError(f"derived chunk lacks array member {key!r}")
            return arrays[key]
        if set(value) == {"__complex__"}:
            re_, im_ = (_decode_value(v, arrays) for v in value["__complex__"])
            return complex(re_, im_)
        if set(value) == {"__float__"}:
            return float(value["__float__"])
        return {k: _decode_value(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode_value(v, arrays) for v in value]
    return value


def _tupleize(value: Any) -> Any:
    return tuple(_tupleize(v) for v in value) if isinstance(value, list) else value


def _build(cls: type, data: dict, where: str, nested: dict[str, Any] | None = None) -> Any:
    """Construct dataclass ``cls`` from decoded ``data``: lists → tuples, ints → flag enums."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise RecordingError(f"{where}: field {f.name!r} is missing")
            continue
        v = data[f.name]
        if nested and f.name in nested:
            v = nested[f.name](v)
        elif isinstance(f.default, enum.Enum):
            v = type(f.default)(v)
        elif isinstance(v, list):
            v = _tupleize(v)
        kwargs[f.name] = v
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: cannot rebuild {cls.__name__}: {exc}") from exc


# --- RoomMap ------------------------------------------------------------------------------
def _map_to_json(room_map: Any) -> dict:
    return _encode_value(room_map.to_dict(), "map", {})


def map_from_dict(d: dict, where: str = "map") -> Any:
    """Rebuild a :class:`~sectormap.estimator.types.RoomMap` from ``RoomMap.to_dict()``."""
    try:
        poses = tuple(_build(NodePose, p, f"{where}.poses") for p in d["poses"])
        wall = {int(k): tuple(v) for k, v in d["wall_distances_m"].items()}
        fields = {f.name for f in dataclasses.fields(RoomMap)}
        data = {k: v for k, v in d.items() if k in fields}
        data.update(poses=poses, wall_distances_m=wall, quality=MapQuality(d["quality"]))
        if "sweeps" in data:
            data["sweeps"] = tuple(tuple(s) for s in data["sweeps"])
        if "heading_sigma_deg" in data:  # found headings' σ (node ids are JSON strings)
            data["heading_sigma_deg"] = {int(k): float(v)
                                         for k, v in data["heading_sigma_deg"].items()}
        for key in ("walls_m", "sigma_m"):
            data[key] = tuple(data[key])
        return RoomMap(**data)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise RecordingError(f"{where}: not a valid RoomMap dict: {exc!r}") from exc


# --- writer -------------------------------------------------------------------------------
class DerivedWriter:
    """Buffers derived entries and writes them as numbered chunks under ``directory``."""

    def __init__(self, directory: Path, *, flush_entries: int = DEFAULT_FLUSH_ENTRIES,
                 durable: bool = True, software_version: str = "", session_id: str = "") -> None:
        if not (isinstance(flush_entries, int) and flush_entries >= 1):
            raise RecordingError(f"derived flush_entries must be an integer >= 1, got "
                                 f"{flush_entries!r}")
        self.directory = Path(directory)
        self.flush_entries = flush_entries
        self.durable = durable
        self.software_version = software_version
        self.session_id = session_id
        self._pending: list[tuple[dict, dict[str, np.ndarray]]] = []
        self._chunk = 0
        self.entries_written = 0
        try:
            self.directory.mkdir(exist_ok=False)
        except OSError as exc:
            raise RecordingError(f"cannot create {self.directory}: {exc.strerror or exc}") \
                from exc

    def add(self, *, node_id: int, sweep_id: int, session_seq: int, cir: Any = None,
            sector_echoes: Any = None, room_map: Any = None, pose: Any = None,
            time_s: float | None = None) -> None:
        """Buffer one entry; writes a chunk when ``flush_entries`` are pending."""
        i = len(self._pending)
        arrays: dict[str, np.ndarray] = {}
        entry = {
            "node_id": int(node_id), "sweep_id": int(sweep_id), "session_seq": int(session_seq),
            "cir": None if cir is None else _encode_value(cir, f"e{i}_cir", arrays),
            "sector_echoes": None if sector_echoes is None else [
                _encode_value(se, f"e{i}_echoes{j}", arrays)
                for j, se in enumerate(sector_echoes)],
            "map": None if room_map is None else _map_to_json(room_map),
        }
        if pose is not None:
            entry["pose"] = _encode_value(pose, f"e{i}_pose", arrays)
        if time_s is not None:
            entry["time_s"] = _encode_value(float(time_s), f"e{i}_time", arrays)
        self._pending.append((entry, arrays))
        if len(self._pending) >= self.flush_entries:
            self.flush()

    def flush(self) -> None:
        """Write the pending entries as one chunk (temporary file, fsync, ``os.replace``,
        fsync of the directory: :func:`.files.atomic_write`)."""
        if not self._pending:
            return
        manifest = {
            "schema": DERIVED_SCHEMA, "schema_version": DERIVED_SCHEMA_VERSION,
            "software_version": self.software_version, "session_id": self.session_id,
            "chunk": self._chunk, "entries": [e for e, _ in self._pending],
        }
        path = self.directory / f"d-{self._chunk:06d}.npz"

        def write(fp) -> None:
            with zipfile.ZipFile(fp, "w", compression=zipfile.ZIP_STORED) as zf:
                zf.writestr("manifest.json", json.dumps(manifest, allow_nan=False))
                for _, arrays in self._pending:
                    for name, arr in arrays.items():
                        buf = io.BytesIO()
                        np.lib.format.write_array(buf, np.ascontiguousarray(arr),
                                                  allow_pickle=False)
                        zf.writestr(f"{name}.npy", buf.getvalue())

        atomic_write(path, write, durable=self.durable)
        self.entries_written += len(self._pending)
        self._pending.clear()
        self._chunk += 1

    def close(self) -> None:
        self.flush()


# --- reader -------------------------------------------------------------------------------
def _read_chunk(path: Path) -> Iterator[DerivedEntry]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            if "manifest.json" not in npz.files:
                raise RecordingError(f"{path}: no manifest.json member")
            manifest_raw = npz["manifest.json"]
            arrays = {name: npz[name] for name in npz.files if name != "manifest.json"}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"cannot read derived chunk {path}: {exc}") from exc
    try:
        manifest = json.loads(bytes(manifest_raw).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, TypeError) as exc:
        raise RecordingError(f"{path}: manifest.json is not valid JSON: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("schema") != DERIVED_SCHEMA:
        raise RecordingError(f"{path}: schema is {manifest.get('schema')!r}, expected "
                             f"{DERIVED_SCHEMA!r}" if isinstance(manifest, dict)
                             else f"{path}: manifest must be an object")
    version = manifest.get("schema_version")
    if not isinstance(version, str) or version.split(".")[0] != \
            DERIVED_SCHEMA_VERSION.split(".")[0]:
        raise RecordingError(f"{path}: derived schema version {version!r} cannot be read by "
                             f"this software (reads {DERIVED_SCHEMA_VERSION.split('.')[0]}.x)")
    entries = manifest.get("entries")
    if not isinstance(entries, list):
        raise RecordingError(f"{path}: 'entries' must be a list")
    for i, e in enumerate(entries):
        where = f"{path}: entries[{i}]"
        try:
            node_id, sweep_id, seq = int(e["node_id"]), int(e["sweep_id"]), int(e["session_seq"])
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: bad node_id/sweep_id/session_seq: {exc!r}") from exc
        cir = None
        if e.get("cir") is not None:
            cir = _build(CIR, _decode_value(e["cir"], arrays), f"{where}.cir")
        echoes = None
        if e.get("sector_echoes") is not None:
            def echo_list(v: list, w: str = where) -> tuple:
                return tuple(_build(Echo, x, f"{w}.echo") for x in v)
            echoes = tuple(
                _build(SectorEchoes, _decode_value(se, arrays), f"{where}.sector_echoes",
                       nested={"echoes": echo_list})
                for se in e["sector_echoes"])
        room_map = None
        if e.get("map") is not None:
            room_map = map_from_dict(_decode_value(e["map"], arrays), f"{where}.map")
        pose = None
        if e.get("pose") is not None:
            pose = _build(NodePose, _decode_value(e["pose"], arrays), f"{where}.pose")
        time_s = None
        if e.get("time_s") is not None:
            time_s = _decode_value(e["time_s"], arrays)
            if not isinstance(time_s, float):
                raise RecordingError(f"{where}: time_s must be a number, got {time_s!r:.40}")
        yield DerivedEntry(node_id=node_id, sweep_id=sweep_id, session_seq=seq, cir=cir,
                           sector_echoes=echoes, room_map=room_map, pose=pose, time_s=time_s)


def chunk_paths(directory: str | os.PathLike) -> list[Path]:
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _CHUNK_RE.match(p.name))


def load_derived(directory: str | os.PathLike, damage: list[Damage] | None = None
                 ) -> list[DerivedEntry]:
    """Every derived entry under ``directory``, in processing order (session sequence).

    A chunk that cannot be read raises :class:`RecordingError`, or, given a ``damage``
    list, is noted there and skipped (derived data is recomputable from the raw
    recording)."""
    entries: list[DerivedEntry] = []
    for path in chunk_paths(directory):
        try:
            entries.extend(list(_read_chunk(path)))
        except RecordingError as exc:
            if damage is None:
                raise
            damage.append(Damage(path, str(exc), "its derived entries (recomputed by replay, "
                                 "not compared)"))
    entries.sort(key=lambda e: e.session_seq)
    return entries


def derived_summary(directory: str | os.PathLike, damage: list[Damage] | None = None) -> dict:
    """Chunk count, entry count and size of the derived data (without decoding arrays); an
    unreadable chunk raises, or with a ``damage`` list is noted there."""
    paths = chunk_paths(directory)
    n_entries = 0
    for p in paths:
        try:
            with zipfile.ZipFile(p) as zf:
                n_entries += len(json.loads(zf.read("manifest.json")).get("entries", []))
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            err = RecordingError(f"cannot read derived chunk {p}: {exc}")
            if damage is None:
                raise err from exc
            damage.append(Damage(p, str(err), "its derived entries (recomputable)"))
    return {"chunks": len(paths), "entries": n_entries,
            "bytes": sum(p.stat().st_size for p in paths)}


def entry_digest(cir: Any, sector_echoes: Any, room_map: Any) -> str:
    """SHA-256 over the exact contents of one entry (JSON fields and array bytes).

    Two entries have the same digest exactly when their CIR arrays are bit-identical and
    every echo and map field is equal to the last bit; replay uses it to check that it
    reproduces the live run.
    """
    arrays: dict[str, np.ndarray] = {}
    doc = {"cir": None if cir is None else _encode_value(cir, "cir", arrays),
           "sector_echoes": None if sector_echoes is None else [
               _encode_value(se, f"echoes{j}", arrays) for j, se in enumerate(sector_echoes)],
           "map": None if room_map is None else _map_to_json(room_map)}
    h = hashlib.sha256(json.dumps(doc, sort_keys=True, allow_nan=False).encode())
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


# Replay's tolerance for results that are not bit for bit (another machine: other SIMD widths
# in the FFT and the libm, another LLVM target). On one machine the processing is
# deterministic and replay expects the same bits; across machines a number (SI units: s, m,
# linear gain) may differ by REPLAY_RTOL of its magnitude plus REPLAY_ATOL, an array by
# REPLAY_RTOL of its peak plus REPLAY_ATOL. 1e-9 relative is 10^6 times the last bit and far
# below any physical resolution; REPLAY_ATOL (1 fs, 1 fm, a gain of -300 dB) only lets two
# values that both round to zero agree.
REPLAY_RTOL = 1e-9
REPLAY_ATOL = 1e-15


def _close(a: Any, b: Any, arrays_a: dict[str, np.ndarray], arrays_b: dict[str, np.ndarray]
           ) -> bool:
    """Whether two encoded values (:func:`_encode_value`) agree within the replay tolerance:
    the same structure, the same strings, integers and flags, numbers and arrays close."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return False
        if set(a) == {"__array__"}:
            x, y = arrays_a[a["__array__"]], arrays_b[b["__array__"]]
            if x.shape != y.shape or x.dtype != y.dtype:
                return False
            if x.dtype.kind not in "fc":
                return bool(np.array_equal(x, y))
            if not np.array_equal(np.isfinite(x), np.isfinite(y)):
                return False
            fin = np.isfinite(x)
            if not np.array_equal(x[~fin], y[~fin]):
                return False
            xf = x[fin].astype(np.complex128)
            yf = y[fin].astype(np.complex128)
            peak = float(np.max(np.abs(xf), initial=0.0))
            return bool(np.all(np.abs(xf - yf) <= REPLAY_RTOL * peak + REPLAY_ATOL))
        return all(_close(a[k], b[k], arrays_a, arrays_b) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, arrays_a, arrays_b)
                                        for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float | int) and not isinstance(b, bool):
        return abs(a - b) <= REPLAY_RTOL * max(abs(a), abs(b)) + REPLAY_ATOL
    if isinstance(b, float) and isinstance(a, int) and not isinstance(a, bool):
        return _close(b, a, arrays_b, arrays_a)
    return type(a) is type(b) and a == b


def entry_parts_close(a: tuple[Any, Any, Any], b: tuple[Any, Any, Any]) -> list[str]:
    """The parts (``"cir"``, ``"echoes"``, ``"map"``) of two entries ``(cir, sector_echoes,
    room_map)`` that differ by more than the replay tolerance (:data:`REPLAY_RTOL`,
    :data:`REPLAY_ATOL`); empty when they agree within it. A different number of echoes,
    another flag or quality is a difference however small the numbers' are."""
    out = []
    for part, x, y in (("cir", a[0], b[0]), ("echoes", a[1], b[1]), ("map", a[2], b[2])):
        arrays_x: dict[str, np.ndarray] = {}
        arrays_y: dict[str, np.ndarray] = {}
        if part == "map":
            ex = None if x is None else _map_to_json(x)
            ey = None if y is None else _map_to_json(y)
        else:
            ex = None if x is None else _encode_value(x, part, arrays_x)
            ey = None if y is None else _encode_value(y, part, arrays_y)
        if not _close(ex, ey, arrays_x, arrays_y):
            out.append(part)
    return out
