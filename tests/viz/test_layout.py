"""The episode layout (issue 9): whole-episode time axes, no tabs, no legends over the curves,
the attack window as data, and a map whose VO / VI colours follow the recording's range."""

import numpy as np
import pyarrow as pa
import pytest
import rerun.blueprint as rrb

from derbench.viz.blueprint import episode_blueprint
from derbench.viz.entities import ATTACK_MARKS, MARKS_ROOT, episode_roots_for
from derbench.viz.feedermap import nice_ceil
from derbench.viz.readback import read_rrd

from ._helpers import SHORT

T, START = SHORT["episode_s"], SHORT["attack_start_s"]
INFINITE = 3  # type code of TimeRangeBoundary.Infinite in rerun's VisibleTimeRange union


def _walk(node):
    yield node
    if isinstance(node, rrb.Container):
        for child in node.contents:
            yield from _walk(child)


def _views(bp, cls):
    return [v for v in _walk(bp.root_container) if isinstance(v, cls)]


def _whole_timeline(view) -> bool:
    ranges = view.properties["VisibleTimeRanges"].ranges.as_arrow_array()
    rng = ranges.field("range")
    return (ranges.field("timeline").to_pylist() == ["sim_time"]
            and all(pa.compute.all(pa.compute.equal(rng.field(k).type_codes, INFINITE)).as_py()
                    for k in ("start", "end")))


@pytest.fixture(scope="module")
def blueprint():
    return episode_blueprint(["no_defence", "trained"], task="imbalance", labels=["no defence", "trained"],
                             attack_window=(START, T), episode_s=T, map_bounds=((0, 1), (0, 1)))


def test_every_time_series_shows_the_whole_episode(blueprint):
    views = _views(blueprint, rrb.TimeSeriesView)
    assert len(views) == 7
    for v in views:
        assert _whole_timeline(v), v.name
        assert v.properties["TimeAxis"].view_range.as_arrow_array().to_pylist() == [{"start": 0, "end": T * 10**9}]
        assert v.properties["PlotLegend"].visible.as_arrow_array().to_pylist() == [False]  # off the curves
    (lane,) = _views(blueprint, rrb.StateTimelineView)
    assert _whole_timeline(lane)


def test_no_tabs_scenario_and_metrics_always_visible(blueprint):
    containers = [c for c in _walk(blueprint.root_container) if isinstance(c, rrb.Container)]
    assert not [c for c in containers if isinstance(c, rrb.Tabs)]
    origins = {v.origin for v in _views(blueprint, rrb.TextDocumentView)}
    assert origins == {f"/{r}/{d}" for r in ("no_defence", "trained") for d in ("scenario", "summary")}


def test_every_plot_carries_its_attack_mark(blueprint):
    for v in _views(blueprint, rrb.TimeSeriesView):
        marks = [c for c in v.contents if c.startswith(f"/{MARKS_ROOT}/")]
        assert len(marks) == 1 and marks[0].split("/")[-1] in ATTACK_MARKS, v.name


def test_maps_carry_their_legends(blueprint):
    maps = _views(blueprint, rrb.Spatial2DView)
    assert len(maps) == 4  # voltage and VI for each episode
    for v in maps:
        layer = "voltage" if "/map/buses" in " ".join(v.contents) else "vi"
        assert f"{v.origin}/legend/{layer}" in v.contents and f"{v.origin}/legend/{layer}_labels" in v.contents


def test_view_episodes_gives_the_layout_the_episode_length(monkeypatch):
    import derbench.viz.view as view

    seen = {}

    def stop(**kwargs):
        seen.update(kwargs)
        raise RuntimeError("stop here")

    monkeypatch.setattr(view, "open_recording", stop)
    with pytest.raises(RuntimeError, match="stop here"):
        view.view_episodes([("no defence", None)], episode_s=60, attack_start_s=20, verbose=False)
    for v in _views(seen["blueprint"], rrb.TimeSeriesView):
        assert v.properties["TimeAxis"].view_range.as_arrow_array().to_pylist() == [{"start": 0, "end": 60 * 10**9}]


def test_marks_root_never_collides_with_an_episode():
    assert episode_roots_for(["attack marks", "attack_marks", "x"]) == ["attack_marks_2", "attack_marks_3", "x"]


# -- what the recording holds ----------------------------------------------------------
def test_attack_marks_step_through_every_panel(recorded):
    res, path = recorded
    ents = read_rrd(path)
    for key in ATTACK_MARKS:
        t, vals = ents[f"/{MARKS_ROOT}/{key}"].series()
        np.testing.assert_array_equal(t, np.arange(T))
        before, during = vals[:START, 0], vals[START:, 0]
        assert np.all(before == before[0]) and np.all(during == during[0]) and during[0] > before[0], key
    vi = np.concatenate([tr.vi_worst for tr in res.traces])
    _, marks = ents[f"/{MARKS_ROOT}/vi"].series()
    assert marks.min() < vi.min() and marks.max() > vi.max()  # just outside the data: no curve hidden
    _, off = ents[f"/{MARKS_ROOT}/offsets"].series()
    assert (off.min(), off.max()) == (-0.1, 0.1)  # the offsets panel's fixed range


def test_vo_colours_vary_per_bus_on_the_recordings_scale(recorded):
    res, path = recorded
    ents = read_rrd(path)
    for root in ("no_defence", "trained"):
        vo = ents[f"/{root}/map/vo"]
        np.testing.assert_array_equal(vo.times["sim_time"], np.arange(T))
        cols = np.asarray(vo.rows["Points2D:colors"], dtype=np.uint64)
        grey = 0x969696FF  # buses without a VO observer
        assert max(len(set(row) - {grey}) for row in cols[START:]) >= 4, root  # not one colour for all
    for layer, field in (("vo", "vo_worst"), ("vi", "vi_worst")):
        legends = [ents[f"/{r}/map/legend/{layer}_labels"].static["Points2D:labels"] for r in ("no_defence", "trained")]
        assert legends[0] == legends[1]  # one scale for the episodes of a recording
        assert legends[0][0] == f"{layer.upper()} 0"
        # the top of the scale is the recording's largest value (2 significant digits), not a fixed one
        top, largest = float(legends[0][-1].split()[1]), max(float(np.max(getattr(tr, field))) for tr in res.traces)
        assert largest <= top * (1 + 1e-9) and top <= 1.1 * largest, layer


def test_nice_ceil():
    assert nice_ceil(0.00423) == pytest.approx(0.0043)
    assert nice_ceil(0.05) == pytest.approx(0.05)
    assert nice_ceil(float("nan"), 1e-5) == 1e-5 and nice_ceil(0.0, 1e-5) == 1e-5
