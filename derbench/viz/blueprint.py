"""The viewer layouts: episodes (paper-style stacked time series beside the feeder map) and training.

:func:`episode_blueprint` lays out the roots written by :mod:`derbench.viz.episode`:

* left, stacked as the paper's Figs. 6-9 (every episode overlaid in each panel): phase
  voltages at the worst bus, the largest VI (imbalance task) or VO (oscillation task), the
  agent's offsets per phase, the reactive power per phase (defending and attacking parts),
  and a thin state timeline with the attack window and the worst bus;
* right: the feeder map of each episode (tabs: voltage layer, VO/VI layer) above tabs with
  the voltage range, VO and VI, active power, and the scenario text;
* the time panel on ``sim_time`` with the attack window selected.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb
from rerun.blueprint.components import AbsoluteTimeRange
from rerun.encodings import TimeInt

from derbench.viz.episode import TIMELINE


def _ts(name: str, roots: Sequence[str], rels: Sequence[str], *, y_range=None) -> rrb.TimeSeriesView:
    contents = [f"/{r}/{rel}" for r in roots for rel in rels]
    axis = rrb.ScalarAxis(range=y_range) if y_range is not None else None
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_y=axis,
                              plot_legend=rrb.PlotLegend(visible=True))


def _map(name: str, root: str, layer: str, bounds) -> rrb.Spatial2DView:
    contents = [f"/{root}/map/lines", f"/{root}/map/{layer}"]
    if layer == "buses":
        contents.append(f"/{root}/map/attackers")
    (x0, x1), (y0, y1) = bounds
    return rrb.Spatial2DView(name=name, origin=f"/{root}/map", contents=contents,
                             visual_bounds=rrb.VisualBounds2D(x_range=(x0, x1), y_range=(y0, y1)))


def episode_blueprint(
    roots: Sequence[str],
    *,
    task: str = "imbalance",
    labels: Sequence[str] | None = None,
    attack_window: tuple[float, float] | None = None,
    map_bounds=None,
    with_map: bool = True,
) -> rrb.Blueprint:
    """The layout for the episode roots ``roots`` (see the module docstring)."""
    labels = list(labels or roots)
    stress = ("vo_worst", "Largest voltage oscillation VO") if task == "oscillation" else (
        "vi_worst", "Largest voltage imbalance VI")
    left = rrb.Vertical(
        _ts("Phase voltages at the worst bus (pu)", roots, ["voltage/worst_bus"]),
        _ts(stress[1], roots, [stress[0]]),
        _ts("Agent offsets per phase (pu)", roots, ["offsets"], y_range=(-0.11, 0.11)),
        _ts("Reactive power per phase (kvar): defending / attacking", roots, ["power/q_def", "power/q_att"]),
        rrb.StateTimelineView(name="Attack window / worst bus", origin="/",
                              contents=[f"/{r}/{rel}" for r in roots for rel in ("attack/window", "worst_bus")]),
        row_shares=[3, 2, 2, 3, 1.5],
    )
    extras = rrb.Tabs(
        _ts("Voltage min / max over all nodes (pu)", roots, ["voltage/range"]),
        _ts("VO and VI", roots, ["vo_worst", "vi_worst"]),
        _ts("Active power per phase (kW)", roots, ["power/p_def", "power/p_att"]),
        rrb.TextDocumentView(name="Scenario", origin="/", contents=[f"/{r}/scenario" for r in roots]),
        rrb.TextDocumentView(name="Metrics", origin="/", contents=[f"/{r}/summary" for r in roots]),
    )
    if with_map:
        bounds = map_bounds or ((-1.0, 1.0), (-1.0, 1.0))
        layer2 = "vo" if task == "oscillation" else "vi"
        maps = rrb.Tabs(*[
            view for r, lab in zip(roots, labels, strict=True)
            for view in (_map(f"Map: voltage ({lab})", r, "buses", bounds),
                         _map(f"Map: {layer2.upper()} ({lab})", r, layer2, bounds))
        ])
        right = rrb.Vertical(maps, extras, row_shares=[3, 2])
    else:
        right = extras
    selection = None
    if attack_window is not None:
        selection = AbsoluteTimeRange(min=TimeInt(seconds=attack_window[0]), max=TimeInt(seconds=attack_window[1]))
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline=TIMELINE, time_selection=selection),
        collapse_panels=False,
    )


def training_blueprint(prefix: str = "train_run") -> rrb.Blueprint:
    """Training scalars of :class:`derbench.viz.logger.RerunLogger` under ``/<prefix>``."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(name="Reward", origin=f"/{prefix}", contents=[
                f"/{prefix}/train/reward", f"/{prefix}/eval/reward"]),
            rrb.TimeSeriesView(name="Evaluation VO / VI", origin=f"/{prefix}", contents=[
                f"/{prefix}/eval/vo_max", f"/{prefix}/eval/vi_max"]),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="Timings", origin=f"/{prefix}/time"),
                rrb.TimeSeriesView(name="Other metrics", origin=f"/{prefix}", contents=[
                    f"/{prefix}/**", f"- /{prefix}/train/reward", f"- /{prefix}/eval/**", f"- /{prefix}/time/**"]),
                rrb.TextDocumentView(name="Config", origin=f"/{prefix}/hparams"),
            ),
        ),
        rrb.TimePanel(timeline="epoch"),
    )
