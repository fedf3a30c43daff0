"""The feeder map's geometry and per-bus values, on feeders with and without full coordinates."""

import numpy as np
import pytest

from derbench.grid.feeder import load_feeder
from derbench.viz.feedermap import (
    FeederMap,
    pack_rgba,
    stress_colors,
    stress_legend,
    voltage_colors,
    voltage_legend,
)


@pytest.mark.parametrize("name", ["ieee13", "ieee37", "ieee123"])
def test_every_bus_a_finite_point_every_line_a_strip(name):
    feeder = load_feeder(name)
    fm = FeederMap.from_feeder(feeder)
    assert fm.xy.shape == (len(feeder.bus_names), 2) and np.isfinite(fm.xy).all()
    lines = {tuple(sorted(e)) for e in feeder.edges if e[0] != e[1]}
    assert fm.n_lines == len(lines)
    assert fm.strips().shape == (len(lines), 2, 2)
    assert fm.inverter_xy.shape == (feeder.n_inverters, 2) and np.isfinite(fm.inverter_xy).all()
    # the BusXY coordinates are kept where they exist
    given = np.isfinite(feeder.bus_xy).all(axis=1)
    np.testing.assert_array_equal(fm.xy[given], feeder.bus_xy[given])


def test_buses_without_coordinates_sit_next_to_their_neighbours():
    feeder = load_feeder("ieee123")
    fm = FeederMap.from_feeder(feeder)
    missing = np.flatnonzero(~fm.placed)
    assert len(missing) == 2  # 300_open, 94_open
    span = np.ptp(fm.xy[fm.placed], axis=0).max()
    for i in missing:
        nbrs = [b if a == i else a for a, b in fm.lines if i in (a, b)]
        assert nbrs
        dist = np.linalg.norm(fm.xy[nbrs] - fm.xy[i], axis=1).min()
        assert dist < 0.1 * span


def test_no_coordinates_at_all_gives_a_tree_layout():
    feeder = load_feeder("ieee13")

    class NoXY:
        def __getattr__(self, k):
            return getattr(feeder, k)

        bus_xy = np.full((len(feeder.bus_names), 2), np.nan)

    fm = FeederMap.from_feeder(NoXY())
    assert np.isfinite(fm.xy).all()
    assert len({tuple(p) for p in fm.xy}) == len(feeder.bus_names)  # no two buses on one spot


def test_per_bus_values():
    feeder = load_feeder("ieee37")
    fm = FeederMap.from_feeder(feeder)
    C = len(feeder.channels)
    v = np.full((2, C), 1.0)
    v[1, 5] = 0.93  # one channel of one bus sags
    bus = fm.bus_voltage(v)
    b5 = fm.channel_bus[5]
    assert bus[1, b5] == pytest.approx(0.93) and bus[0, b5] == pytest.approx(1.0)
    unmonitored = np.setdiff1d(np.arange(fm.n_bus), fm.channel_bus)
    assert np.isnan(bus[:, unmonitored]).all()
    vo = np.zeros((1, C))
    vo[0, 5] = 0.02
    assert fm.bus_max(vo)[0, b5] == pytest.approx(0.02)
    vi = fm.bus_vi(np.full((1, len(feeder.imbalance_buses)), 0.01))
    assert np.isfinite(vi[0, fm.imbalance_bus]).all()
    lines = fm.line_values(bus)
    assert lines.shape == (2, fm.n_lines) and np.nanmin(lines[1]) == pytest.approx(0.93)


def test_colours():
    c = voltage_colors(np.array([0.95, 1.0, 1.05, np.nan]))
    assert c.dtype == np.uint8 and c.shape == (4, 4)
    assert c[0, 2] > c[0, 0]  # low voltage: blue
    assert c[2, 0] > c[2, 2]  # high voltage: red
    assert tuple(c[1, :3]) == (247, 247, 247)  # 1 pu: white
    assert tuple(c[3]) == (150, 150, 150, 255)  # no value: grey
    s = stress_colors(np.array([0.0, 0.5, 10.0]), vmax=1.0)
    assert s[0].sum() > s[2].sum()  # pale to dark
    assert pack_rgba(np.array([[1, 2, 3, 4]], dtype=np.uint8))[0] == 0x01020304


def test_vo_per_bus_from_per_inverter_observers():
    feeder = load_feeder("ieee37")
    fm = FeederMap.from_feeder(feeder, vo_bus=feeder.inverter_bus)
    n = feeder.n_inverters
    vo = np.tile(np.linspace(0.0, 0.01, n), (2, 1))
    bus = fm.bus_vo(vo)
    assert bus.shape == (2, fm.n_bus)
    for k in range(n):  # each bus: the largest VO of its inverters
        b = fm.inverter_bus[k]
        assert bus[0, b] == pytest.approx(vo[0, fm.inverter_bus == b].max())
    assert np.isnan(bus[0, np.setdiff1d(np.arange(fm.n_bus), fm.inverter_bus)]).all()  # no observer: no value
    assert len(np.unique(bus[0][np.isfinite(bus[0])])) > 5  # varies per bus
    # without the declared owners, per-inverter and per-channel VO are both recognised
    plain = FeederMap.from_feeder(feeder)
    np.testing.assert_array_equal(plain.bus_vo(vo), bus)
    assert plain.bus_vo(np.zeros((1, len(feeder.channels)))).shape == (1, fm.n_bus)
    with pytest.raises(ValueError, match="neither per channel nor per inverter"):
        plain.bus_vo(np.zeros((1, 7)))


@pytest.mark.parametrize("name", ["ieee13", "ieee37", "ieee123"])
def test_legend_swatches_sit_inside_the_view_beside_the_map(name):
    fm = FeederMap.from_feeder(load_feeder(name))
    (x0, x1), (y0, y1) = fm.extent(legend=True)
    xy = fm.legend_xy(7)
    assert (xy[:, 0] > fm.xy[:, 0].max()).all()  # right of every bus: covers nothing
    assert ((xy[:, 0] < x1) & (xy[:, 1] > y0) & (xy[:, 1] < y1)).all()
    assert np.all(np.diff(xy[:, 1]) > 0)  # a column, first at the top


def test_legend_swatches_are_the_scales_colours():
    rgba, labels = voltage_legend()
    assert labels[0] == "<= 0.950 pu" and labels[2] == "1.000 pu" and labels[4] == ">= 1.050 pu"
    np.testing.assert_array_equal(rgba[:5], voltage_colors(np.array([0.95, 0.975, 1.0, 1.025, 1.05])))
    rgba, labels = stress_legend(0.004, "VO")
    assert labels == ["VO 0", "VO 0.001", "VO 0.002", "VO 0.003", "VO 0.004"]
    np.testing.assert_array_equal(rgba[-1], stress_colors(np.array([1.0]), vmax=1.0)[0])  # darkest at the top
