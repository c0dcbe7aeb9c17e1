"""``sectormap agent`` on each registered sweep source, as a separate process: a real
node addressed by its args string and switch URL (here a simulated device behind pyusb and
a pyserial URL), with the pose it was given; bad source options are refused by name."""

from __future__ import annotations

import subprocess
import sys

import pytest
from processes import start, stop_all

from sectormap.estimator.types import NodePose
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.net import StreamClient

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 120  # hang guard: a process start, calibration and three sweeps
EPHEMERAL = "tcp://127.0.0.1:*"


def test_an_agent_on_a_node_addressed_by_args_publishes_its_dsp_echoes_with_its_pose():
    proc, ready = start("agent", "--node", "2", "--source", "node", "--radio",
                        "sim:scenario=paper-room,pair=3,node=2,serial=AGENT2", "--switch",
                        "sp8tsim://AGENT2", "--pose", "1.5,-0.5,90", "--pub", EPHEMERAL,
                        "--snapshot", EPHEMERAL, what="agent")
    frames = []
    try:
        with StreamClient(ready["pub"], ready["snapshot"], topics=(s.TOPIC_ECHOES,)) as c:
            c.sync(30.0)
            while len(frames) < 3:
                ev = c.recv(1.0)
                if ev is not None and ev.kind in ("update", "snapshot"):
                    frames.append(s.echo_frame_from_message(ev.message))
    finally:
        codes = stop_all([proc])
    assert codes == [0]
    assert [f.node_id for f in frames] == [2, 2, 2]
    assert all(f.pose == NodePose(2, 1.5, -0.5, 90.0) for f in frames)
    assert all(f.truth is None for f in frames)  # a real node knows no ground truth
    ids = [f.sweep_id for f in frames]
    assert ids == sorted(ids) and len(set(ids)) == 3
    assert all(len(f.sectors) == 8 and sum(len(se.echoes) for se in f.sectors) > 0
               for f in frames)


@pytest.mark.parametrize(("argv", "message"), [
    (["--source", "node"], "--source node needs --radio ARGS and --switch URL"),
    (["--source", "node", "--radio", "usb:serial=X", "--switch", "/dev/null", "--pose", "1"],
     "--pose must be X,Y[,HEADING]"),
])
def test_bad_source_options_are_refused_in_one_line(argv, message):
    run = subprocess.run([sys.executable, "-m", "sectormap.tools.cli", "agent", "--node", "1",
                          *argv], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert message in run.stderr and "Traceback" not in run.stderr
