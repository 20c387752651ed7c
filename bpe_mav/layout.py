"""The Foxglove layout shipped with bpe-mav: the scene (bpe_mav/scene.py) in the panels a
person watching a swarm wants, the same live (``run --live``) and on a recording
(``scene.mcap``).

    bpe-mav layout [--out bpe-mav-layout.json]

then in Foxglove: Layouts, Import from file. Panels: the 3-D view of ``/scene/swarm``
following ``world``; the map of every vehicle's ``/scene/.../fix``; plots of |delta|,
|p~|, the shape error and the closest approach (``/scene/metrics``); the per-vehicle table
(``/scene/vehicles``); the log of events (``/scene/log``).
"""

from __future__ import annotations

import json
from typing import Any

LAYOUT_FILE = "bpe-mav-layout.json"


def layout() -> dict[str, Any]:
    """The layout as Foxglove's JSON (foxglove-sdk's layout types), for a swarm of any size."""
    import foxglove.layouts as fl

    from bpe_mav.scene import PER_VEHICLE_TOPICS

    fixes = [f"/scene/vehicle_{i + 1}/fix" for i in range(PER_VEHICLE_TOPICS)] + ["/scene/fixes"]
    three_d = fl.ThreeDeePanel(title="swarm", config=fl.ThreeDeeConfig(
        follow_tf="world", follow_mode="follow-position",
        topics={"/scene/swarm": fl.BaseRendererSceneUpdateTopicSettings(visible=True), "/scene/tf": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    map_panel = fl.MapPanel(title="map", config=fl.MapConfig(
        layer="map", topic_config={t: fl.MapTopicSettings(history_mode="last-n-seconds", time_window_seconds=30.0) for t in fixes}))
    errors = fl.PlotPanel(title="formation errors (m)", config=fl.PlotConfig(show_legend=True, paths=[
        fl.PlotSeries(value="/scene/metrics.delta_norm", label="|delta|"),
        fl.PlotSeries(value="/scene/metrics.p_tilde_norm", label="|p~|"),
        fl.PlotSeries(value="/scene/metrics.shape_error_m", label="shape error"),
        fl.PlotSeries(value="/scene/metrics.min_distance_m", label="closest approach", use_right_y_axis=True)]))
    ages = fl.PlotPanel(title="command age (s)", config=fl.PlotConfig(show_legend=False, paths=[
        fl.PlotSeries(value="/scene/vehicles.vehicles[:].command_age_s", label="command age")]))
    table = fl.TablePanel(title="vehicles", config=fl.TableConfig(topic_path="/scene/vehicles.vehicles"))
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/scene/log"))
    root = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(proportion=1, content=errors)])),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=1, content=map_panel), fl.SplitItem(proportion=1, content=table),
            fl.SplitItem(proportion=1, content=ages), fl.SplitItem(proportion=1, content=log)]))])
    return json.loads(fl.Layout(content=root).to_json())
