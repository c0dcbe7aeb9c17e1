"""``sectormap survey`` publishes its map stream with the same stream options as the
fusion (``--pub``, ``--snapshot``, ``--hwm``, ``--heartbeat-s``, CURVE); without them it
binds the session file's ``stream.map_endpoint`` / ``stream.snapshot_endpoint``. The survey
runs as its own process on the simulated pair; every wait is for a line, a message or the
process (the time bound is a hang guard)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import pytest

from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import CurveClientKeys, StreamClient

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 180
EPHEMERAL = "tcp://127.0.0.1:*"
SYNC_TIMEOUT_S = 60.0  # a hang guard: the survey calibrates its nodes before it publishes
STREAM_LINE = re.compile(r"map stream on (\S+) \(snapshots (\S+)\)")


def _survey(*argv: str) -> tuple[subprocess.Popen, str, str]:
    """Start ``sectormap survey --sim`` until interrupted; return it and its endpoints (from
    the status line it prints when the stream is up)."""
    proc = subprocess.Popen([sys.executable, "-m", "sectormap.tools.cli", "survey", "--sim",
                             "--sweeps", "0", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        m = STREAM_LINE.search(line)
        if m:
            return proc, m.group(1), m.group(2)
    proc.wait()
    raise AssertionError(f"survey exited ({proc.returncode}) without a stream: {seen[-20:]}")


def _stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGINT)  # stops after the current sweep, like Ctrl-C
    proc.communicate()
    return proc.returncode


def _next_map(c: StreamClient) -> s.Message:
    while True:
        ev = c.recv(1.0)
        if ev is not None and ev.kind in ("update", "snapshot") and ev.topic == s.TOPIC_MAP:
            return ev.message



def test_survey_takes_the_fusions_stream_options_curve_included(keys):
    key_dir, authorized = keys
    proc, pub, snapshot = _survey("--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--hwm", "50",
                                  "--heartbeat-s", "0.1",
                                  "--curve-secret", str(key_dir / "server.key_secret"),
                                  "--curve-authorized", str(authorized))
    try:
        assert not pub.endswith(":*") and not snapshot.endswith(":*")
        server_key = key_dir / "server.key"
        with StreamClient(pub, snapshot, curve=CurveClientKeys(
                key_dir / "viewer.key_secret", server_key), heartbeat_events=True) as good, \
                StreamClient(pub, snapshot, curve=CurveClientKeys(
                    key_dir / "intruder.key_secret", server_key)) as bad:
            good.sync(SYNC_TIMEOUT_S)
            assert good.heartbeat_interval_s == 0.1  # --heartbeat-s
            m = _next_map(good)
            assert m.body["walls_m"] is not None
            with pytest.raises(StreamError, match="not authorised"):
                bad.sync(1.0)
            assert bad.counters["received"] == 0
    finally:
        code = _stop(proc)
    assert code == 0


def test_survey_binds_the_session_files_endpoints_by_default():
    proc, pub, snapshot = _survey("--set", f"stream.map_endpoint={EPHEMERAL}",
                                  "--set", f"stream.snapshot_endpoint={EPHEMERAL}")
    try:
        with StreamClient(pub, snapshot) as c:
            c.sync(SYNC_TIMEOUT_S)
            assert c.heartbeat_interval_s == s.DEFAULT_HEARTBEAT_INTERVAL_S
            _next_map(c)
    finally:
        code = _stop(proc)
    assert code == 0


def test_survey_refuses_half_a_curve_configuration():
    proc = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "survey", "--sim",
                           "--sweeps", "1", "--pub", EPHEMERAL, "--snapshot", "none",
                           "--curve-secret", "server.key_secret"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "CURVE needs both --curve-secret and --curve-authorized" in proc.stderr
