"""Attacks and defence on the real IEEE 37 feeder in OpenDSS (no mocks of the physics)."""

import pytest
import torch

from derbench import make_env
from derbench.evaluation import evaluate
from derbench.rollout import rollout


def constant_policy(offsets):
    def policy(td):
        obs = td["observation"]
        return td.set("action", torch.tensor(offsets, dtype=obs.dtype).expand(*obs.shape[:-1], 3).clone())

    return policy


# The inverter and attack physics below run on the feeder with its regulator holding still
# (regulator='fixed', the tests' model before the tap control of issue 8 item 5): a tap
# staircase would add its own voltage steps. The controlled regulator is tested at the end
# of this file and against OpenDSS's RegControl in tests/grid/test_regulator.py.
FIXED = dict(regulator="fixed")


@pytest.fixture(scope="module")
def oscillation_30():
    # 8 episodes = the evaluation set's two profile windows (x4 delay seeds), run as one batch
    return evaluate(None, feeder="ieee37", task="oscillation", attack_share=0.3, episodes=8, seed=0, **FIXED)


@pytest.fixture(scope="module")
def imbalance_30():
    return evaluate(None, feeder="ieee37", task="imbalance", attack_share=0.3, episodes=8, seed=0, **FIXED)


def test_steady_feeder_settles_without_oscillation():
    env = make_env(feeder="ieee37", task="none", batch_size=(1,), seed=0, freeze_profile=True, record_seconds=True, **FIXED)
    ro = rollout(env, None, torch.tensor([3]))
    v = ro.trace["v"][0]  # [T, channels]
    step = (v[1:] - v[:-1]).abs().amax(dim=-1)
    assert step[100:].max() < 1e-5, "voltages keep moving under a constant profile"
    assert ro.trace["vo_worst"][0].max() < 1e-4
    assert 0.9 < v.min() and v.max() < 1.1


def test_oscillation_attack_makes_voltages_oscillate(oscillation_30):
    for ep in oscillation_30.episodes:
        assert ep["vo_attack_max"] >= 10 * ep["vo_pre_max"], ep
        assert ep["vo_attack_max"] > 1e-3
    trace = oscillation_30.rollout.trace
    for row in (0, 4):  # one episode of each profile window
        t, v = trace["sim_time"][row], trace["v"][row]
        x = v[:, int(torch.argmax(v[t >= 300].std(dim=0)))]  # the channel that swings most
        dx, tt = x[1:] - x[:-1], t[1:]
        swing = x[(t >= 400) & (t < 460)]
        assert float(swing.max() - swing.min()) > 2e-3, "less than 2 mV peak to peak"
        assert dx[tt >= 250].std() > 10 * dx[(tt >= 50) & (tt < 200)].std()
        centred = swing - swing.mean()
        assert int(((centred[1:] > 0) != (centred[:-1] > 0)).sum()) >= 10, "no sustained oscillation"


def test_imbalance_attack_unbalances_the_feeder(imbalance_30):
    for ep in imbalance_30.episodes:
        assert ep["vi_attack_max"] >= 0.02, ep  # the paper shows ~3 %
        assert ep["vi_pre_max"] < 0.01
    # PyCIGAR's sensing and evaluation windows (issue 8): the paper's ~3 %, at least 2.5 %
    assert imbalance_30.summary["vi_attack_max"] >= 0.025
    assert imbalance_30.summary["vi_steady_max"] >= 0.025


def test_counter_offset_acts_on_the_physics(imbalance_30):
    # The attack shifts phase a and c down and b up; shifting the defenders the other way
    # must lower the imbalance: the action channel reaches the power flow.
    countered = evaluate(
        constant_policy([0.05, -0.05, 0.05]), feeder="ieee37", task="imbalance",
        attack_share=0.3, episodes=8, seed=0, **FIXED,
    )
    assert countered.summary["vi_attack_max"] < 0.8 * imbalance_30.summary["vi_attack_max"]
    assert countered.summary["vi_attack_mean"] < 0.7 * imbalance_30.summary["vi_attack_mean"]
    assert countered.summary["reward"] > imbalance_30.summary["reward"]
    # offsets move the defenders' curves: on phase b (shifted down) they absorb more VARs
    q_none = imbalance_30.rollout.trace["q_def"][:, -1]
    q_ctr = countered.rollout.trace["q_def"][:, -1]
    assert (q_ctr[:, 1] < q_none[:, 1] - 10.0).all()


@pytest.mark.slow
def test_ieee8500_runs_and_the_imbalance_attack_unbalances_it():
    # ~2 minutes on 2 cores: 1177 inverters on split-phase secondaries
    r = evaluate(None, feeder="ieee8500", task="imbalance", attack_share=0.3, episodes=1, seed=0)
    ep = r.episodes[0]
    assert ep["converged"]
    assert ep["vi_attack_mean"] > 2 * ep["vi_pre_max"]


@pytest.mark.parametrize("feeder", ["ieee13", "ieee123"])
def test_attacks_act_on_the_other_feeders(feeder):
    osc = evaluate(None, feeder=feeder, task="oscillation", attack_share=0.3, episodes=1, seed=0).episodes[0]
    imb = evaluate(None, feeder=feeder, task="imbalance", attack_share=0.3, episodes=1, seed=0).episodes[0]
    assert osc["converged"] and imb["converged"]
    assert osc["vo_attack_max"] >= 10 * osc["vo_pre_max"]
    assert imb["vi_attack_max"] >= 1.5 * imb["vi_pre_max"]


def test_the_earlier_model_stays_available_as_a_named_variant():
    # Issue 8: PyCIGAR's reading is the default; derbench's earlier model (line-to-line sensing,
    # per-channel VO, spread windows) gives its old undefended 30 % imbalance, 2.20 %.
    from derbench.envs.config import EARLIER_MODEL

    r = evaluate(None, feeder="ieee37", task="imbalance", attack_share=0.3, episodes=8, seed=0,
                 **EARLIER_MODEL)
    assert r.summary["vi_attack_max"] == pytest.approx(0.0220, abs=5e-4)


# -- the default model: PyCIGAR's regulator under time-mode tap control --------------------


def test_controlled_regulator_walks_to_its_band_and_the_feeder_then_settles():
    env = make_env(feeder="ieee37", task="none", batch_size=(2,), seed=0, freeze_profile=True, record_seconds=True)
    ro = rollout(env, None, torch.tensor([3, 3]), trace_keys=("v", "reg_tap", "vo_worst"))
    taps = ro.trace["reg_tap"]  # [2, T]: the same scenario in both rows
    moves = (taps[0, 1:] != taps[0, :-1]).nonzero().flatten()
    assert taps[0, 0] < 16 and len(moves) >= 2  # down from 16 during warm-up and episode
    gaps = moves[1:] - moves[:-1]
    # one tap per tap_delay_s (30 s) while taps are pending; a new excursion waits delay_s (15 s)
    assert ((gaps >= 15) & (gaps <= 30)).all() and (gaps == 30).float().mean() > 0.5
    assert torch.equal(taps[0], taps[1])
    v = ro.trace["v"][0]
    step = (v[1:] - v[:-1]).abs().amax(dim=-1)
    last = int(moves[-1]) + 2
    assert step[last + 50:].max() < 1e-5, "voltages keep moving once the taps stand still"
    assert 0.9 < v.min() and v.max() < 1.1


def test_undefended_imbalance_at_the_default_model_is_the_papers_size():
    # Issue 8: worst VI 2.5-3.5 % (paper ~3 %) with the undefended 30 % imbalance attack
    r = evaluate(None, feeder="ieee37", task="imbalance", attack_share=0.3, episodes=8, seed=0)
    assert 0.025 <= r.summary["vi_attack_max"] <= 0.035
    assert r.summary["vi_steady_max"] >= 0.025
    assert r.summary["vi_attack_max"] > 1.5 * r.summary["vi_pre_max"]
