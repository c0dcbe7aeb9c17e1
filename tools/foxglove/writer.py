"""MCAP files of sectormap's Foxglove topics, shared by the export and a live session.

:func:`check_new_mcap_path` refuses an existing file (unless overwriting is asked for)
before a command spends time on its input; :func:`open_mcap_file` attaches an MCAP writer
(foxglove-sdk's: zstd-compressed chunks, a summary and message indexes, written when it is
closed) to a foxglove-sdk context, for every topic but the live-only ``/status``.
"""

from __future__ import annotations

import os
from pathlib import Path

import foxglove

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.foxglove.messages import TOPIC_STATUS

NOT_IN_MCAP = frozenset({TOPIC_STATUS})  # live-only topics


def check_new_mcap_path(path: str | os.PathLike, *, overwrite: bool = False,
                        option: str = "--mcap") -> Path:
    """``path`` as a :class:`Path`; :class:`ConfigError` when it exists (and not
    ``overwrite``), is a directory, or its directory does not exist."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a directory", key="mcap", value=str(p))
    if p.exists() and not overwrite:
        raise ConfigError(f"{p} exists (give --force to overwrite it)", key="mcap",
                          value=str(p))
    if not p.parent.is_dir():
        raise ConfigError(f"{option} {p}: directory {p.parent} does not exist", key="mcap",
                          value=str(p))
    return p


def open_mcap_file(path: str | os.PathLike, context: foxglove.Context, *,
                   overwrite: bool = False) -> foxglove.mcap.MCAPWriter:
    """An MCAP writer of ``context``'s channels (all but :data:`NOT_IN_MCAP`) on ``path``,
    checked by :func:`check_new_mcap_path`. Close it (in a ``finally``) to write the
    summary: a process killed before that leaves a file without one."""
    p = check_new_mcap_path(path, overwrite=overwrite)
    try:
        return foxglove.open_mcap(p, allow_overwrite=overwrite, context=context,
                                  channel_filter=lambda ch: ch.topic not in NOT_IN_MCAP)
    except Exception as exc:  # the SDK raises its own error types (e.g. the file exists)
        raise ConfigError(f"cannot write MCAP file {p}: {exc}", key="mcap",
                          value=str(p)) from exc
