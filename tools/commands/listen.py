"""``sectormap listen``: print what a map stream carries."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable

from sectormap.tools.commands.common import add_client_arguments, open_client, stop_on_signals
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.net import StreamEvent


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("listen", help="print the updates of a map stream",
                       description="Subscribe to a stream (snapshot first, then sequenced "
                                   "updates) and print every update, gap, restart and "
                                   "missing heartbeat.")
    add_client_arguments(p)
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--count", type=int, default=None, help="stop after N updates")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds")
    p.set_defaults(func=cmd_listen)


def event_record(ev: StreamEvent, now_wall_s: float | None = None) -> dict:
    """The JSON-lines record ``sectormap listen --json`` prints for one event."""
    if ev.message is None:
        return {"event": ev.kind, **ev.detail}
    m = ev.message
    rec = {"event": ev.kind, "topic": m.topic, "key": m.key, "seq": m.seq,
           "publisher": m.publisher, "t_wall_s": m.t_wall_s,
           "frames": {n: {"dtype": a.dtype.str, "shape": list(a.shape)}
                      for n, a in m.arrays.items()}}
    if m.topic in (s.TOPIC_MAP, s.TOPIC_POSES, s.TOPIC_HEARTBEAT):
        rec["body"] = m.body
    else:
        rec["body"] = {k: v for k, v in m.body.items() if k in ("node_id", "sweep_id",
                                                                "sweep_end_wall_s", "pose")}
    src = m.body.get("source_wall_s")
    if m.topic == s.TOPIC_MAP and isinstance(src, float) and now_wall_s is not None:
        rec["latency_ms"] = round((now_wall_s - src) * 1e3, 3)
    return rec


def _event_line(ev: StreamEvent) -> str:
    if ev.message is None:
        return f"{ev.kind}: " + ", ".join(f"{k}={v}" for k, v in ev.detail.items())
    m = ev.message
    head = f"{ev.kind} {m.topic}{'/' + m.key if m.key else ''} #{m.seq}"
    try:
        if m.topic == s.TOPIC_MAP:
            r = s.room_map_from_message(m)
            walls = " ".join(f"{n}={w:.2f}±{sd:.2f}" for n, w, sd in
                             zip(s.WALLS, r.walls_m, r.sigma_m, strict=True))
            return f"{head} {walls} m  {r.width_m:.2f} x {r.length_m:.2f} m ({r.method})"
        if m.topic == s.TOPIC_ECHOES:
            f = s.echo_frame_from_message(m)
            return f"{head} node {f.node_id} sweep {f.sweep_id}: " + " ".join(
                f"s{se.sector}:{len(se.echoes)}" for se in f.sectors)
        if m.topic == s.TOPIC_POSES:
            return head + " " + " ".join(f"node{p.node_id}=({p.x_m:.2f},{p.y_m:.2f})"
                                         for p in s.poses_from_message(m))
        if m.topic == s.TOPIC_HEARTBEAT:
            last, _ = s.heartbeat_fields(m)
            groups = m.body.get("counters", {})
            extra = "; ".join(f"{g}: " + " ".join(f"{k}={v}" for k, v in sorted(c.items()))
                              for g, c in groups.items() if g != "stream" and isinstance(c, dict))
            return (f"{head} last " + " ".join(f"{t}={n}" for t, n in last.items())
                    + (f"; {extra}" if extra else ""))
        if m.topic == s.TOPIC_CIRS:
            c = s.cir_from_message(m)
            return f"{head} node {c.node_id} sweep {c.sweep_id} taps {list(c.taps.shape)}"
    except StreamError as exc:
        return f"{head} (malformed body: {exc})"
    return head


def cmd_listen(args: argparse.Namespace) -> int:
    with stop_on_signals() as stop:
        return _listen(args, stop)


def _listen(args: argparse.Namespace, stop: Callable[[], bool]) -> int:
    client = open_client(args, heartbeat_events=True)
    t_end = time.monotonic() + args.duration if args.duration is not None else None
    n = 0
    try:
        while not stop():
            left = 0.5 if t_end is None else min(0.5, t_end - time.monotonic())
            if left <= 0:
                break
            ev = client.recv(left)
            if ev is None:
                continue
            if args.json:
                print(json.dumps(event_record(ev, time.time()), default=str))  # noqa: T201
            else:
                print(_event_line(ev))  # noqa: T201
            sys.stdout.flush()
            if ev.kind in ("update", "snapshot"):
                n += 1
                if args.count is not None and n >= args.count:
                    break
    finally:
        client.close()
    return 0
