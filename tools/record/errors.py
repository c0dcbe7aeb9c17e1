"""Errors of recordings, and the damage a salvaging reader reports instead of raising."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sectormap.firmware_iface.base import SectormapError


class RecordingError(SectormapError):
    """A recording cannot be written or read (bad metadata, truncated data, wrong schema)."""


@dataclass(frozen=True)
class Damage:
    """One problem found in a recording: the file, what is wrong with it, and what of the
    recording that costs (``lost``)."""

    path: Path
    problem: str
    lost: str

    def __str__(self) -> str:
        return f"{self.path}: {self.problem} ({self.lost})"

    def to_dict(self) -> dict:
        return {"path": str(self.path), "problem": self.problem, "lost": self.lost}
