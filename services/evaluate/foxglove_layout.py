"""The Foxglove layout for a rig's channels (:mod:`triax.derived`), built with the SDK's
``foxglove.layouts``: a 3-D panel with the reference and every variant side by side (each
``imu_<variant>`` frame shifted east of the reference's by the layout, not in the data), the RMS
table, roll/pitch/yaw of every variant over the reference, and their errors.
``docs/foxglove-layout.json`` is this for the default rig and variants — the compose file's
estimators and ``board`` (a source's own filter: a flight controller's, a VectorNav's; absent
from the simulated rig's runs) — a test keeps it so."""

from __future__ import annotations

import json

SPACING_M = 1.5  #: between the frames in the 3-D panel
#: the dashboard's colours (services/evaluate/dashboard/static/dashboard.js)
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#17becf", "#bcbd22", "#7f7f7f")
ANGLES = ("roll", "pitch", "yaw")


def layout_variants() -> list[str]:
    """The default layout's variants: the compose file's estimators, then ``board``."""
    from triax.services.ingest.records import BOARD_VARIANT

    from triax.compose import compose_variants

    return [*compose_variants(), BOARD_VARIANT]


def _plot(fl, title: str, topic: str, field: str, variants, reference: bool):
    series = [fl.PlotSeries(value=f"{topic.format(name=v)}.{field}", label=v,
                            color=PALETTE[i % len(PALETTE)]) for i, v in enumerate(variants)]
    if reference:
        series.append(fl.PlotSeries(value=f"{topic.format(name='reference')}.{field}",
                                    label="reference", color="#111111", line_style="dashed"))
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True,
                                                          legend_display="top"))


def _three_d(fl, variants):
    frames = {"frame:imu_reference": fl.BaseRendererLayerSettingsTransform(
        xyz_offset=(0.0, 0.0, 0.0))}
    for i, v in enumerate(variants, start=1):
        # ned is the parent frame: y is east
        frames[f"frame:imu_{v}"] = fl.BaseRendererLayerSettingsTransform(
            xyz_offset=(0.0, SPACING_M * i, 0.0))
    middle = SPACING_M * len(variants) / 2
    return fl.ThreeDeePanel(title="IMU attitude: reference, then each variant to its east",
                            config=fl.ThreeDeeConfig(
                                follow_tf="world", fixed_frame="world", transforms=frames,
                                scene=fl.BaseRendererSceneSettings(
                                    transforms=fl.BaseRendererTransforms(
                                        show_label=True, axis_size=0.6)),
                                camera_state=fl.ThreeDeeCameraState(
                                    distance=SPACING_M * len(variants) + 4.0, perspective=True,
                                    phi=60.0, theta_offset=-90.0,
                                    target_offset=(middle, 0.0, 0.0))))


def layout(rig: str, variants) -> str:
    """The layout (JSON text) for ``rig`` and ``variants``."""
    import foxglove.layouts as fl

    variants = list(variants)
    angles = [fl.SplitItem(content=_plot(fl, f"{a} [°]", f"/euler_deg/{rig}/{{name}}",
                                         f"{a}_deg", variants, True)) for a in ANGLES]
    errors = [fl.SplitItem(content=_plot(fl, f"{a} error [°]", f"/euler_err_deg/{rig}/{{name}}",
                                         f"{a}_deg", variants, False)) for a in ANGLES]
    table = fl.TablePanel(title="RMS error per variant [°], run and window",
                          config=fl.TableConfig(topic_path=f"/rms/{rig}.rows"))
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=_three_d(fl, variants)),
        fl.SplitItem(proportion=1, content=table)])
    content = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=left),
        fl.SplitItem(content=fl.SplitContainer(direction="column", items=angles)),
        fl.SplitItem(content=fl.SplitContainer(direction="column", items=errors))])
    return json.dumps(json.loads(fl.Layout(content=content).to_json()), indent=1) + "\n"
