"""Child processes of the session tests: stopping them, and running them on one frozen copy
of the code.

``stop_child`` ends a child with a signal (SIGKILL by default), waits for it within a bound
and closes its pipes. ``code_snapshot`` copies the sectormap packages into a directory and
returns the environment that makes a child import that copy, so a live session and its
replay run exactly the same code even while the working tree changes under the test.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from pathlib import Path

CHILD_EXIT_TIMEOUT_S = 30.0  # a signalled child must be gone within this
PACKAGES = ("firmware_iface", "dsp", "estimator", "tools")  # installed as sectormap.<name>


def stop_child(proc: subprocess.Popen, sig: int = signal.SIGKILL,
               timeout_s: float = CHILD_EXIT_TIMEOUT_S) -> int:
    """Send ``sig`` to a running ``proc``, wait up to ``timeout_s`` (then SIGKILL), close its
    pipes; returns its exit code (negative signal number when a signal ended it)."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)
    for pipe in (proc.stdin, proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()
    return proc.returncode


def _not_numba_cache(directory: str, names: list[str]) -> list[str]:
    """copytree filter: byte code is left behind, numba's cache files are copied."""
    if Path(directory).name == "__pycache__":
        return [n for n in names if not n.endswith((".nbi", ".nbc"))]
    return [n for n in names if n.endswith(".pyc")]


def code_snapshot(dest: Path) -> dict[str, str]:
    """Copy the sectormap packages of this checkout to ``dest/sectormap`` and return an
    environment whose ``PYTHONPATH`` puts that copy before the installed one."""
    src_root = Path(__file__).resolve().parent.parent
    pkg = dest / "sectormap"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""sectormap (test snapshot)."""\n')
    for name in PACKAGES:
        # numba's cache of the compiled detector goes along (index and code, valid while
        # the source file keeps its size and mtime, which copytree keeps): the copy does not
        # compile it again
        shutil.copytree(src_root / name, pkg / name, ignore=_not_numba_cache)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(dest), env.get("PYTHONPATH")]))
    return env
