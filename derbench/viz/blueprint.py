"""The viewer layouts: episodes (paper-style stacked time series beside the feeder map) and training.

:func:`episode_blueprint` lays out the roots written by :mod:`derbench.viz.episode` in three
columns, every view visible at once (no tabs: a tab bar hides views behind an overflow):

* left, stacked as the paper's Figs. 6-9 (every episode overlaid in each panel): phase
  voltages at the worst bus, the largest VI (imbalance task) or VO (oscillation task), the
  agent's offsets per phase, the reactive power per phase (defending and attacking parts),
  and a thin state timeline with the attack window and the worst bus;
* middle: the feeder map of each episode, voltage layer above the VO/VI layer (one column
  per episode), each with its colour legend;
* right: the scenario and the metrics (one view per episode), then the voltage range, VO
  and VI, and active power.

Every time-series view shows the whole episode (visible time range: the whole timeline;
x axis: 0 to the episode's length), not a window around the time cursor. Legends are off
(they cover the curves); the series' colours are in the view names, and the attack window
is a magenta step series in every plot (:func:`derbench.viz.trace.attack_marks`), which
is data, so it does not depend on the viewer's cursor or on the order things load in.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb
from rerun.blueprint.components import LinkAxis

from derbench.viz.entities import MAP_BACKGROUND, MARKS_ROOT, TIMELINE

PHASES = "a blue, b orange, c green"


def _whole_episode(episode_s: float | None) -> dict:
    """Time-axis settings of a view that shows the whole episode."""
    everything = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.infinite())
    out: dict = {"time_ranges": [everything]}
    if episode_s is not None:
        out["axis"] = rrb.TimeAxis(link=LinkAxis.Independent, view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=float(episode_s))))
    return out


def _ts(name: str, roots: Sequence[str], rels: Sequence[str], mark: str | None, *, episode_s=None,
        y_range=None) -> rrb.TimeSeriesView:
    contents = [f"/{r}/{rel}" for r in roots for rel in rels]
    if mark is not None:
        contents.append(f"/{MARKS_ROOT}/{mark}")
    axis = rrb.ScalarAxis(range=y_range) if y_range is not None else None
    whole = _whole_episode(episode_s)
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents, axis_y=axis, axis_x=whole.get("axis"),
                              time_ranges=whole["time_ranges"], plot_legend=rrb.PlotLegend(visible=False))


def _map(name: str, root: str, layer: str, bounds) -> rrb.Spatial2DView:
    if layer == "buses":
        contents = [f"/{root}/map/lines", f"/{root}/map/attackers", f"/{root}/map/buses"]
        legend = "voltage"
    else:
        contents, legend = [f"/{root}/map/wires", f"/{root}/map/{layer}"], layer
    contents += [f"/{root}/map/legend/{legend}", f"/{root}/map/legend/{legend}_labels"]
    (x0, x1), (y0, y1) = bounds
    return rrb.Spatial2DView(name=name, origin=f"/{root}/map", contents=contents,
                             # dark: the white of 1 pu and the pale end of VO / VI stay visible
                             background=rrb.Background(kind="SolidColor", color=[int(c) for c in MAP_BACKGROUND]),
                             visual_bounds=rrb.VisualBounds2D(x_range=(x0, x1), y_range=(y0, y1)))


def episode_names(labels: Sequence[str]) -> str:
    """How a view name tells overlaid episodes apart (later episodes: darker, thicker lines)."""
    if len(labels) < 2:
        return ""
    return "; " + ", ".join(f"{w} {lab}" for w, lab in zip(_widths(len(labels)), labels, strict=True))


def _widths(n: int) -> list[str]:
    return ["thin", "thick"] if n == 2 else ["thin", *(["thicker"] * (n - 2)), "thickest"]


def episode_blueprint(
    roots: Sequence[str],
    *,
    task: str = "imbalance",
    labels: Sequence[str] | None = None,
    attack_window: tuple[float, float] | None = None,
    episode_s: float | None = None,
    map_bounds=None,
    with_map: bool = True,
) -> rrb.Blueprint:
    """The layout for the episode roots ``roots`` (see the module docstring).

    ``episode_s`` fixes the time axes to ``[0, episode_s]`` (without it, to the data);
    ``attack_window`` only names the state lane (the window itself is drawn from data).
    """
    labels = list(labels or roots)
    eps = episode_names(labels)
    whole = _whole_episode(episode_s)
    stress = ("vo_worst", "vo", "Largest voltage oscillation VO") if task == "oscillation" else (
        "vi_worst", "vi", "Largest voltage imbalance VI")
    window = "" if attack_window is None or attack_window[0] >= attack_window[1] else (
        f" ({attack_window[0]:g}-{attack_window[1]:g} s)")
    left = rrb.Vertical(
        _ts(f"Phase voltages at the worst bus (pu): {PHASES}{eps}", roots, ["voltage/worst_bus"], "voltage",
            episode_s=episode_s),
        _ts(f"{stress[2]}{eps}", roots, [stress[0]], stress[1], episode_s=episode_s),
        _ts(f"Agent offsets per phase (pu): {PHASES}", roots, ["offsets"], "offsets", episode_s=episode_s,
            y_range=(-0.11, 0.11)),
        _ts(f"Reactive power per phase (kvar): {PHASES}; defending dark, attacking pale", roots,
            ["power/q_def", "power/q_att"], "q", episode_s=episode_s),
        # one attack lane (the episodes share the scenario), one worst-bus lane per episode
        rrb.StateTimelineView(name=f"Attack window{window}, the magenta step in every plot / worst bus",
                              origin="/", contents=[f"/{roots[0]}/attack/window", *(f"/{r}/worst_bus" for r in roots)],
                              time_view=whole.get("axis"), time_ranges=whole["time_ranges"]),
        row_shares=[3, 2, 2, 3, 1.0 + 0.75 * len(roots)],
    )
    pairs = list(zip(roots, labels, strict=True))
    texts = rrb.Vertical(
        rrb.Horizontal(*[rrb.TextDocumentView(name=f"Scenario ({lab})", origin=f"/{r}/scenario") for r, lab in pairs]),
        rrb.Horizontal(*[rrb.TextDocumentView(name=f"Metrics ({lab})", origin=f"/{r}/summary") for r, lab in pairs]),
        row_shares=[1, 1.2],
    )
    extras = rrb.Vertical(
        texts,
        _ts("Voltage min / max over all nodes (pu): min dark, max light", roots, ["voltage/range"], "v_range",
            episode_s=episode_s),
        _ts("Worst VO purple, worst VI red", roots, ["vo_worst", "vi_worst"], "vo_vi", episode_s=episode_s),
        _ts("Active power per phase (kW): defending dark, attacking pale", roots,
            ["power/p_def", "power/p_att"], "p", episode_s=episode_s),
        row_shares=[5.5, 1.5, 1.5, 1.5],
    )
    columns: list = [left]
    if with_map:
        bounds = map_bounds or ((-1.0, 1.0), (-1.0, 1.0))
        layer = "vo" if task == "oscillation" else "vi"
        views = [_map(f"Voltage ({lab})", r, "buses", bounds) for r, lab in pairs]
        views += [_map(f"{layer.upper()} per bus ({lab})", r, layer, bounds) for r, lab in pairs]
        columns.append(rrb.Grid(*views, grid_columns=len(pairs)))
    columns.append(extras)
    shares = [5, 4, 3.4] if with_map else [5, 3]
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=shares),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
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
