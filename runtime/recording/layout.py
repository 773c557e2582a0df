"""The Foxglove layout gazeloop ships for its live view and recordings (``docs/foxglove-layout.json``).

Built with ``foxglove-sdk``'s own layout types, so the file is in the form the Foxglove app
imports: a 3D panel on the scene, an image panel per view with its annotations, plots of the
position error, the estimate and the cycle's timing, the events and the diagnostics.

    python -m runtime.recording.layout [VIEW ...] > docs/foxglove-layout.json
"""

from __future__ import annotations

import sys

from foxglove import layouts as fl


def _image(view: str) -> fl.ImagePanel:
    return fl.ImagePanel(
        title=f"{view} board",
        config=fl.ImageConfig(
            image_mode=fl.ImageModeConfig(
                image_topic=f"/gazeloop/{view}/image",
                annotations={f"/gazeloop/{view}/annotations": fl.ImageAnnotationSettings(visible=True)},
            )
        ),
    )


def _plot(title: str, *values: str) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title, config=fl.PlotConfig(paths=[fl.PlotSeries(value=v, enabled=True) for v in values])
    )


def layout(views: tuple[str, ...] = ("left", "right")) -> fl.Layout:
    """The layout for a rig with ``views``."""
    scene = fl.ThreeDeePanel(
        title="rig",
        config=fl.ThreeDeeConfig(
            follow_tf="rig",
            topics={"/gazeloop/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        ),
    )
    images = fl.SplitContainer(
        direction="column", items=[fl.SplitItem(content=_image(view)) for view in views]
    )
    plots = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=_plot("position error (m)", "/gazeloop/live/errors.position_error_m")),
            fl.SplitItem(
                content=_plot(
                    "gaze error (px)", *(f"/gazeloop/live/errors.gaze_error_{view}_px" for view in views)
                )
            ),
            fl.SplitItem(
                content=_plot(
                    "estimate (m, rig frame)",
                    *(f"/gazeloop/estimate.position[{i}]" for i in range(3)),
                )
            ),
            fl.SplitItem(
                content=_plot("cycle (ns)", "/gazeloop/timing.lateness_ns", "/gazeloop/timing.compute_ns")
            ),
        ],
    )
    side = fl.TabContainer(
        tabs=[
            fl.TabItem(title="plots", content=plots),
            fl.TabItem(
                title="events", content=fl.LogPanel(config=fl.LogConfig(topic_to_render="/gazeloop/events"))
            ),
            fl.TabItem(
                title="counters",
                content=fl.DiagnosticsSummaryPanel(
                    config=fl.DiagnosticsSummaryConfig(topic_to_render="/diagnostics")
                ),
            ),
        ]
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=2, content=scene),
                fl.SplitItem(proportion=1, content=images),
                fl.SplitItem(proportion=1.5, content=side),
            ],
        )
    )


if __name__ == "__main__":
    print(layout(tuple(sys.argv[1:]) or ("left", "right")).to_json())
