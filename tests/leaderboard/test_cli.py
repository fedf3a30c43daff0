"""``derbench leaderboard`` end to end with a tiny budget (real feeder, a few seconds)."""

import csv
import json

import pytest

from derbench.cli import main

TINY = ["--tasks", "oscillation", "--algos", "adam-ars", "--seeds", "1", "--epochs", "2",
        "--set", "directions=2", "--set", "top_directions=1", "--set", "env.episode_s=120",
        "--set", "eval_episodes=2"]


@pytest.mark.slow  # ~100 s: 94 s of it the suites on OpenDSS; the protocol board: tests/protocol/test_board.py
def test_leaderboard_command_writes_the_tables_and_reuses_finished_runs(tmp_path, capsys):
    out = tmp_path / "lb"
    assert main(["leaderboard", *TINY, "--out", str(out)]) == 0
    md = (out / "leaderboard.md").read_text()
    assert "| oscillation | no defense |" in md and "| oscillation | adam-ars |" in md
    assert "load average" in md and "machine" in md
    with (out / "leaderboard.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["algorithm"] for r in rows] == ["no defense", "adam-ars"]
    # strict JSON: values that do not exist (no convergence epoch at 2 epochs...) are null
    def refuse(name):
        raise AssertionError(f"leaderboard.json holds {name}")
    json.loads((out / "leaderboard.json").read_text(), parse_constant=refuse)
    assert rows[1]["epochs"] == "2" and int(rows[1]["env_steps"]) == 2 * 4 * 4
    run = out / "runs" / "adam-ars_oscillation_s0"
    for name in ("config.toml", "metrics.csv", "policy.pt", "record.json", "initial.json"):
        assert (run / name).is_file(), name
    first = (out / "runs.csv").read_text()
    capsys.readouterr()

    # a second call reuses the finished run: the same numbers, no training
    mtime = (run / "policy.pt").stat().st_mtime_ns
    assert main(["leaderboard", *TINY, "--out", str(out)]) == 0
    assert (run / "policy.pt").stat().st_mtime_ns == mtime
    assert (out / "runs.csv").read_text().splitlines()[1].split(",")[:4] == first.splitlines()[1].split(",")[:4]

    # a changed config may not silently reuse (or overwrite) the folder
    assert main(["leaderboard", *TINY[:-2], "--set", "eval_episodes=3", "--out", str(out)]) == 2
    assert "different run" in capsys.readouterr().err


@pytest.mark.parametrize("args, match", [(["--seeds", "0"], "--seeds"), (["--epochs", "0"], "--epochs")])
def test_leaderboard_command_rejects_bad_options(tmp_path, capsys, args, match):
    with pytest.raises(SystemExit) as stop:  # (refused by the parser: derbench.limits' ranges)
        main(["leaderboard", *args, "--out", str(tmp_path)])
    assert stop.value.code == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "leaderboard.md").exists()


@pytest.mark.slow  # ~60 s quiet
def test_leaderboard_trains_the_named_derbench_configuration(tmp_path):
    """``--preset derbench`` applies derbench/configs/derbench.toml on top of the paper's values
    (imbalance, Adam-ARS: two scenarios shared by all directions, tanh squash)."""
    tiny = [a if a != "oscillation" else "imbalance" for a in TINY]
    out = tmp_path / "lb"
    assert main(["leaderboard", *tiny, "--preset", "derbench", "--out", str(out)]) == 0
    config = (out / "runs" / "adam-ars_imbalance_s0" / "config.toml").read_text()
    assert "shared_scenarios = true" in config and "scenarios_per_direction = 2" in config
    assert 'squash = "tanh"' in config and "step_size = 0.05" in config  # the paper's alpha stays
    assert "**configuration**: derbench" in (out / "leaderboard.md").read_text()
