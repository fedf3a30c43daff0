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


def _record(algo, task, seed, reward, vo, vi, curve):
    final = _metrics(reward, vo, vi)
    suites = {"share30": _metrics(reward, vo, vi), "generalisation": _metrics(reward, 0.5 * vo, vi)}
    return RunRecord(
        algo=algo, task=task, seed=seed, feeder="ieee37", config={}, curve_epochs=[0, 5, 10],
        curve_reward=curve, curve_wall_s=[0.0, 10.0, 20.0], epochs=10, train_wall_s=20.0,
        run_wall_s=30.0, env_steps=3840, final=final, initial=final, eval_seed=1000, out_dir="x",
        suites=suites,
    )


def test_summary_rows_markdown_and_csv(tmp_path):
    base = _metrics(-1000.0, 0.2, 0.02)
    base["suites"] = {"share30": _metrics(-1000.0, 0.2, 0.02), "generalisation": _metrics(-900.0, 0.2, 0.02)}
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
    # the generalisation suite: VO means 0.025 / 0.015 against 0.1 -> cuts 75 % / 85 %, mean 80 %
    assert math.isclose(ars["generalisation_vo_attack_mean_cut_pct"], 80.0)
    assert math.isclose(ars["generalisation_vo_attack_mean_cut_min_pct"], 75.0)
    assert rows[2]["converged_runs"] == 0 and math.isnan(rows[2]["epochs_to_95_mean"])
    # a run trained without curve evaluations (eval_every=0) has no curve and no convergence
    bare = _record("ars", "oscillation", 0, -600.0, 0.1, 0.02, [])
    bare.curve_epochs, bare.curve_wall_s = [], []
    (row,) = [r for r in summarize([bare], {}) if r["algorithm"] == "ars"]
    assert row["converged_runs"] == 0 and math.isnan(row["vo_attack_max_cut_pct"])

    md = format_markdown(rows, meta={"machine": "test box"})
    assert "**machine**: test box" in md
    assert "| oscillation | adam-ars (2 seeds) | -400.0 ± 100.0 | 0.080 ± 0.020 (60 %) |" in md
    lines = [line for line in md.splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in lines}) == 1  # every row has every column

    path = write_csv(rows, tmp_path / "lb.csv")
    with path.open() as fh:
        table = list(csv.DictReader(fh))
    assert table[1]["algorithm"] == "adam-ars" and float(table[1]["vo_attack_max_cut_pct"]) == 60.0
    assert table[2]["epochs_to_95_mean"] == ""


def test_budget_configs_keep_the_paper_hyperparameters():
    cfg = budget_config("adam-ars", "imbalance", "small", seed=2)
    assert (cfg.epochs, cfg.eval_every, cfg.seed) == (BUDGETS["small"].epochs["adam-ars"], 3, 2)
    assert (cfg.policy, cfg.step_size, cfg.noise, cfg.directions) == ("mlp", 5e-2, 3e-2, 16)
    ppo = budget_config("ppo", "oscillation", "paper", overrides=["update_epochs=4"])
    assert (ppo.epochs, ppo.update_epochs, ppo.gamma) == (300, 4, 0.5)
