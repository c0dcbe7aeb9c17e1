"""A running session's own Foxglove output: ``survey``/``fusion`` ``--mcap FILE`` (read back
with the ``mcap`` package) and ``survey --foxglove [HOST:]PORT`` (a Foxglove WebSocket
client in this test, the ``websockets`` package). Real processes; every wait is on a line
or a message, the timeouts only guard against hangs."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys

import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

from sectormap.tools.cli import main  # noqa: E402
from sectormap.tools.foxglove import messages as fm  # noqa: E402
from sectormap.tools.record.derived import load_derived  # noqa: E402
from sectormap.tools.record.inputs import read_inputs  # noqa: E402
from sectormap.tools.record.reader import RecordingReader  # noqa: E402
from sectormap.tools.stream import schema as s  # noqa: E402
from sectormap.tools.stream.net import StreamClient  # noqa: E402
from tests.processes import start, stop_all  # noqa: E402
from tests.test_foxglove_live import _client  # noqa: E402
from tests.test_stream_survey import STREAM_LINE  # noqa: E402

pytestmark = pytest.mark.usefixtures("compiled_detector", "time_bound")
TIME_BOUND_S = 300
SURVEY_TIMEOUT_S = 240.0  # hang guard of a survey subprocess
EPHEMERAL = "tcp://127.0.0.1:*"
LIVE_TOPICS = {fm.TOPIC_ROOM, fm.TOPIC_MAP, fm.TOPIC_TF, fm.TOPIC_POSES, fm.TOPIC_RAYS,
               fm.TOPIC_ECHOES, fm.TOPIC_CIR}
SWEEPS = 4


def _survey(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sectormap.tools.cli", "survey", "--sim",
                             *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _read(path):
    """``(summary, metadata, {topic: [(log_time, raw bytes, decoded)]})`` in file order."""
    by_topic: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                value = json.loads(message.data)  # strict JSON: no NaN
            else:
                value = DecoderFactory().decoder_for("protobuf", schema)(message.data)
            by_topic.setdefault(channel.topic, []).append(
                (message.log_time, bytes(message.data), value))
    return summary, metadata, by_topic


def _capture_times_ns(rec) -> dict[int, int]:
    """{session_seq: the sweep's last dwell time (ns)} from the raw SigMF recording."""
    times: dict[int, float] = {}
    for seg in RecordingReader(rec).segments:
        for a in seg.annotations:
            seq = a["sectormap:session_seq"]
            times[seq] = max(times.get(seq, 0.0), a["sectormap:timestamp_s"])
    return {seq: fm.log_time_ns(t) for seq, t in times.items()}


@pytest.fixture(scope="module")
def live_mcap(tmp_path_factory, compiled_detector):
    """A simulated survey with ``--mcap`` and ``--record``: (mcap, recording, its JSON)."""
    d = tmp_path_factory.mktemp("live")
    out, rec = d / "live.mcap", d / "rec"
    proc = _survey("--sweeps", str(SWEEPS), "--mcap", str(out), "--record", str(rec),
                   "--no-stream", "--json")
    stdout, stderr = proc.communicate(timeout=SURVEY_TIMEOUT_S)
    assert proc.returncode == 0, stderr[-3000:]
    return out, rec, json.loads(stdout)


def test_a_surveys_mcap_has_every_topic_one_message_per_sweep_on_the_capture_clock(live_mcap):
    out, rec, result = live_mcap
    summary, metadata, msgs = _read(out)
    assert {c.topic for c in summary.channels.values()} == LIVE_TOPICS == set(msgs)
    entries = load_derived(rec / "derived")
    sweeps = result["summary"]["sweeps"]
    assert sum(sweeps.values()) - result["summary"]["processing_errors"] == len(entries) \
        == 2 * SWEEPS
    assert len(msgs[fm.TOPIC_ECHOES]) == len(msgs[fm.TOPIC_CIR]) == len(entries)
    with_map = [e for e in entries if e.room_map is not None]
    assert with_map and len(msgs[fm.TOPIC_MAP]) == len(msgs[fm.TOPIC_ROOM]) == len(with_map)
    assert result["foxglove"]["messages"] == {t: len(v) for t, v in msgs.items()}
    assert metadata["sectormap"]["entries"] == str(len(entries))
    assert metadata["sectormap"]["source"] == "survey"
    assert json.loads(metadata["sectormap"]["truth_walls_m"]) == result["truth"]["walls_m"]

    # log times: the sweeps' capture times, in order
    times = _capture_times_ns(rec)
    assert [t for t, _, _ in msgs[fm.TOPIC_ECHOES]] == [times[e.session_seq] for e in entries]
    for topic, items in msgs.items():
        logged = [t for t, _, _ in items]
        assert logged == sorted(logged), topic
    echo_times = [t for t, _, _ in msgs[fm.TOPIC_ECHOES]]
    assert len(set(echo_times)) == len(echo_times)  # one sweep, one capture time

    # every map is the survey's map of that sweep; the last is the one it printed
    maps = {(e.node_id, e.sweep_id): e.room_map for e in with_map}
    for (t, _, m), e in zip(msgs[fm.TOPIC_MAP], with_map, strict=True):
        assert (m["node_id"], m["sweep_id"]) == (e.node_id, e.sweep_id)
        assert t == times[e.session_seq]
        assert m["walls_m"] == list(maps[e.node_id, e.sweep_id].walls_m)  # metres, exactly
        assert m["sigma_m"] == list(maps[e.node_id, e.sweep_id].sigma_m)
        assert m["truth_walls_m"] == result["truth"]["walls_m"]
    final = msgs[fm.TOPIC_MAP][-1][2]
    assert final["walls_m"] == result["map"]["walls_m"]
    assert final["sigma_m"] == result["map"]["sigma_m"]
    room = next(e for e in msgs[fm.TOPIC_ROOM][-1][2].entities if e.id == "room")
    xs = sorted({p.x for p in room.lines[0].points})
    ys = sorted({p.y for p in room.lines[0].points})
    assert [xs[0], xs[1], ys[0], ys[1]] == result["map"]["walls_m"]


def test_the_live_mcap_has_the_exports_messages_byte_for_byte(live_mcap):
    """One home for every message: the export of the survey's recording writes the same
    bytes at the same log times as the survey did live."""
    out, rec, _ = live_mcap
    exported = out.parent / "exported.mcap"
    assert main(["export", str(rec), "--mcap", str(exported)]) == 0
    _, _, live = _read(out)
    _, _, again = _read(exported)
    assert set(live) == set(again)
    for topic in live:
        assert [(t, raw) for t, raw, _ in live[topic]] == \
            [(t, raw) for t, raw, _ in again[topic]], topic


def test_an_existing_mcap_file_is_refused_unless_force(tmp_path, capsys):
    out = tmp_path / "old.mcap"
    out.write_bytes(b"keep me")
    assert main(["survey", "--sim", "--sweeps", "1", "--no-stream", "--mcap", str(out)]) == 1
    assert "exists" in capsys.readouterr().err and out.read_bytes() == b"keep me"
    assert main(["survey", "--sim", "--sweeps", "1", "--no-stream", "--quiet", "--mcap",
                 str(out), "--force"]) == 0
    summary, _, msgs = _read(out)
    assert len(msgs[fm.TOPIC_ECHOES]) == 2


def test_without_the_foxglove_extra_mcap_and_foxglove_are_a_config_error(
        tmp_path, monkeypatch, capsys):
    for name in ("foxglove", "sectormap.tools.foxglove.writer", "sectormap.tools.foxglove.live"):
        monkeypatch.setitem(sys.modules, name, None)  # import fails
    for option in (["--mcap", str(tmp_path / "x.mcap")], ["--foxglove", "0"]):
        assert main(["survey", "--sim", "--sweeps", "1", "--no-stream", *option]) == 1
        err = capsys.readouterr().err
        assert "pip install 'sectormap[foxglove]'" in err, err
    assert main(["fusion", "--mcap", str(tmp_path / "y.mcap")]) == 1
    assert "pip install 'sectormap[foxglove]'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_a_survey_that_fails_midway_leaves_a_complete_mcap(tmp_path, monkeypatch):
    """An error inside the session (here raised by the publish step after three sweeps)
    still closes the file: summary, index and the metadata naming the error."""
    from sectormap.tools.commands import survey
    real = survey.run_session

    def failing(*args, publish, **kw):
        n = []

        def pub(result):
            publish(result)
            n.append(1)
            if len(n) == 3:
                raise RuntimeError("disk on fire")
        return real(*args, publish=pub, **kw)
    monkeypatch.setattr(survey, "run_session", failing)
    out = tmp_path / "cut.mcap"
    with pytest.raises(RuntimeError, match="disk on fire"):
        survey.cmd_survey(_survey_args(["--sim", "--sweeps", "5", "--no-stream", "--quiet",
                                        "--mcap", str(out)]))
    summary, metadata, msgs = _read(out)
    assert summary is not None and summary.statistics.channel_message_counts
    assert len(msgs[fm.TOPIC_ECHOES]) == 3
    assert "disk on fire" in metadata["sectormap"]["error"]


def _survey_args(argv):
    import argparse

    from sectormap.tools.commands import survey
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    survey.register(sub)
    return p.parse_args(["survey", *argv])


def test_ctrl_c_ends_a_survey_with_a_complete_mcap(tmp_path):
    """SIGINT (Ctrl-C) once two maps were published: the survey stops after the sweep and
    the MCAP file is complete, with the maps of every sweep it recorded."""
    out, rec = tmp_path / "stopped.mcap", tmp_path / "rec"
    proc = _survey("--sweeps", "0", "--mcap", str(out), "--record", str(rec), "--pub",
                   EPHEMERAL, "--snapshot", EPHEMERAL)
    try:
        stream = None
        for line in proc.stderr:  # printed once the map stream is bound
            stream = STREAM_LINE.search(line)
            if stream:
                break
        assert stream is not None, proc.poll()
        with StreamClient(stream.group(1), stream.group(2), topics=[s.TOPIC_MAP]) as client:
            client.sync(60.0)
            maps = 0
            while maps < 2:
                ev = client.recv(1.0)
                maps += ev is not None and ev.kind == "update"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=SURVEY_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr[-3000:]
    assert "stopped by interrupt" in stdout
    summary, metadata, msgs = _read(out)
    assert summary is not None and metadata["sectormap"]["source"] == "survey"
    entries = load_derived(rec / "derived")
    with_map = [e for e in entries if e.room_map is not None]
    assert len(msgs[fm.TOPIC_ECHOES]) == len(entries)
    assert len(msgs[fm.TOPIC_MAP]) == len(with_map) >= 2
    assert msgs[fm.TOPIC_MAP][-1][2]["walls_m"] == list(with_map[-1].room_map.walls_m)


def test_a_foxglove_client_sees_the_surveys_maps_in_process(tmp_path):
    rec = tmp_path / "rec"
    proc = _survey("--sweeps", "0", "--foxglove", "127.0.0.1:0", "--record", str(rec),
                   "--no-stream", "--quiet", "--json")
    try:
        url = None
        for line in proc.stderr:
            if line.startswith("foxglove WebSocket on "):
                url = line.split()[3]
                break
        assert url is not None and url.startswith("ws://127.0.0.1:"), proc.poll()
        stopped = []

        def done(topic: str, value: object, got: dict) -> bool:
            if not stopped and len(got.get(fm.TOPIC_MAP, [])) >= 2:
                proc.send_signal(signal.SIGINT)  # stops after the current sweep
                stopped.append(True)
            return bool(stopped) and topic == fm.TOPIC_STATUS and value["ended"]
        got = asyncio.run(asyncio.wait_for(_client(url, done, until_closed=True), SURVEY_TIMEOUT_S))
        stdout, stderr = proc.communicate(timeout=SURVEY_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr[-3000:]
    result = json.loads(stdout)
    assert result["foxglove"]["foxglove"] == url
    entries = load_derived(rec / "derived")
    maps = {(e.node_id, e.sweep_id): e.room_map for e in entries if e.room_map is not None}
    assert len(got[fm.TOPIC_MAP]) >= 2
    for m in got[fm.TOPIC_MAP]:
        assert m["walls_m"] == list(maps[m["node_id"], m["sweep_id"]].walls_m)
        assert m["sigma_m"] == list(maps[m["node_id"], m["sweep_id"]].sigma_m)
        assert m["truth_walls_m"] == result["truth"]["walls_m"]
    last = [e for e in entries if e.room_map is not None][-1].room_map
    assert result["map"]["walls_m"] == list(last.walls_m)
    assert len(got[fm.TOPIC_ROOM]) == len(got[fm.TOPIC_MAP])
    assert got[fm.TOPIC_ECHOES] and got[fm.TOPIC_RAYS] and got[fm.TOPIC_CIR]
    assert got[fm.TOPIC_TF] and got[fm.TOPIC_POSES]
    assert all(st["source"] == "survey" for st in got[fm.TOPIC_STATUS])


def test_a_fusions_mcap_holds_the_messages_of_its_recorded_inputs(tmp_path):
    """``fusion --mcap`` (with ``--foxglove`` beside it) against the export of the same
    fusion's ``--record``: the same bytes at the same log times, but for the true room the
    agents send live, which an input recording does not keep."""
    rec, out = tmp_path / "inputs", tmp_path / "fusion.mcap"
    procs = []
    try:
        agents = []
        for node in (1, 2):
            proc, ready = start("agent", "--node", str(node), "--seed", str(node),
                                "--sweep-rate-hz", "40", "--pub", EPHEMERAL, "--snapshot",
                                EPHEMERAL, what=f"agent {node}")
            procs.append(proc)
            agents.append(ready)
        argv = ["fusion", "--pub", EPHEMERAL, "--snapshot", EPHEMERAL, "--record", str(rec),
                "--mcap", str(out), "--foxglove", "0"]
        for a in agents:
            argv += ["--agent", f"{a['pub']},{a['snapshot']}"]
        proc, fusion = start(*argv, what="fusion")
        procs.append(proc)
        assert fusion["mcap"] == str(out) and fusion["foxglove"].startswith("ws://127.0.0.1:")
        with StreamClient(fusion["pub"], None, topics=(s.TOPIC_MAP,)) as client:
            maps = 0
            while maps < 3:
                ev = client.recv(1.0)
                maps += ev is not None and ev.kind == "update"
    finally:
        codes = stop_all(procs)  # SIGTERM: the fusion closes its recording and MCAP file
    assert codes == [0, 0, 0]
    exported = tmp_path / "exported.mcap"
    assert main(["export", str(rec), "--mcap", str(exported)]) == 0
    _, metadata, live = _read(out)
    _, _, again = _read(exported)
    assert metadata["sectormap"]["source"] == "fusion"
    assert set(live) == set(again) == LIVE_TOPICS - {fm.TOPIC_CIR}  # echoes only, no CIRs
    n_inputs = len(read_inputs(rec).entries)
    assert len(live[fm.TOPIC_ECHOES]) == n_inputs >= 3
    assert metadata["sectormap"]["entries"] == str(n_inputs)
    for topic in (fm.TOPIC_ECHOES, fm.TOPIC_RAYS, fm.TOPIC_TF, fm.TOPIC_POSES):
        assert [(t, raw) for t, raw, _ in live[topic]] == \
            [(t, raw) for t, raw, _ in again[topic]], topic
    assert [t for t, _, _ in live[fm.TOPIC_MAP]] == [t for t, _, _ in again[fm.TOPIC_MAP]]
    for (_, _, m), (_, _, e) in zip(live[fm.TOPIC_MAP], again[fm.TOPIC_MAP], strict=True):
        assert m.pop("truth_walls_m") and m.pop("error_m")
        assert m == e
