"""The primary score's formula, its window, the KPIs, and no defence against itself."""

import math

import pytest

from derbench.envs.config import EnvConfig
from derbench.errors import DerbenchError
from derbench.protocol.runner import run_split
from derbench.protocol.scoring import episode_bootstrap_ci, kpis, primary_score, score_from_values
from derbench.protocol.splits import load_split
from derbench.protocol.window import scoring_window, window_terms

SHORT = {"episode_s": 120, "attack_start_s": 30, "warmup_s": 10}  # tests only: a 2-minute episode


class TestFormula:
    def test_a_ratio_of_sums_not_a_mean_of_ratios(self):
        none, policy = [10.0, 1.0], [5.0, 1.0]  # halves the big episode, leaves the small one
        assert primary_score(policy, none) == pytest.approx(1 - 6 / 11)
        mean_of_ratios = 1 - (0.5 + 1.0) / 2
        assert primary_score(policy, none) != pytest.approx(mean_of_ratios)

    def test_bounds(self):
        assert primary_score([0.0, 0.0], [3.0, 1.0]) == 1.0  # nothing left above the limit
        assert primary_score([3.0, 1.0], [3.0, 1.0]) == 0.0  # no better than no defence
        assert primary_score([6.0, 1.0], [3.0, 1.0]) == pytest.approx(1 - 7 / 4)
        assert primary_score([30.0, 10.0], [3.0, 1.0]) == -1.0  # clipped below

    def test_undefined_and_bad_input(self):
        with pytest.raises(DerbenchError, match="undefined"):
            primary_score([1.0], [0.0])
        with pytest.raises(DerbenchError, match="equal"):
            primary_score([1.0], [1.0, 2.0])
        with pytest.raises(DerbenchError, match="finite"):
            primary_score([math.nan], [1.0])

    def test_a_failed_episode_floors_the_score(self):
        ep = lambda q, ok=True: {"id": "e", "group": "core", "quantity": q, "converged": ok}  # noqa: E731
        assert score_from_values([ep(0.0, ok=False)], [ep(1.0)])["score"] == -1.0
        with pytest.raises(DerbenchError, match="no defence's power flow failed"):
            score_from_values([ep(0.0)], [ep(1.0, ok=False)])

    def test_episode_ci_is_seeded_and_brackets_the_score(self):
        p, n = [1.0, 2.0, 0.5, 4.0], [2.0, 2.0, 1.0, 8.0]
        a, b = episode_bootstrap_ci(p, n, seed=3), episode_bootstrap_ci(p, n, seed=3)
        assert a == b and a[0] <= primary_score(p, n) <= a[1]


class TestWindow:
    def test_the_default_derivation(self):
        cfg = EnvConfig()
        assert window_terms(cfg, "oscillation") == {
            "first_decision_s": 210, "switching_delay_s": 4, "output_filter_s": 10,
            "observer_delay_s": 4, "observer_filter_s": 10}
        assert scoring_window(cfg, "oscillation") == (238, 700)
        assert scoring_window(cfg, "imbalance") == (224, 700)

    def test_it_follows_the_config(self):
        assert scoring_window(EnvConfig(attack_start_s=125), "imbalance") == (150 + 14, 700)
        assert scoring_window(EnvConfig(attack_start_s=210), "imbalance")[0] == 224  # on a decision
        assert scoring_window(EnvConfig(vo_observer="channel", w_out=0.2), "oscillation")[0] == 210 + 4 + 5 + 10
        assert scoring_window(EnvConfig(attack_end_s=500), "oscillation") == (238, 500)


def _ep(attack, **kw):
    base = dict(id="x", group="g", attack=attack, vo_attack_mean=0.1, vo_attack_max=0.2, vi_attack_mean=0.01,
                vi_attack_max=0.02, safety_node_s=3, curtailed_kwh=1.0, mean_abs_offset=0.0, converged=True)
    return {**base, **kw}


def test_kpis_on_synthetic_values():
    policy = [_ep("imbalance", vi_attack_mean=0.02), _ep("imbalance", vi_attack_mean=0.04),
              _ep("none", mean_abs_offset=0.05, curtailed_kwh=2.5, vi_attack_mean=9.0)]
    none = [_ep("imbalance"), _ep("imbalance"), _ep("none", safety_node_s=0)]
    k = kpis(policy, none)
    assert k["vi_attack_mean"] == pytest.approx(0.03)  # attacked episodes only
    assert k["attack_free_episodes"] == 1 and k["attack_free_mean_abs_offset"] == 0.05
    assert k["attack_free_extra_curtailed_kwh"] == pytest.approx(1.5)
    assert k["safety_node_s"] == 9 and k["safety_node_s_vs_none"] == 3


@pytest.mark.parametrize("task_id", ["ieee37-oscillation-v1", "ieee37-imbalance-v1"])
def test_no_defence_scores_exactly_zero_against_itself(task_id):
    split = load_split(task_id, "test")
    # a core, an attack-free and a re-arming entry (two env groups), short episodes, torch engine
    pick = [next(e for e in split.entries if e.group == g) for g in ("core", "attack-free", "rearm")]
    from dataclasses import replace

    split = replace(split, entries=tuple(pick))
    a = run_split(None, split, backend="torch", overrides=SHORT)
    b = run_split(None, split, backend="torch", overrides=SHORT)
    assert [w["start_s"] for w in a["windows"]] == [scoring_window(EnvConfig(**SHORT), task_id.split("-")[1])[0]] * 2
    q = [e["quantity"] for e in a["episodes"]]
    assert q == [e["quantity"] for e in b["episodes"]] and q[0] > 0
    assert score_from_values(a["episodes"], b["episodes"])["score"] == 0.0
    free = a["episodes"][1]
    assert free["attack"] == "none" and free["mean_abs_offset"] == 0.0
    assert all(e["converged"] for e in a["episodes"])
