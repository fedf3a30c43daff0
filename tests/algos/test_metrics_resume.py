"""``metrics.csv`` is checked against the checkpoint on resume and rebuilt where it differs
(issue 26): a resumed run ends with the uninterrupted run's file, wall time excepted."""

import csv
import shutil
from functools import partial

import pytest

from derbench.algos.checkpoint import load_checkpoint
from derbench.algos.config import paper_config
from derbench.algos.metricsfile import metrics_state
from derbench.algos.run import train

from ._standin import crash_after_epoch, make_lqr_env

FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)
EPOCHS = 8
WALL = ("time/epoch_s",)


def _cfg(**kw):
    return paper_config("ars", "imbalance", **{"epochs": EPOCHS, "env": {"episode_s": 120}, "eval_every": 1, **kw})


def _rows(path):
    """The file's rows without the wall-time columns."""
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k not in WALL} for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run, and the same run killed after epoch 7 was checkpointed."""
    base = tmp_path_factory.mktemp("metrics")
    train(_cfg(), out_dir=base / "full", env_factory=FACTORY, progress=False)
    train(_cfg(epochs=7), out_dir=base / "cut", env_factory=FACTORY, progress=False)
    return base / "full", base / "cut"


def test_the_checkpoint_carries_the_rows_as_the_file_holds_them(runs):
    full, _ = runs
    columns, rows = metrics_state(load_checkpoint(full / "checkpoint.pt"))
    with (full / "metrics.csv").open(newline="") as f:
        assert [columns, *rows] == list(csv.reader(f))
    assert [r[0] for r in rows] == [str(e) for e in range(1, EPOCHS + 1)]


def _cut_mid_row(text):
    return text[: len(text) - 9]


def _epochs_1_2_7(text):
    lines = text.splitlines(keepends=True)
    return "".join(lines[:3] + lines[7:8])


def _abc(text):
    lines = text.splitlines(keepends=True)
    cells = lines[4].split(",")
    cells[1] = "abc"  # train/reward of epoch 4
    return "".join(lines[:4] + [",".join(cells)] + lines[5:])


@pytest.mark.parametrize("damage, said", [
    (_cut_mid_row, "it is cut at byte"),
    (_epochs_1_2_7, "holds epochs 1, 2, 7"),
    (lambda text: "\n\n\n\n", "empty (4 bytes, no header)"),
    (lambda text: "", "empty (0 bytes"),
    (_abc, "train/reward is 'abc', not a number"),
    (lambda text: text.replace(text.splitlines()[3].split(",")[1], "-1.0"), "epoch 3: train/reward is -1.0"),
])
def test_a_damaged_metrics_file_is_rebuilt_on_resume(runs, tmp_path, capsys, damage, said):
    full, cut = runs
    run = tmp_path / "run"
    shutil.copytree(cut, run)
    path = run / "metrics.csv"
    text = path.read_bytes().decode()  # (its lines end in \r\n, as csv writes them)
    path.write_bytes(damage(text).encode())
    train(_cfg(), out_dir=run, resume=True, env_factory=FACTORY, progress=False)
    err = capsys.readouterr().err
    assert said in err and "rebuilt it from the checkpoint's 7 row(s)" in err
    assert _rows(path) == _rows(full / "metrics.csv")
    assert path.read_bytes().decode().startswith(text)  # wall times too: the checkpoint's


def test_rows_past_the_checkpoint_are_dropped_without_a_word(runs, tmp_path, capsys):
    full, cut = runs
    run = tmp_path / "run"
    shutil.copytree(cut, run)
    with (run / "metrics.csv").open("a", newline="") as f:  # a later epoch's row, its checkpoint never written
        f.write(",".join(["8"] + ["0.5"] * (len(_rows(full / "metrics.csv")[0]))) + "\r\n")
    train(_cfg(), out_dir=run, resume=True, env_factory=FACTORY, progress=False)
    assert "rebuilt" not in capsys.readouterr().err
    assert _rows(run / "metrics.csv") == _rows(full / "metrics.csv")


def test_a_finished_run_resumed_again_rebuilds_its_metrics(runs, tmp_path, capsys):
    full, _ = runs
    run = tmp_path / "run"
    shutil.copytree(full, run)
    (run / "metrics.csv").write_bytes(_epochs_1_2_7((run / "metrics.csv").read_bytes().decode()).encode())
    assert train(_cfg(), out_dir=run, resume=True, env_factory=FACTORY, progress=False) == {}
    assert "holds epochs 1, 2, 7" in capsys.readouterr().err
    assert (run / "metrics.csv").read_bytes() == (full / "metrics.csv").read_bytes()


def test_a_kill_between_the_metrics_row_and_its_checkpoint_resumes(runs, tmp_path, monkeypatch):
    """The race of issue 26, made deterministic: killed after epoch 3's row was written and
    before its checkpoint (the checkpoint is epoch 2's); ``--resume`` drops the row, trains
    epoch 3 again and ends with the uninterrupted run's files."""
    full, _ = runs
    run = tmp_path / "run"
    crash_after_epoch(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(), out_dir=run, env_factory=FACTORY, progress=False)
    monkeypatch.undo()
    assert [r["epoch"] for r in _rows(run / "metrics.csv")] == ["1", "2", "3"]
    assert load_checkpoint(run / "checkpoint.pt")["epoch"] == 2
    train(_cfg(), out_dir=run, resume=True, env_factory=FACTORY, progress=False)
    assert _rows(run / "metrics.csv") == _rows(full / "metrics.csv")
    assert (run / "policy.pt").read_bytes() == (full / "policy.pt").read_bytes()
