"""Feeders compile from their manifests; bad manifests and DSS files fail clearly."""

import math
import shutil

import numpy as np
import pytest

from derbench.grid.feeder import Feeder, FeederError, load_feeder
from derbench.grid.manifest import feeders_dir, load_manifest
from derbench.grid.profiles import derive_profiles


@pytest.mark.parametrize(
    "name, loads, three_phase_buses",
    [("ieee13", 15, 10), ("ieee37", 30, 38), ("ieee123", 91, 70)],
)
def test_feeders_compile_with_one_inverter_per_load(name, loads, three_phase_buses):
    f = load_feeder(name)
    assert f.n_inverters == len(f.load_names) == loads
    assert len(f.imbalance_buses) == three_phase_buses
    assert f.channel_matrix.shape == (len(f.all_channels), len(f.node_names))
    assert np.allclose(f.inverter_average.sum(axis=1), 1.0)
    assert not np.isnan(f.bus_xy[[f.bus_names.index(b) for b in f.imbalance_buses[:3]]]).any()


def test_ieee37_monitors_node_to_ground_voltages_as_pycigar():
    # Model change (issue 8, item 1): PyCIGAR reads node-to-ground magnitudes (AllBusMagPu);
    # line-to-line monitoring is the "ll" variant below.
    f = load_feeder("ieee37")
    assert f.manifest.voltage == "ln" and f.manifest.sensing == "mean"
    assert all(len(c.nodes) == 1 for c in f.channels)
    assert {round(c.base_v) for c in f.channels if c.bus not in ("775",)} == {round(4800 / math.sqrt(3))}
    # phase of each inverter follows the load's name (S701a -> a, ...), the 3-phase load S728 -> abc
    phase = dict(zip(f.manifest.loads, f.inverter_phase))
    assert phase["s701a"] == 0 and phase["s701b"] == 1 and phase["s701c"] == 2 and phase["s728"] == 3


def test_line_to_line_variant_monitors_4_8_kv_pairs():
    f = load_feeder("ieee37")
    lay = f.layout("ll", "ll")
    assert all(len(c.nodes) == 2 for c in lay.channels)
    assert {round(c.base_v) for c in lay.channels if c.bus not in ("775",)} == {4800}
    assert lay.imbalance_buses == f.imbalance_buses


def _phasors(f, values: dict[str, complex]) -> np.ndarray:
    v = np.zeros(len(f.node_names), dtype=complex)
    for node, x in values.items():
        v[f.node_names.index(node)] = x
    return v


def test_channel_matrix_reproduces_line_to_line_magnitudes():
    f = load_feeder("ieee37")
    lay = f.layout("ll", "ll")
    base = 4800 / math.sqrt(3)
    v = _phasors(f, {"701.1": base, "701.2": base * np.exp(-2j * np.pi / 3)})
    row = next(k for k, c in enumerate(lay.channels) if c.bus == "701" and c.nodes == (1, 2))
    assert abs(lay.channel_matrix[row] @ v) == pytest.approx(1.0)


@pytest.mark.parametrize("sensing", ["mean", "first", "ll"])
def test_inverter_senses_its_load_terminals_as_configured(sensing):
    # S701a is a single-phase delta load across 701.1-701.2 (IEEE 37 is 3-wire delta).
    f = load_feeder("ieee37")
    lay = f.layout("ln", sensing)
    base = 4800 / math.sqrt(3)
    va, vb = 1.03 * base, 0.97 * base * np.exp(-2j * np.pi / 3)
    v = _phasors(f, {"701.1": va, "701.2": vb, "701.3": base * np.exp(2j * np.pi / 3)})
    k = f.manifest.loads.index("s701a")
    sensed = lay.inverter_average[k] @ np.abs(lay.channel_matrix @ v)
    expected = {
        "mean": (1.03 + 0.97) / 2,  # pseudo_api.get_node_voltage: mean of AllBusMagPu
        "first": 1.03,
        "ll": abs(va - vb) / 4800,
    }[sensing]
    assert sensed == pytest.approx(expected, rel=1e-12)


def test_unknown_sensing_is_refused():
    with pytest.raises(FeederError, match="sensing must be one of"):
        load_feeder("ieee37").layout("ln", "avg")


def test_unknown_feeder_names_the_choices():
    with pytest.raises(ValueError, match="unknown feeder 'ieee999'.*ieee37"):
        load_feeder("ieee999")


def _copy_feeder(tmp_path, text_edit=None, manifest_edit=None):
    src = feeders_dir()
    shutil.copytree(src / "pycigar", tmp_path / "pycigar")
    shutil.copytree(src / "electricdss-tst" / "37Bus", tmp_path / "electricdss-tst" / "37Bus")
    manifest = (src / "ieee37.toml").read_text()
    if manifest_edit:
        manifest = manifest_edit(manifest)
    path = tmp_path / "ieee37.toml"
    path.write_text(manifest)
    if text_edit:
        dss = tmp_path / "pycigar" / "ieee37busdata" / "ieee37.dss"
        dss.write_text(text_edit(dss.read_text()))
    return path


def test_a_dss_file_that_does_not_compile_is_a_clear_error(tmp_path):
    path = _copy_feeder(tmp_path, text_edit=lambda t: t.replace("New Line.L1 ", "New Lin.L1 ", 1))
    with pytest.raises(FeederError, match="feeder ieee37: OpenDSS refused"):
        Feeder(load_manifest(path))


def test_a_manifest_naming_a_missing_load_is_a_clear_error(tmp_path):
    path = _copy_feeder(tmp_path, manifest_edit=lambda t: t.replace('load = "s744a"', 'load = "s999x"'))
    with pytest.raises(FeederError, match="s999x"):
        Feeder(load_manifest(path))


def test_a_manifest_with_a_bad_phase_is_refused(tmp_path):
    path = _copy_feeder(tmp_path, manifest_edit=lambda t: t.replace('phase = "a"', 'phase = "x"', 1))
    with pytest.raises(ValueError, match="phase 'x'"):
        load_manifest(path)


def test_profiles_are_reproducible_and_normalised():
    a, b = derive_profiles("ieee37", 30), derive_profiles("ieee37", 30)
    assert np.array_equal(a.load, b.load) and np.array_equal(a.pv, b.pv)
    assert a.load.shape == (30, 14400)
    assert np.allclose(a.pv.max(axis=1), 1.0)  # peak PV = 100 % of the load's nominal kW
    assert np.all((a.load.mean(axis=1) > 0.89) & (a.load.mean(axis=1) < 1.11))
    assert np.all(a.pv >= 0)
    assert np.abs(np.diff(a.load, axis=1)).max() < 0.05  # no seams: 1 s steps stay small
    other = derive_profiles("ieee123", 30)
    assert not np.array_equal(a.load, other.load)  # seeded by feeder name


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda t: t.replace("vreg = 138.0\n", ""), "lacks 'vreg'"),
        (lambda t: t.replace("vreg = 138.0", "vreg = 138.0\nvregg = 1"), "unknown keys"),
        (lambda t: t.replace('phases = ["a", "b", "c"]', 'phases = ["a", "d"]'), "phases"),
        (lambda t: t.replace("tap = 16\nmax", "tap = 17\nmax"), "tap must be"),
    ],
)
def test_a_bad_regulator_control_section_is_refused(tmp_path, edit, match):
    path = _copy_feeder(tmp_path, manifest_edit=edit)
    with pytest.raises(ValueError, match=match):
        load_manifest(path)


def test_the_regulator_variants_compile_their_own_circuits():
    ctl, fixed = load_feeder("ieee37"), load_feeder("ieee37", "fixed")
    assert ctl.manifest.regulator == "control" and [r.transformer for r in ctl.regulators] == ["reg2"]
    assert [r.transformer for r in fixed.regulators] == ["reg1a", "reg1c"] and fixed.regulator_control is None
    assert ctl.node_names == fixed.node_names
    assert [ctl.node_names[i] for i in ctl.regulator_sense_nodes] == ["799r.1", "799r.2", "799r.3"]
    assert ctl.regulator_base_v == pytest.approx(2771.28129 / 3**0.5)  # wye winding of 2.77 kV
    with pytest.raises(ValueError, match="no \\[regulator_control\\]"):
        load_feeder("ieee13", "control")
