"""Each feeder's base case is a plausible operating point and its attacks show (issue 24).

IEEE 8500 with an inverter of 100 % of its load's kW at every one of its 1 177 loads
oscillated with no attack (VO 4.3, VI 8.1 % before the attack): its Volt-VAR loop gain was
~3x IEEE 13's. Its manifest sizes the PV at 35 % (docs/model.md, section 2, "IEEE 8500").
"""

from __future__ import annotations

import numpy as np
import opendssdirect
import pytest

from derbench.evaluation import evaluate
from derbench.grid.feeder import PV_PREFIX, compile_circuit, load_feeder
from derbench.grid.manifest import feeders_dir, load_manifest

PV_SHARE = 0.9  # the derived PV shapes' mean sun (feeders/make_manifests.py)
SLOPE_PU = 0.03  # eta4 - eta3 of the default Volt-VAR curve: full absorption over 0.03 pu


def volt_var_gain(name: str, pv_size: float) -> np.ndarray:
    """Per inverter, the static Volt-VAR loop gain on OpenDSS: the drop of its sensed voltage
    when every inverter absorbs 10 % of its rating (1.1 x peak PV), per unit of rating, over
    the curve's slope width. PV at PV_SHARE of peak, loads nominal, the manifest's taps."""
    f = load_feeder(name)
    ctx = opendssdirect.NewContext()
    compile_circuit(ctx, f.manifest)
    index = {n.lower(): i for i, n in enumerate(ctx.Circuit.AllNodeNames())}
    terminals = [[index[f"{bus}.{k}"] for k in nodes] for bus, nodes, _ in f._terminals]
    peak = pv_size * f.load_kw[f.inverter_load_index]

    def sensed(q_frac: float) -> np.ndarray:
        for j, load in enumerate(f.manifest.loads):
            ctx.Loads.Name(PV_PREFIX + load)
            ctx.Loads.kW(-PV_SHARE * peak[j])
            ctx.Loads.kvar(q_frac * 1.1 * peak[j])
        ctx.Solution.Solve()
        assert ctx.Solution.Converged()
        v = np.asarray(ctx.Circuit.AllBusMagPu())
        return np.array([v[t].mean() for t in terminals])

    return (sensed(0.0) - sensed(0.1)) / 0.1 / SLOPE_PU


def test_ieee8500_volt_var_loop_gain_is_ieee13s_at_its_pv_size():
    # Measured: IEEE 13 median 2.84 (max 4.40); IEEE 8500 at 100 % PV 7.8 (12.6) with the
    # taps of the time, at its pv_size 0.35 3.21 (5.26). The gain grows with the inverters' size.
    k13 = np.median(volt_var_gain("ieee13", 1.0))
    size = load_manifest("ieee8500").pv_size
    assert size == 0.35
    at_size = volt_var_gain("ieee8500", size)
    full = volt_var_gain("ieee8500", 1.0)
    assert np.median(at_size) <= 1.25 * k13
    assert np.median(full) >= 2.5 * k13


def test_ieee8500_manifest_freezes_what_its_controls_settle_to():
    """Taps and switched capacitors in the manifest are OpenDSS's own controlled solve at the
    manifest's PV (pv_size x PV_SHARE x load kW); before, the capacitors were left all in
    while the taps had been solved with three of them out."""
    man = load_manifest("ieee8500")
    ctx = opendssdirect.NewContext()
    ctx.Basic.AllowChangeDir(False)
    ctx.Text.Command(f'compile "{man.master}"')
    ctx.Text.Command("set maxiterations=50")
    ctx.Text.Command("set maxcontroliter=200")
    for name in ctx.Loads.AllNames():
        ctx.Loads.Name(name)
        ctx.Text.Command(
            f"New Load.tmp_pv_{name} Bus1={ctx.CktElement.BusNames()[0]} Phases={ctx.Loads.Phases()} "
            f"Model=1 kV={ctx.Loads.kV()} kW={-PV_SHARE * man.pv_size * ctx.Loads.kW()} kvar=0"
        )
    ctx.Solution.Solve()
    assert ctx.Solution.Converged()
    for reg in man.regulators:
        ctx.Transformers.Name(reg.transformer)
        ctx.Transformers.Wdg(reg.winding)
        assert round((ctx.Transformers.Tap() - 1.0) / 0.00625) == reg.tap, reg.transformer
    states = {}
    i = ctx.CapControls.First()
    while i:
        ctx.Capacitors.Name(ctx.CapControls.Capacitor())
        states[ctx.Capacitors.Name().lower()] = ctx.Capacitors.States()[0]
        i = ctx.CapControls.Next()
    written = {c.split(".")[1]: int(c.split("[")[1][0]) for c in man.commands if c.startswith("Capacitor.")}
    assert written == states and 0 in states.values()  # the controls switch one off at this PV


@pytest.mark.slow
def test_ieee8500_is_calm_before_its_attacks():
    # ~6 min on 2 shared cores, ~5 of them building the 1 177-inverter env twice. Measured on
    # 400 s episodes (200 s before the launch): oscillation VO 0.0004 before, 3.5 during; VI 2.1 %
    # before; imbalance VI 4.4 % during (attack-window means). At 100 % PV: VO 4.3, VI 8.1 % before.
    kw = dict(feeder="ieee8500", attack_share=0.3, episodes=1, seed=0, episode_s=300, attack_start_s=200)
    osc = evaluate(None, task="oscillation", **kw).episodes[0]
    imb = evaluate(None, task="imbalance", **kw).episodes[0]
    for ep in (osc, imb):
        assert ep["converged"]
        assert ep["vo_pre_max"] <= 1e-3
        assert ep["vi_pre_max"] <= 0.025
    assert osc["vo_attack_max"] >= 1000 * osc["vo_pre_max"]
    assert imb["vi_attack_mean"] >= 1.8 * imb["vi_pre_max"]
    assert imb["vo_attack_max"] <= 0.05


@pytest.mark.parametrize("feeder", ["ieee13", "ieee123"])
def test_attacks_show_on_calm_feeders(feeder):
    # 8-12 s each. Measured (episode 0, 30 %): VO before 0.00027 / 0.00006, attack-window max
    # 0.344 / 0.319; VI before 1.05 / 1.67 %, imbalance attack-window mean 3.04 / 3.12 %.
    osc = evaluate(None, feeder=feeder, task="oscillation", attack_share=0.3, episodes=1, seed=0).episodes[0]
    imb = evaluate(None, feeder=feeder, task="imbalance", attack_share=0.3, episodes=1, seed=0).episodes[0]
    assert osc["converged"] and imb["converged"]
    assert osc["vo_pre_max"] <= 3e-4
    assert 0.29 <= osc["vo_attack_max"] <= 0.35
    assert imb["vi_pre_max"] <= 0.02
    assert 0.025 <= imb["vi_attack_mean"] <= 0.035
    assert imb["vo_attack_max"] <= 0.01  # the imbalance attack does not oscillate


def test_pv_size_defaults_to_one_and_is_checked(tmp_path):
    assert [load_manifest(n).pv_size for n in ("ieee13", "ieee37", "ieee123")] == [1.0] * 3
    text = (feeders_dir() / "ieee13.toml").read_text()
    master = str(load_manifest("ieee13").master)
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('master = "electricdss-tst/13Bus/IEEE13Nodeckt.dss"',
                                f'master = "{master}"\npv_size = 0'))
    with pytest.raises(ValueError, match="pv_size must be in"):
        load_manifest(bad)
