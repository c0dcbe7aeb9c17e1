"""The recording format: schema names, SigMF datatypes and the field checks shared by the
SigMF writer (:mod:`.writer`) and reader (:mod:`.reader`). ``docs/formats.md`` documents it.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from sigmf import __specification__

from sectormap.estimator.types import NodePose
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import BAD_CAPTURE_FLAGS, CaptureFlags, ConfigError, RadioConfig
from sectormap.tools.record.errors import RecordingError

# Schema of the sectormap fields inside the SigMF metadata. Readers accept the same major
# version and refuse any other; bump the minor version for additive changes only.
RECORDING_SCHEMA = "sectormap.recording"
RECORDING_SCHEMA_VERSION = "1.3"  # 1.1: sectormap:crc32 of every dwell; 1.2: antenna:model,
#                                   sectormap:sector_azimuth_deg (no antenna:azimuth_angle);
#                                   1.3: sectormap:cir_recipe (how to rebuild the CIRs)
SECTORMAP_EXTENSION = {"name": "sectormap", "version": "1.0.0", "optional": True}
ANTENNA_EXTENSION = {"name": "antenna", "version": "1.0.0", "optional": True}
DEFAULT_SWEEPS_PER_SEGMENT = 256  # ~13 s of one node at 20 sweeps/s; bounds meta rewrites
COLLECTION_NAME = "session"
UNKNOWN_SAMPLE_OFFSET = -1  # Capture.sample_offset when no frame header of the dwell arrived

FORMAT_TO_DATATYPE = {"ci16": "ci16_le", "ci32": "ci32_le"}
DATATYPE_TO_DTYPE = {"ci16_le": np.dtype("<i2"), "ci32_le": np.dtype("<i4")}
NOT_GOOD_FLAGS = int(BAD_CAPTURE_FLAGS | CaptureFlags.SECTOR_UNVERIFIED)  # as Capture.good
SEGMENT_RE = re.compile(r"^node(\d+)-(\d{3,})\.sigmf-meta$")


def iso_utc(timestamp_s: float) -> str:
    """ISO 8601 UTC with microseconds, as SigMF's ``core:datetime`` wants it."""
    t = dt.datetime.fromtimestamp(timestamp_s, tz=dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def flag_names(flags: int) -> list[str]:
    return [f.name for f in CaptureFlags if f and (flags & f) == f and f.name]


_ANTENNA_KEYS = {  # SessionRecorder(antenna=...) key -> (SigMF antenna field, default)
    "gain_dbi": ("antenna:gain", k.DEFAULT_SECTOR_PEAK_GAIN_DBI),
    "beamwidth_deg": ("antenna:horizontal_beam_width", k.DEFAULT_SECTOR_BEAMWIDTH_DEG),
    "elevation_beamwidth_deg": ("antenna:vertical_beam_width",
                                k.DEFAULT_ELEVATION_BEAMWIDTH_DEG),
}


# the antenna extension's one required global field; a session may name its antennas
# (SessionRecorder(antenna={"model": …}))
DEFAULT_ANTENNA_MODEL = "sectormap sector array: 8 x 45-degree sectors behind an SP8T switch"
ANTENNA_ELEVATION_DEG = 0.0  # the sectors' main beams are horizontal


def antenna_fields(antenna: Mapping[str, float | str] | None) -> dict[str, float | str]:
    """The global ``antenna:*`` fields of the sector antennas in use: ``antenna:model``
    (required by the SigMF antenna extension), gain and beam widths."""
    given = dict(antenna or {})
    model = given.pop("model", DEFAULT_ANTENNA_MODEL)
    if not isinstance(model, str) or not model.strip():
        raise RecordingError(f"antenna.model must be a non-empty string, got {model!r}")
    unknown = sorted(set(given) - set(_ANTENNA_KEYS))
    if unknown:
        raise RecordingError(f"antenna has unknown field(s) {unknown}; known: "
                             f"{sorted(_ANTENNA_KEYS) + ['model']}")
    out: dict[str, float | str] = {"antenna:model": model}
    for key, (field_name, default) in _ANTENNA_KEYS.items():
        value = given.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
            raise RecordingError(f"antenna.{key} must be a number, got {value!r}")
        out[field_name] = float(value)
    return out


def sigmf_spec_version() -> str:
    return __specification__


def pose_dict(node_id: int, pose: object) -> dict:
    if isinstance(pose, Mapping):
        d = dict(pose)
    elif dataclasses.is_dataclass(pose):
        d = dataclasses.asdict(pose)
    else:
        raise RecordingError(f"pose of node {node_id} must be a NodePose or a dict, got "
                             f"{type(pose).__name__}")
    d["node_id"] = int(node_id)
    return jsonable(d, f"poses[{node_id}]")


def recorded_pose(q: Mapping) -> NodePose:
    """A pose of a recording's ``sectormap:poses``: heading absent is 0, null unknown
    (node 1's: the room's orientation was to be found, node 2's pose relative to node 1);
    ``x_m``, ``y_m`` and heading all null: node 2's pose unknown relative to node 1."""
    heading = q.get("heading_deg", 0.0)
    x, y = q["x_m"], q["y_m"]
    if x is None and y is None and heading is None:
        return NodePose(int(q["node_id"]), None, None, None)
    return NodePose(int(q["node_id"]), float(x), float(y),
                    None if heading is None else float(heading))


def jsonable(obj: object, name: str) -> object:
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{name} cannot be stored in the recording metadata: {exc}") from exc


REQUIRED_GLOBAL = {
    "core:datatype": str, "core:sample_rate": (int, float), "sectormap:schema": str,
    "sectormap:schema_version": str, "sectormap:node_id": int, "sectormap:radio": dict,
    "sectormap:committed": dict,
}
REQUIRED_ANNOTATION = {
    "core:sample_start": int, "core:sample_count": int, "sectormap:node_id": int,
    "sectormap:sweep_id": int, "sectormap:sector": int, "sectormap:capture_id": int,
    "sectormap:session_seq": int, "sectormap:sample_offset": int,
    "sectormap:timestamp_s": (int, float), "sectormap:period_length": int,
    "sectormap:periods": int, "sectormap:discard_periods": int,
    "sectormap:full_scale": (int, float), "sectormap:flags": int,
}


def radio_config(g: Mapping, meta_path: Path) -> RadioConfig:
    """``sectormap:radio`` as a :class:`RadioConfig`; :class:`RecordingError` naming the
    field when a value is missing, unknown or of the wrong type or range."""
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


def check_layout(a: Mapping, datatype: str, radio: RadioConfig, where: str) -> None:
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


def check_fields(obj: Mapping, spec: Mapping[str, type | tuple[type, ...]], where: str) -> None:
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
