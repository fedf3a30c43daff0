"""A leaderboard cell resumes its own interrupted run, and only that (real feeder, tiny run)."""

import csv

import pytest
from algos._standin import crash_after_epoch

from derbench.errors import DerbenchError
from derbench.leaderboard import budget_config, train_and_evaluate

TINY = {"directions": 2, "top_directions": 1, "env.episode_s": 120, "eval_episodes": 2, "epochs": 3,
        "eval_every": 1, "checkpoint_every": 1}


def _cfg(**kw):
    return budget_config("ars", "oscillation", "small", overrides={**TINY, **kw})


@pytest.mark.slow  # ~25 s quiet; bitwise resume: tests/algos/test_trainer.py
def test_an_interrupted_cell_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    """(That a resumed run ends as an uninterrupted one does is tests/algos/test_trainer.py's.)"""
    crash_after_epoch(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        train_and_evaluate(_cfg(), out_dir=tmp_path / "cut")
    monkeypatch.undo()
    cut = tmp_path / "cut"
    assert (cut / "checkpoint.pt").is_file()  # of epoch 1
    initial = (cut / "initial.json").stat().st_mtime_ns
    # the budget fixes a cell's epochs: another count is another run
    with pytest.raises(DerbenchError, match="changed: epochs: 3 -> 4"):
        train_and_evaluate(_cfg(epochs=4), out_dir=cut)
    resumed = train_and_evaluate(_cfg(), out_dir=cut)
    assert (cut / "initial.json").stat().st_mtime_ns == initial  # not evaluated again
    assert resumed.curve_epochs == [0, 1, 2, 3] and resumed.epochs == 3
    with (cut / "metrics.csv").open() as fh:
        assert [row["epoch"] for row in csv.DictReader(fh)] == ["1", "2", "3"]  # epoch 2 once
    assert train_and_evaluate(_cfg(), out_dir=cut) == resumed  # the record is reused
