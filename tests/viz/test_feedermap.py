"""The feeder map's geometry and per-bus values, on feeders with and without full coordinates."""

import numpy as np
import pytest

from derbench.grid.feeder import load_feeder
from derbench.viz.feedermap import FeederMap, pack_rgba, stress_colors, voltage_colors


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
