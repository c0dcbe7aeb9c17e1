"""A Foxglove layout for sectormap's topics (``docs/foxglove-layout.json``), built with
foxglove-sdk's ``foxglove.layouts``: the 3D panel in the ``room`` frame with the room, the
echo rays and the poses; plots of the walls and their σ, of the strongest echo SNRs and of
node 1's CIR over range; the latest map and stream status as raw messages."""

from __future__ import annotations

import json

import foxglove.layouts as fl

from sectormap.estimator.types import WALL_NAMES
from sectormap.tools.foxglove.messages import (
    ROOM_FRAME,
    TOPIC_CIR,
    TOPIC_ECHOES,
    TOPIC_MAP,
    TOPIC_POSES,
    TOPIC_RAYS,
    TOPIC_ROOM,
    TOPIC_STATUS,
)


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(title="room (node 1's frame, m)", config=fl.ThreeDeeConfig(
        follow_tf=ROOM_FRAME, fixed_frame=ROOM_FRAME,
        topics={TOPIC_ROOM: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TOPIC_RAYS: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TOPIC_POSES: fl.BaseRendererPosesTopicSettings(visible=True, type="arrow")}))
    walls = fl.PlotPanel(title="walls (m)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{TOPIC_MAP}.walls_m[{i}]", label=name)
        for i, name in enumerate(WALL_NAMES)], show_legend=True))
    sigma = fl.PlotPanel(title="wall 1-sigma (m)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{TOPIC_MAP}.sigma_m[{i}]", label=name)
        for i, name in enumerate(WALL_NAMES)], show_legend=True))
    snr = fl.PlotPanel(title="node 1: strongest echo SNR per sector (dB)",
                       config=fl.PlotConfig(paths=[
                           fl.PlotSeries(value=f"{TOPIC_ECHOES}{{node_id==1}}"
                                               f".strongest_snr_db[{i}]", label=f"sector {i}")
                           for i in range(8)], show_legend=True))
    cir = fl.PlotPanel(title="node 1: CIR magnitude over range (dB, m)",
                       config=fl.PlotConfig(x_axis_val="index", paths=[
                           fl.PlotSeries(value=f"{TOPIC_CIR}{{node_id==1}}.sectors[{i}]"
                                               ".magnitude_db[:]", label=f"sector {i}")
                           for i in range(8)], show_legend=True))
    raw_map = fl.RawMessagesPanel(config=fl.RawMessagesConfig(topic_path=TOPIC_MAP))
    raw_status = fl.RawMessagesPanel(config=fl.RawMessagesConfig(topic_path=TOPIC_STATUS))

    def col(*panels: object) -> fl.SplitContainer:
        return fl.SplitContainer(direction="column",
                                 items=[fl.SplitItem(content=p) for p in panels])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=col(three_d, cir)),
        fl.SplitItem(proportion=1, content=col(walls, sigma, snr)),
        fl.SplitItem(proportion=1, content=col(raw_map, raw_status))]))


def layout_json() -> str:
    """The layout as the indented JSON of ``docs/foxglove-layout.json``."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"
