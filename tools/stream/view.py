"""Drawing the live map of a stream with matplotlib (``sectormap view``).

:func:`draw_state` renders a client's state (latest ``map`` and ``echoes`` messages) onto
an axes: the estimated room rectangle with a ±σ band on every wall, the true room dashed
when the source is simulated, node poses, and each sector's strongest echo as a ray from
its node, coloured by the echo's SNR. A map that found node 1's heading (``room_axis_deg``)
is drawn in node 1's own frame: node 1 at the origin facing +x, the room turned by
``room_axis_deg`` (:func:`map_geometry` computes what is drawn). :func:`~sectormap.estimator.evaluate.map_errors` gives the
error against truth.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sectormap.estimator.evaluate import map_errors
from sectormap.estimator.types import NodePose, RoomMap
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError
from sectormap.tools.stream.frames import (
    heading_error_deg,
    node1_heading_deg,
    pose_in_node1_frame,
    room_corners,
    truth_as_named_by,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from sectormap.tools.stream.net import StreamClient

log = logging.getLogger(__name__)

SNR_COLOUR_RANGE_DB = (0.0, 40.0)  # colour scale of the sector rays when none are shown
VIEW_MARGIN_M = 1.0


def _signed(value: float | None, scale: float, fmt: str) -> str:
    return "?" if value is None else f"{value * scale:+{fmt}}"


@dataclass(frozen=True)
class MapGeometry:
    """What :func:`draw_state` draws of a map, in the frame it draws in.

    ``frame``: ``"walls"`` (node 1's frame with the walls along the axes: the headings were
    given) or ``"node1"`` (the map found node 1's heading: node 1's own frame, node 1 at
    the origin facing +x, the room turned by ``room_axis_deg``). ``room``: the estimated
    room's corners (x_left/y_bottom, x_right/y_bottom, x_right/y_top, x_left/y_top; ``None``
    while a wall is unobserved); ``bands``: each wall's ±σ band as four corners;
    ``truth``: the true room's corners when simulated; ``poses``: the nodes' poses there;
    ``truth_poses``: the true ones.
    """

    frame: str
    room_axis_deg: float | None
    room: list[tuple[float, float]] | None
    bands: list[list[tuple[float, float]]]
    truth: list[tuple[float, float]] | None
    poses: dict[int, NodePose]
    truth_poses: list[NodePose]


def map_geometry(room: RoomMap | None, truth: tuple | None) -> MapGeometry:
    """The corners and poses :func:`draw_state` draws for ``room`` and a stream's ``truth``
    (``(walls_m, poses)`` of :func:`~sectormap.tools.stream.schema.truth_from_body`)."""
    axis = room.room_axis_deg if room is not None else None
    turn = None  # the walls' frame → node 1's own frame: −(node 1's found heading), which
    # is room_axis_deg when that heading is in (−90°, 0] (as the estimator reports it)
    if axis is not None:
        h1 = node1_heading_deg(room.poses)
        turn = -h1 if h1 is not None else axis
    corners = None
    bands: list[list[tuple[float, float]]] = []
    poses: dict[int, NodePose] = {}
    if room is not None:
        poses = {p.node_id: p if turn is None else pose_in_node1_frame(p, turn)
                 for p in room.poses}
        if all(math.isfinite(w) for w in room.walls_m):
            corners = room_corners(room.walls_m, turn)
            x0, x1, y0, y1 = room.walls_m
            for i, (w, sd) in enumerate(zip(room.walls_m, room.sigma_m, strict=True)):
                if not math.isfinite(sd):
                    continue
                band = (w - sd, w + sd, y0, y1) if i < 2 else (x0, x1, w - sd, w + sd)
                bands.append(room_corners(band, turn))
    truth_corners, truth_poses = None, []
    if truth is not None:
        tw, tposes = truth
        t_turn = None  # the truth is in the room's axes: to node 1's own frame, -its heading
        if axis is not None:
            h1_true = node1_heading_deg(tposes)
            t_turn = -h1_true if h1_true is not None else None
        truth_corners = room_corners(tw, t_turn)
        truth_poses = [p if t_turn is None else pose_in_node1_frame(p, t_turn)
                       for p in tposes]
    return MapGeometry(frame="walls" if axis is None else "node1", room_axis_deg=axis,
                       room=corners, bands=bands, truth=truth_corners, poses=poses,
                       truth_poses=truth_poses)


def draw_state(fig: Figure, state: dict) -> dict:
    """Draw a client's ``state`` (``{(topic, key): Message}``) on figure ``fig`` (cleared
    first); return what was drawn: ``{"map_seq", "errors", "rays", "geometry"}`` (the
    :class:`MapGeometry`). A map that found node 1's heading is drawn in node 1's own
    frame (the room turned by its ``room_axis_deg``)."""
    from matplotlib import cm, colors
    from matplotlib.patches import Polygon

    fig.clf()
    ax = fig.add_subplot(1, 1, 1)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    out: dict = {"map_seq": None, "errors": None, "rays": 0, "geometry": None}
    msg = state.get((s.TOPIC_MAP, ""))
    room = truth = None
    if msg is not None:
        try:
            room = s.room_map_from_message(msg)
            truth = s.truth_from_body(msg.body)
        except StreamError as exc:
            log.info("cannot draw map #%d: %s", msg.seq, exc)
    geo = map_geometry(room, truth)
    out["geometry"] = geo
    frame_name = "node 1's own frame" if geo.frame == "node1" else "node-1 frame"
    ax.set_xlabel(f"x in {frame_name} (m)")
    ax.set_ylabel(f"y in {frame_name} (m)")
    xs, ys = [0.0], [0.0]
    if geo.truth is not None:
        ax.add_patch(Polygon(geo.truth, closed=True, fill=False, ls="--", lw=1.5, ec="0.4",
                             label="true room"))
        xs += [x for x, _ in geo.truth]
        ys += [y for _, y in geo.truth]
        for p in geo.truth_poses:
            ax.plot(p.x_m, p.y_m, "o", mfc="none", mec="0.4", ms=11)
    if room is not None and geo.room is not None:
        ax.add_patch(Polygon(geo.room, closed=True, fill=False, lw=2.0, ec="C3",
                             label=f"estimate ({room.method})"))
        for band in geo.bands:
            ax.add_patch(Polygon(band, closed=True, color="C3", alpha=0.18, lw=0))
        xs += [x for x, _ in geo.room]
        ys += [y for _, y in geo.room]
        out["map_seq"] = msg.seq
    elif room is not None:
        ax.text(0.02, 0.02, "some walls unobserved", transform=ax.transAxes, color="C3")
    poses = dict(geo.poses)
    rays = []  # (pose, sector, strongest echo)
    for (topic, _key), m in sorted(state.items()):
        if topic != s.TOPIC_ECHOES:
            continue
        try:
            frame = s.echo_frame_from_message(m)
        except StreamError:
            continue
        # a map that found the headings places the node (the frame's pose is then in node
        # 1's own frame too, but may lack the heading)
        pose = poses.get(frame.node_id) if geo.frame == "node1" else None
        pose = pose or frame.pose or poses.get(frame.node_id)
        if pose is None or pose.heading_deg is None:
            continue
        poses.setdefault(frame.node_id, pose)
        for se in frame.sectors:
            if se.echoes:
                rays.append((pose, se.sector, max(se.echoes, key=lambda e: abs(e.amplitude))))
    snrs = [e.snr_db for _, _, e in rays]
    lo, hi = SNR_COLOUR_RANGE_DB
    if snrs:  # colour scale on 10 dB steps around what is shown
        lo = 10.0 * math.floor(min(snrs) / 10.0)
        hi = max(lo + 10.0, 10.0 * math.ceil(max(snrs) / 10.0))
    norm = colors.Normalize(lo, hi)
    cmap = cm.viridis
    for pose, sector, best in rays:
        az = math.radians(pose.heading_deg + sector * k.SECTOR_SPACING_DEG)
        r = best.range_m
        x1r, y1r = pose.x_m + r * math.cos(az), pose.y_m + r * math.sin(az)
        ax.plot([pose.x_m, x1r], [pose.y_m, y1r], "-", lw=2.0, color=cmap(norm(best.snr_db)),
                alpha=0.85)
        out["rays"] += 1
    for p in poses.values():
        ax.plot(p.x_m, p.y_m, "k^", ms=9)
        ax.annotate(f"node {p.node_id}", (p.x_m, p.y_m), textcoords="offset points",
                    xytext=(6, 6), fontsize=9)
        xs.append(p.x_m)
        ys.append(p.y_m)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax,
                 label="strongest echo of each sector, SNR (dB)")
    ax.set_xlim(min(xs) - VIEW_MARGIN_M, max(xs) + VIEW_MARGIN_M)
    ax.set_ylim(min(ys) - VIEW_MARGIN_M, max(ys) + VIEW_MARGIN_M)
    title = "sectormap live map"
    if room is not None:
        title += (f" — #{msg.seq}, {room.width_m:.2f} m × {room.length_m:.2f} m"
                  if math.isfinite(room.width_m) and math.isfinite(room.length_m) else "")
        if geo.room_axis_deg is not None:
            sigma = room.heading_sigma_deg.get(1, math.inf)
            title += f", room axis {geo.room_axis_deg:.1f}°" + \
                (f" ± {sigma:.1f}°" if math.isfinite(sigma) else "")
        flags = [f.name for f in type(room.quality) if f and f in room.quality]
        if flags:
            title += " [" + ", ".join(flags) + "]"
    if room is not None and truth is not None:
        h1 = node1_heading_deg(truth[1])
        walls, _ = truth_as_named_by(room, truth[0], h1 if h1 is not None else 0.0)
        e = map_errors(room, walls)
        out["errors"] = e
        title += ("\nerror vs truth: " + ", ".join(
            f"{n} {_signed(v, 1.0, '.2f')}" for n, v in e["wall_error_m"].items()) +
            f" m; width {_signed(e['rel_width_error'], 100.0, '.1f')} %, length "
            f"{_signed(e['rel_length_error'], 100.0, '.1f')} %")
        if geo.room_axis_deg is not None and h1 is not None:
            he = heading_error_deg(room, h1)
            e["heading_error_deg"] = he
            title += f"; heading {_signed(he, 1.0, '.1f')}°"
    ax.set_title(title, fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left", fontsize=8)
    return out


def gif_frame_count(duration_s: float, frame_interval_s: float) -> int:
    """Frames of a ``--save FILE.gif`` run: one at the start and one at the end of every
    full interval, ``floor(duration / interval) + 1`` (frame ``k`` shows the stream at
    ``k × interval``)."""
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise ConfigError(f"--duration must be >= 0 s, got {duration_s!r}", key="duration",
                          value=duration_s)
    if not (math.isfinite(frame_interval_s) and frame_interval_s > 0):
        raise ConfigError(f"--frame-interval must be > 0 s, got {frame_interval_s!r}",
                          key="frame_interval", value=frame_interval_s)
    # a duration that is a whole number of intervals ends on a frame despite float rounding
    return math.floor(duration_s / frame_interval_s + 1e-9) + 1


def _catch_up(client: StreamClient) -> None:
    """Apply everything already queued to ``client.state`` (the events are not needed)."""
    client.drain()
    client.events()


def _label(fig: Figure, t_s: float) -> None:
    fig.text(0.99, 0.01, f"t = {t_s:.2f} s", ha="right", va="bottom", fontsize=8,
             color="0.3")


def run_view(client: StreamClient, *, save: Path | None, duration_s: float, frame_interval_s: float,
             stop: Callable[[], bool]) -> int:
    """Draw ``client``'s stream: live in a window (a frame every ``frame_interval_s``), or
    into ``save``: a .png of the state after ``duration_s``; a .gif of exactly
    :func:`gif_frame_count` frames, frame ``k`` due ``k × frame_interval_s`` after the
    start, labelled with that time and showing the state when it is drawn. A host that
    draws slower than the interval draws the frames it owes as soon as it can (each from
    the state it has then), so the count does not depend on how fast the host is; the run
    ends with the last frame (or at ``stop()``)."""
    import matplotlib.pyplot as plt
    is_gif = save is not None and save.suffix.lower() == ".gif"
    n_frames = gif_frame_count(duration_s, frame_interval_s) if is_gif else 0
    fig = plt.figure(figsize=(8, 6.5))
    gif = None
    if is_gif:
        from matplotlib.animation import PillowWriter
        gif = PillowWriter(fps=1.0 / frame_interval_s)  # plays at the stream's pace
        gif.setup(fig, str(save), dpi=90)
    interactive = save is None
    if interactive:
        plt.ion()
        fig.show()
    t0 = time.monotonic()
    drawn: dict = {}
    frames = late = 0
    try:
        while not stop():
            if is_gif:
                if frames >= n_frames:
                    break
                due = t0 + frames * frame_interval_s
            elif interactive:
                due = t0 + frames * frame_interval_s
            else:
                due = t0 + duration_s
            left = due - time.monotonic()
            if left > 0:
                client.recv(min(0.05, left))
                client.events()
                continue
            _catch_up(client)
            if interactive and left < -frame_interval_s:  # a window shows now, not the past
                frames = math.floor((time.monotonic() - t0) / frame_interval_s)
            if is_gif and left < -frame_interval_s:
                late += 1
            drawn = draw_state(fig, client.state)
            if gif is not None:
                _label(fig, frames * frame_interval_s)
                gif.grab_frame()
            elif interactive:
                plt.pause(0.001)
                if not plt.fignum_exists(fig.number):
                    break
            else:  # .png: the state after the duration
                break
            frames += 1
        if gif is not None:
            if frames == 0:  # stopped before the first frame: a GIF needs one
                drawn = draw_state(fig, client.state)
                _label(fig, 0.0)
                gif.grab_frame()
            gif.finish()
        elif save is not None:
            if not drawn:  # stopped early
                drawn = draw_state(fig, client.state)
            fig.savefig(save, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    if late:
        log.info("%d of %d frames drawn more than an interval late (host busy)", late, frames)
    if save is not None and drawn.get("map_seq") is None:
        log.warning("no map arrived within %.1f s; %s shows what did", duration_s, save)
    return 0
