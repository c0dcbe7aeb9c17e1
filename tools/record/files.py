"""Crash-safe file operations of the recorder: atomic replacement and new directories."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from sectormap.tools.record.errors import RecordingError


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


def atomic_write_text(path: Path, text: str, *, durable: bool) -> None:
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
    """Raise :class:`RecordingError` now if ``path`` exists, or its nearest existing
    ancestor is not a writable directory, before a session spends time opening devices and
    calibrating (the recorder repeats the check atomically when it creates the directory)."""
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
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RecordingError(f"cannot create recording directory {p}: {parent} is not "
                             f"writable")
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


def read_json(path: Path) -> object:
    """The JSON document in ``path``; :class:`RecordingError` naming the file when it cannot
    be read, is not UTF-8 or is not JSON (with the line of the error)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{path} is not UTF-8 text (byte {exc.start})") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{path} is not valid JSON (line {exc.lineno}: "
                             f"{exc.msg})") from exc
