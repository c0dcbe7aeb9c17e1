"""Drawing the live map of a stream with matplotlib (``sectormap view``).

:func:`draw_state` renders a client's state (latest ``map`` and ``echoes`` messages) onto
an axes: the estimated room rectangle with a ±σ band on every wall, the true room dashed
when the source is simulated, node poses, and each sector's strongest echo as a ray from
its node, coloured by the echo's SNR. :func:`~sectormap.estimator.evaluate.map_errors` gives the
error against truth.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from sectormap.estimator.evaluate import map_errors
from sectormap.firmware_iface import base as k
from sectormap.firmware_iface.base import ConfigError
from sectormap.tools.stream import schema as s
from sectormap.tools.stream.errors import StreamError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from sectormap.tools.stream.net import StreamClient

log = logging.getLogger(__name__)

SNR_COLOUR_RANGE_DB = (0.0, 40.0)  # colour scale of the sector rays when none are shown
VIEW_MARGIN_M = 1.0


def _signed(value: float | None, scale: float, fmt: str) -> str:
    return "?" if value is None else f"{value * scale:+{fmt}}"


def draw_state(fig: Figure, state: dict) -> dict:
    """Draw a client's ``state`` (``{(topic, key): Message}``) on figure ``fig`` (cleared
    first); return what was drawn: ``{"map_seq", "errors", "rays"}``."""
    from matplotlib import cm, colors
    from matplotlib.patches import Rectangle

    fig.clf()
    ax = fig.add_subplot(1, 1, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x in node-1 frame (m)")
    ax.set_ylabel("y in node-1 frame (m)")
    ax.grid(True, alpha=0.3)
    out: dict = {"map_seq": None, "errors": None, "rays": 0}
    msg = state.get((s.TOPIC_MAP, ""))
    room = truth = None
    if msg is not None:
        try:
            room = s.room_map_from_message(msg)
            truth = s.truth_from_body(msg.body)
        except StreamError as exc:
            log.info("cannot draw map #%d: %s", msg.seq, exc)
    xs, ys = [0.0], [0.0]
    if truth is not None:
        tw = truth[0]
        ax.add_patch(Rectangle((tw[0], tw[2]), tw[1] - tw[0], tw[3] - tw[2], fill=False,
                               ls="--", lw=1.5, ec="0.4", label="true room"))
        xs += [tw[0], tw[1]]
        ys += [tw[2], tw[3]]
        for p in truth[1]:
            ax.plot(p.x_m, p.y_m, "o", mfc="none", mec="0.4", ms=11)
    if room is not None and all(math.isfinite(w) for w in room.walls_m):
        x0, x1, y0, y1 = room.walls_m
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2.0, ec="C3",
                               label=f"estimate ({room.method})"))
        for i, (w, sd) in enumerate(zip(room.walls_m, room.sigma_m, strict=True)):
            if not math.isfinite(sd):
                continue
            if i < 2:  # x walls: vertical band
                ax.add_patch(Rectangle((w - sd, y0), 2 * sd, y1 - y0, color="C3", alpha=0.18,
                                       lw=0))
            else:
                ax.add_patch(Rectangle((x0, w - sd), x1 - x0, 2 * sd, color="C3", alpha=0.18,
                                       lw=0))
        xs += [x0, x1]
        ys += [y0, y1]
        out["map_seq"] = msg.seq
    elif room is not None:
        ax.text(0.02, 0.02, "some walls unobserved", transform=ax.transAxes, color="C3")
    poses = {p.node_id: p for p in (room.poses if room is not None else ())}
    rays = []  # (pose, sector, strongest echo)
    for (topic, _key), m in sorted(state.items()):
        if topic != s.TOPIC_ECHOES:
            continue
        try:
            frame = s.echo_frame_from_message(m)
        except StreamError:
            continue
        pose = frame.pose or poses.get(frame.node_id)
        if pose is None:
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
        flags = [f.name for f in type(room.quality) if f and f in room.quality]
        if flags:
            title += " [" + ", ".join(flags) + "]"
    if room is not None and truth is not None:
        e = map_errors(room, truth[0])
        out["errors"] = e
        title += ("\nerror vs truth: " + ", ".join(
            f"{n} {_signed(v, 1.0, '.2f')}" for n, v in e["wall_error_m"].items()) +
            f" m; width {_signed(e['rel_width_error'], 100.0, '.1f')} %, length "
            f"{_signed(e['rel_length_error'], 100.0, '.1f')} %")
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
