"""The leaderboard's bookkeeping (convergence, summary rows, markdown, CSV) on made-up runs."""

import csv
import math

import pytest

from derbench.leaderboard import (
    BUDGETS,
    RunRecord,
    budget_config,
    convergence,
    format_markdown,
    summarize,
    write_csv,
)
from derbench.suites import MEMBERS


def test_convergence_is_95_percent_of_the_final_improvement():
    epochs, rewards, wall = [0, 3, 6, 9], [-140.0, -100.0, -88.0, -85.0], [0.0, 5.0, 10.0, 15.0]
    # threshold -140 + 0.95 * 55 = -87.75: first reached at epoch 9 (-88 falls short)
    assert convergence(epochs, rewards, wall) == (9, 15.0)
    assert convergence(epochs, rewards, wall, fraction=0.9) == (6, 10.0)
    assert convergence([0, 3], [-100.0, -120.0]) == (None, None)  # no improvement
    assert convergence([0], [-100.0]) == (None, None)
    with pytest.raises(ValueError):
        convergence([0, 1], [-1.0])


def _metrics(reward, vo, vi):
    return {"reward": reward, "vo_attack_max": vo, "vo_attack_mean": vo / 2,
            "vo_steady_max": vo / 2, "vo_steady_mean": vo / 4, "vi_attack_max": vi,
            "vi_attack_mean": vi / 2, "vi_steady_max": vi / 2, "vi_steady_mean": vi / 4}


def _gen(reward, vo, vi):
    """A generalisation suite entry: member k at VO k+1 times ``vo`` (VO means (k+1) vo / 2)."""
    return {"members": {m: _metrics(reward, (k + 1) * vo, vi) for k, m in enumerate(MEMBERS)}}


def _record(algo, task, seed, reward, vo, vi, curve):
    final = _metrics(reward, vo, vi)
    suites = {"share30": _metrics(reward, vo, vi), "fresh": _metrics(reward, 0.5 * vo, vi),
              "generalisation": _gen(reward, 0.5 * vo, vi)}
    return RunRecord(
        algo=algo, task=task, seed=seed, feeder="ieee37", config={}, curve_epochs=[0, 5, 10],
        curve_reward=curve, curve_wall_s=[0.0, 10.0, 20.0], epochs=10, train_wall_s=20.0,
        run_wall_s=30.0, env_steps=3840, final=final, initial=final, eval_seed=1000, out_dir="x",
        suites=suites,
    )


def test_summary_rows_markdown_and_csv(tmp_path):
    base = _metrics(-1000.0, 0.2, 0.02)
    base["suites"] = {"share30": _metrics(-1000.0, 0.2, 0.02), "fresh": _metrics(-900.0, 0.2, 0.02),
                      "generalisation": _gen(-900.0, 0.2, 0.02)}
    records = [
        _record("adam-ars", "oscillation", 0, -300.0, 0.1, 0.02, [-1000.0, -400.0, -300.0]),
        _record("adam-ars", "oscillation", 1, -500.0, 0.06, 0.02, [-1000.0, -990.0, -980.0]),
        _record("ppo", "oscillation", 0, -900.0, 0.2, 0.02, [-800.0, -900.0, -950.0]),
    ]
    rows = summarize(records, {"oscillation": base})
    assert [r["algorithm"] for r in rows] == ["no defense", "adam-ars", "ppo"]
    ars = rows[1]
    assert ars["seeds"] == 2 and ars["reward_mean"] == -400.0 and ars["reward_std"] == 100.0
    assert math.isclose(ars["vo_attack_max_mean"], 0.08)
    assert math.isclose(ars["vo_attack_max_cut_pct"], 60.0)  # 1 - 0.08 / 0.2
    assert ars["epochs_to_95_mean"] == 10.0 and ars["wall_to_95_s_mean"] == 20.0
    # the fresh suite: VO means 0.025 / 0.015 against 0.1 -> cuts 75 % / 85 %, mean 80 %
    assert math.isclose(ars["fresh_vo_attack_mean_cut_pct"], 80.0)
    assert math.isclose(ars["fresh_vo_attack_mean_cut_min_pct"], 75.0)
    # in distribution: per seed VO means 0.05 / 0.03 against 0.1 -> cuts 50 / 70 %
    assert math.isclose(ars["in_dist_cut_pct_mean"], 60.0) and math.isclose(ars["in_dist_cut_pct_std"], 10.0)
    # the generalisation suite: every member at (k+1) * 0.05 / 0.03 against (k+1) * 0.2 -> 75 / 85 %
    assert math.isclose(ars["gen_score_pct_mean"], 80.0) and math.isclose(ars["gen_score_pct_std"], 5.0)
    assert ars["gen_seeds"] == 2 and all(math.isclose(ars[f"gen_{m}_cut_pct_mean"], 80.0) for m in MEMBERS)
    assert rows[0]["gen_score_pct_mean"] == 0.0  # no defense against itself
    assert rows[2]["converged_runs"] == 0 and math.isnan(rows[2]["epochs_to_95_mean"])
    # a run trained without curve evaluations (eval_every=0) has no curve and no convergence
    bare = _record("ars", "oscillation", 0, -600.0, 0.1, 0.02, [])
    bare.curve_epochs, bare.curve_wall_s = [], []
    (row,) = [r for r in summarize([bare], {}) if r["algorithm"] == "ars"]
    assert row["converged_runs"] == 0 and math.isnan(row["vo_attack_max_cut_pct"])

    md = format_markdown(rows, meta={"machine": "test box"})
    assert "**machine**: test box" in md
    assert "| oscillation | adam-ars (2 seeds) | -400.0 ± 100.0 | 60.0 ± 10.0 | 80.0 ± 5.0 | 0.080 ± 0.020 (60 %) |" in md
    assert "| in-distribution cut % | generalisation suite cut % |" in md
    lines = [line for line in md.splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in lines}) == 1  # every row has every column

    path = write_csv(rows, tmp_path / "lb.csv")
    with path.open() as fh:
        table = list(csv.DictReader(fh))
    assert table[1]["algorithm"] == "adam-ars" and float(table[1]["vo_attack_max_cut_pct"]) == 60.0
    assert table[2]["epochs_to_95_mean"] == ""
    assert float(table[1]["in_dist_cut_pct_mean"]) == 60.0 and float(table[1]["gen_score_pct_mean"]) == 80.0
    assert float(table[1]["gen_feeders_cut_pct_mean"]) == 80.0


def test_a_record_before_the_suite_shows_n_a_and_its_old_generalisation_as_fresh(tmp_path):
    """Version-3 records hold the 'fresh' suite under 'generalisation' (one summary) and no
    generalisation suite: the table never reads that as the new suite's score."""
    base = _metrics(-1000.0, 0.2, 0.02)
    base["suites"] = {"share30": _metrics(-1000.0, 0.2, 0.02), "fresh": _metrics(-900.0, 0.2, 0.02),
                      "generalisation": _gen(-900.0, 0.2, 0.02)}
    old = _record("adam-ars", "oscillation", 0, -300.0, 0.1, 0.02, [-1000.0, -400.0, -300.0])
    old.version = 3
    old.suites = {"share30": old.suites["share30"], "generalisation": _metrics(-300.0, 0.05, 0.02)}
    new = _record("adam-ars", "oscillation", 1, -500.0, 0.06, 0.02, [-1000.0, -990.0, -980.0])
    (row,) = [r for r in summarize([old], {"oscillation": base}) if r["algorithm"] == "adam-ars"]
    assert math.isnan(row["gen_score_pct_mean"]) and row["gen_seeds"] == 0
    assert math.isclose(row["fresh_vo_attack_mean_cut_pct"], 75.0)  # 0.025 against 0.1
    assert math.isclose(row["in_dist_cut_pct_mean"], 50.0)
    md = format_markdown([row])
    assert "| 50.0 | n/a |" in md
    # with one new record beside it: the score is that seed's, marked as 1 of 2 seeds
    (row,) = [r for r in summarize([old, new], {"oscillation": base}) if r["algorithm"] == "adam-ars"]
    assert row["gen_seeds"] == 1 and math.isclose(row["gen_score_pct_mean"], 85.0)
    assert "85.0 (1/2 seeds)" in format_markdown([row])


def test_budget_configs_keep_the_paper_hyperparameters():
    cfg = budget_config("adam-ars", "imbalance", "small", seed=2)
    assert (cfg.epochs, cfg.eval_every, cfg.seed) == (BUDGETS["small"].epochs_of("adam-ars"), 3, 2)
    assert (cfg.policy, cfg.step_size, cfg.noise, cfg.directions) == ("mlp", 5e-2, 3e-2, 16)
    ppo = budget_config("ppo", "oscillation", "paper", overrides=["update_epochs=4"])
    assert (ppo.epochs, ppo.update_epochs, ppo.gamma) == (300, 4, 0.5)
    # IEEE 8500's budget: fewer epochs, the same hyperparameters
    tiny = budget_config("ars", "imbalance", "tiny", feeder="ieee8500", overrides=["env.regulator=fixed"])
    assert (tiny.epochs, tiny.eval_every, tiny.directions, tiny.feeder) == (5, 5, 16, "ieee8500")
    assert budget_config("sac", "oscillation", "tiny").epochs == 10


def test_a_record_before_the_suite_is_never_reused_as_a_finished_cell(tmp_path):
    """RECORD_VERSION 4 (issue 13): a version-3 record of the very same config lacks the
    generalisation suite, so the leaderboard refuses it instead of showing it as finished."""
    import json

    from derbench.algos.config import to_dict
    from derbench.errors import DerbenchError
    from derbench.leaderboard import RECORD_VERSION
    from derbench.leaderboard.records import reusable_record

    assert RECORD_VERSION == 4
    cfg = budget_config("adam-ars", "oscillation", "small")
    rec = _record("adam-ars", "oscillation", 0, -300.0, 0.1, 0.02, [-1000.0, -400.0, -300.0])
    rec.config = to_dict(cfg)
    path = tmp_path / "record.json"
    path.write_text(json.dumps(rec.to_json()))
    assert reusable_record(path, cfg, 1000) is not None  # this version: reused
    path.write_text(json.dumps({**rec.to_json(), "version": 3}))
    with pytest.raises(DerbenchError, match="older model"):
        reusable_record(path, cfg, 1000)
    assert reusable_record(path, cfg, 1000, force=True) is None  # --force retrains it
