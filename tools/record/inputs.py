"""Estimator-input recordings: what an estimator was fed, so that its maps can be replayed.

A process that estimates from echoes it did not compute itself — the fusion of the
distributed pipeline — records, for every sweep it fed to its estimator, the node, the
sweep's echoes, the pose it used, the sweep's capture time and the map that came out.
``sectormap replay DIR`` feeds the same sequence to a new estimator of the same kind and
checks that every map comes out bit for bit the same.

Layout (``docs/formats.md``)::

    DIR/
      inputs.json            manifest: schema, estimator name, radio, known poses, versions
      derived/d-000000.npz   the entries (:mod:`.derived` chunks, with ``pose`` and ``time_s``)

The manifest is written when the recording is created and again, with ``complete: true``
and the entry count, when it is closed; chunks are written atomically, so a killed process
leaves a recording whose entries up to the last chunk replay.
"""

from __future__ import annotations

import dataclasses
import json
import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from sectormap.dsp.types import SectorEchoes
from sectormap.estimator.types import NodePose, RoomMap
from sectormap.firmware_iface.base import ConfigError, RadioConfig
from sectormap.tools import software_version
from sectormap.tools.record.derived import (
    DEFAULT_FLUSH_ENTRIES,
    DerivedEntry,
    DerivedWriter,
    load_derived,
)
from sectormap.tools.record.errors import RecordingError
from sectormap.tools.record.files import atomic_write_text, create_recording_dir, read_json

INPUTS_SCHEMA = "sectormap.estimator-inputs"
INPUTS_SCHEMA_VERSION = "1.0"
MANIFEST_NAME = "inputs.json"


def is_input_recording(path: str | os.PathLike) -> bool:
    """True when ``path`` is a directory holding an estimator-input recording."""
    return (Path(path) / MANIFEST_NAME).is_file()


class InputRecorder:
    """Records every (sweep → estimator → map) step of an estimating process.

    ``estimator``: the estimator's registry name; ``radio``: the settings it was built with;
    ``poses``: the poses known before any sweep; ``extra``: more JSON-ready manifest fields
    (e.g. the processing code's digest). The directory must not exist yet.
    """

    def __init__(self, path: str | os.PathLike, *, estimator: str, radio: RadioConfig,
                 poses: Sequence[NodePose] = (), durable: bool = True,
                 flush_entries: int = DEFAULT_FLUSH_ENTRIES,
                 extra: Mapping[str, object] | None = None) -> None:
        self.path = create_recording_dir(path)
        self.durable = durable
        self.entries = 0
        self._closed = False
        self.manifest = {
            "schema": INPUTS_SCHEMA, "schema_version": INPUTS_SCHEMA_VERSION,
            "software_version": software_version(), "session_id": uuid.uuid4().hex,
            "estimator": estimator, "radio": dataclasses.asdict(radio),
            "poses": [dataclasses.asdict(q) for q in poses], "complete": False, "entries": None,
            **dict(extra or {}),
        }
        self._write_manifest()
        self.derived = DerivedWriter(self.path / "derived", flush_entries=flush_entries,
                                     durable=durable,
                                     software_version=self.manifest["software_version"],
                                     session_id=self.manifest["session_id"])

    def _write_manifest(self) -> None:
        try:
            text = json.dumps(self.manifest, indent=1, allow_nan=False) + "\n"
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{self.path / MANIFEST_NAME}: cannot store the manifest: "
                                 f"{exc}") from exc
        atomic_write_text(self.path / MANIFEST_NAME, text, durable=self.durable)

    def add(self, *, node_id: int, sweep_id: int, sector_echoes: Sequence[SectorEchoes],
            pose: NodePose | None, time_s: float, room_map: RoomMap | None) -> None:
        """Record one step: the estimator's inputs and the map it returned."""
        if self._closed:
            raise RecordingError(f"estimator-input recording {self.path} is closed")
        self.derived.add(node_id=node_id, sweep_id=sweep_id, session_seq=self.entries,
                         sector_echoes=tuple(sector_echoes), room_map=room_map, pose=pose,
                         time_s=time_s)
        self.entries += 1

    def close(self) -> None:
        """Write the pending entries and mark the recording complete."""
        if self._closed:
            return
        self._closed = True
        self.derived.close()
        self.manifest.update(complete=True, entries=self.entries)
        self._write_manifest()

    def __enter__(self) -> InputRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class InputRecording:
    """An estimator-input recording read back: its manifest fields and entries in order."""

    path: Path
    estimator: str
    radio: RadioConfig
    poses: tuple[NodePose, ...]
    complete: bool
    manifest: dict
    entries: tuple[DerivedEntry, ...]


def read_inputs(path: str | os.PathLike) -> InputRecording:
    """Read and check an estimator-input recording; :class:`RecordingError` names the file
    and field of anything wrong (an entry without its pose time, an unknown schema)."""
    p = Path(path)
    mpath = p / MANIFEST_NAME
    manifest = read_json(mpath)
    if not isinstance(manifest, dict) or manifest.get("schema") != INPUTS_SCHEMA:
        raise RecordingError(f"{mpath}: not an estimator-input recording (schema "
                             f"{manifest.get('schema') if isinstance(manifest, dict) else None!r}"
                             f", expected {INPUTS_SCHEMA!r})")
    version = manifest.get("schema_version")
    if not isinstance(version, str) or version.split(".")[0] != \
            INPUTS_SCHEMA_VERSION.split(".")[0]:
        raise RecordingError(f"{mpath}: schema version {version!r} cannot be read by this "
                             f"software (reads {INPUTS_SCHEMA_VERSION.split('.')[0]}.x)")
    try:
        radio = RadioConfig(**manifest["radio"])
        poses = tuple(NodePose(**q) for q in manifest.get("poses", []))
        estimator = manifest["estimator"]
        if not isinstance(estimator, str):
            raise TypeError(f"estimator must be a string, got {estimator!r}")
    except (KeyError, TypeError, ConfigError) as exc:
        raise RecordingError(f"{mpath}: manifest invalid: {exc}") from exc
    entries = tuple(load_derived(p / "derived"))
    for e in entries:
        if e.time_s is None or e.sector_echoes is None:
            raise RecordingError(f"{p / 'derived'}: entry {e.session_seq} lacks its echoes "
                                 f"or time_s (not an estimator-input entry)")
    return InputRecording(path=p, estimator=estimator, radio=radio, poses=poses,
                          complete=bool(manifest.get("complete")), manifest=manifest,
                          entries=entries)
