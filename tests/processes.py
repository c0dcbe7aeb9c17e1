"""``sectormap`` server commands (agents, fusion) as child processes of a test.

``start`` runs ``sectormap ARGV…`` and waits for the one JSON ``ready`` line every server
command prints once its sockets are bound; ``stop_all`` ends the children with SIGTERM
(their clean shutdown path) and returns their exit codes.
"""

from __future__ import annotations

import json
import selectors
import subprocess
import sys
import time

READY_TIMEOUT_S = 60.0  # a child that is not ready by then has failed (hang guard only)
EXIT_TIMEOUT_S = 30.0
EPHEMERAL = "tcp://127.0.0.1:*"  # a socket bound to a free port on the loopback


def start(*argv: str, what: str = "", timeout_s: float = READY_TIMEOUT_S
          ) -> tuple[subprocess.Popen, dict]:
    """Start ``sectormap *argv``; return the process and its ``ready`` record."""
    proc = subprocess.Popen([sys.executable, "-m", "sectormap.tools.cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if sel.select(timeout=0.5):
                line = proc.stdout.readline()
                if not line:
                    break  # stdout closed: the child exited
                if line.lstrip().startswith("{"):
                    record = json.loads(line)
                    if record.get("event") == "ready":
                        return proc, record
        proc.kill()
        _, err = proc.communicate(timeout=EXIT_TIMEOUT_S)
        raise AssertionError(f"{what or argv[0]} not ready (exit {proc.returncode}): "
                             f"{err[-2000:]}")
    finally:
        sel.close()


def stop_all(procs: list[subprocess.Popen]) -> list[int]:
    """SIGTERM every child still running, wait for each (SIGKILL after
    :data:`EXIT_TIMEOUT_S`), close their pipes; return their exit codes in order."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    codes = []
    for p in procs:
        try:
            p.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=EXIT_TIMEOUT_S)
        for pipe in (p.stdout, p.stderr):
            if pipe is not None:
                pipe.close()
        codes.append(p.returncode)
    return codes


def survey_stream(*argv: str) -> tuple[subprocess.Popen, str, str]:
    """A simulated survey (``survey --sim --sweeps 0`` plus ``argv``) streaming on
    ephemeral 127.0.0.1 ports until stopped: (process, map endpoint, snapshot endpoint),
    read from the line it logs when its stream is bound."""
    import re
    proc = subprocess.Popen([sys.executable, "-m", "sectormap.tools.cli", "survey", "--sim",
                             "--sweeps", "0", "--pub", EPHEMERAL,
                             "--snapshot", EPHEMERAL, *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        found = re.search(r"map stream on (\S+) \(snapshots (\S+)\)", line)
        if found:
            return proc, found.group(1), found.group(2)
    proc.wait()
    raise AssertionError(f"survey exited ({proc.returncode}) without a stream: {seen[-20:]}")


def start_pair_and_fusion(agent_argv: tuple[str, ...], procs: list[subprocess.Popen],
                          fusion_argv: tuple[str, ...] = ()) -> dict:
    """Two agents (``agent --node N`` plus ``agent_argv``, on ephemeral 127.0.0.1 ports) and
    the fusion subscribed to both (plus ``fusion_argv``); every process is appended to
    ``procs`` as it starts (the caller stops them with :func:`stop_all`). Returns the
    fusion's ``ready`` record."""
    argv = ["fusion", "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, *fusion_argv]
    for node in (1, 2):
        p, ready = start("agent", "--node", str(node), *agent_argv, "--pub", EPHEMERAL,
                         "--snapshot", EPHEMERAL, what=f"agent {node}")
        procs.append(p)
        argv += ["--agent", f"{ready['pub']},{ready['snapshot']}"]
    p, fusion = start(*argv, what="fusion")
    procs.append(p)
    return fusion
