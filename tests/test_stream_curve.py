"""CURVE security of the map stream: keys from ``sectormap keys``, a CURVE publisher in its
own process, and clients with and without an authorised key."""

from __future__ import annotations

import multiprocessing as mp
import queue
import time

import pytest

from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.stream.errors import StreamError

pytestmark = pytest.mark.usefixtures("time_bound")
TIME_BOUND_S = 120  # a hang guard: a spawned interpreter imports numpy and zmq on a busy host
EPHEMERAL = "tcp://127.0.0.1:*"
START_TIMEOUT_S = 100.0  # a hang guard too
CTX = mp.get_context("spawn")


def curve_publisher_main(secret_file: str, authorized_dir: str, out: mp.Queue, stop) -> None:
    """Publish a map every 10 ms over CURVE until ``stop`` is set."""
    from pathlib import Path

    from sectormap.estimator.types import NodePose, RoomMap
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import CurveServerKeys, StreamServer

    keys = CurveServerKeys(Path(secret_file), Path(authorized_dir))
    with StreamServer(EPHEMERAL, EPHEMERAL, heartbeat_interval_s=0.1, curve=keys) as srv:
        out.put({"pub": srv.pub_endpoint, "snapshot": srv.snapshot_endpoint})
        room = RoomMap(walls_m=(-1.0, 4.0, -2.0, 3.0), sigma_m=(0.1,) * 4,
                       poses=(NodePose(1, 0.0, 0.0),), wall_distances_m={}, method="test")
        t_end = time.monotonic() + 60.0
        while not stop.is_set() and time.monotonic() < t_end:
            srv.publish(s.TOPIC_MAP, s.room_map_body(room))
            srv.poll(0.01)
        out.put(dict(srv.counters))



@pytest.fixture
def curve_server(keys):
    key_dir, authorized = keys
    out, stop = CTX.Queue(), CTX.Event()
    proc = CTX.Process(target=curve_publisher_main, daemon=True,
                       args=(str(key_dir / "server.key_secret"), str(authorized), out, stop))
    proc.start()
    try:
        info = out.get(timeout=START_TIMEOUT_S)
    except queue.Empty:
        proc.kill()
        raise AssertionError("CURVE publisher did not start") from None
    yield info, key_dir
    stop.set()
    proc.join(5.0)
    if proc.is_alive():
        proc.kill()
        proc.join(5.0)


def test_keys_command_writes_a_pair_and_refuses_to_overwrite(keys):
    key_dir, _ = keys
    public = (key_dir / "viewer.key").read_text()
    secret = (key_dir / "viewer.key_secret").read_text()
    assert "public-key" in public and "secret-key" not in public
    assert "secret-key" in secret
    assert (key_dir / "viewer.key_secret").stat().st_mode & 0o077 == 0
    from sectormap.tools.stream.net import create_key_pair
    with pytest.raises(ConfigError, match="already exists"):
        create_key_pair(key_dir, "viewer")


def test_authorised_client_receives_and_unauthorised_clients_receive_nothing(curve_server):
    from sectormap.tools.stream import schema as s
    from sectormap.tools.stream.net import CurveClientKeys, StreamClient

    info, key_dir = curve_server
    server_key = key_dir / "server.key"
    ok = CurveClientKeys(key_dir / "viewer.key_secret", server_key)
    intruder = CurveClientKeys(key_dir / "intruder.key_secret", server_key)

    with StreamClient(info["pub"], info["snapshot"], curve=intruder) as bad, \
            StreamClient(info["pub"], info["snapshot"]) as plain:
        for c in (bad, plain):
            with pytest.raises(StreamError, match="not authorised"):
                c.sync(1.5)
        with StreamClient(info["pub"], info["snapshot"], curve=ok) as good:
            snap = good.sync(60.0)  # a hang guard: the authorised client is answered
            assert [m.topic for m in snap] == [s.TOPIC_MAP]
            updates = 0
            while updates < 20:  # however long twenty maps take to come
                ev = good.recv(0.5)
                updates += ev is not None and ev.kind == "update"
            assert good.counters["malformed"] == 0
        # the intruders kept listening all along
        for c in (bad, plain):
            while (ev := c.recv(0.3)) is not None:
                assert ev.kind == "heartbeat_missing", ev
            assert c.counters["received"] == 0
            assert c.state == {}
            with pytest.raises(StreamError, match="no reply"):
                c.request("CIRS?", {"sweeps": 1}, timeout_s=0.5)
