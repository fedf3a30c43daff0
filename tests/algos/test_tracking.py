"""``derbench train --logger tensorboard | mlflow | wandb``: the metrics.csv names, one step per
epoch, and a resumed run that continues the step count without repeating a step (also after
a stop between an epoch's log and its checkpoint)."""

import csv
import importlib.util
import shutil
from functools import partial

import pytest

from derbench.algos import run as train_module
from derbench.algos import tracking
from derbench.cli import main

from ._standin import make_lqr_env

SMALL = ["--set", "env.episode_s=90", "--set", "eval_episodes=2", "--set", "eval_every=1",
         "--set", "directions=2", "--set", "top_directions=1", "--no-progress"]


@pytest.fixture(autouse=True)
def standin_feeder(monkeypatch):
    factory = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
    monkeypatch.setattr(train_module, "feeder_env_factory", lambda cfg, device="cpu": factory)


def _csv(path):
    with open(path, newline="") as f:
        return {int(r["epoch"]): r for r in csv.DictReader(f)}


def _train_stop_resume(out, logger):
    """2 epochs; resume to 3; then as if it stopped after epoch 3's log, before its checkpoint
    (the epoch-2 checkpoint back in place), resume again: epoch 3 is trained twice."""
    base = ["train", "--algo", "adam-ars", "--task", "imbalance", "--seed", "1", "--out", str(out),
            "--logger", logger]
    assert main(base + ["--epochs", "2"] + SMALL) == 0
    shutil.copy(out / "checkpoint.pt", out.parent / "epoch2.pt")
    resume = ["train", "--resume", str(out), "--epochs", "3", "--logger", logger, "--no-progress"]
    assert main(resume) == 0
    shutil.copy(out.parent / "epoch2.pt", out / "checkpoint.pt")
    assert main(resume) == 0
    return _csv(out / "metrics.csv")


def _tensorboard_scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), purge_orphaned_data=True)
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="the tensorboard extra")
def test_tensorboard_resumes_without_repeating_a_step(tmp_path, capsys):
    rows = _train_stop_resume(tmp_path / "run", "tensorboard")
    assert "recorded in" in capsys.readouterr().out
    scalars = _tensorboard_scalars(tmp_path / "run" / "tensorboard")
    assert {"train/reward", "eval/reward", "time/env_steps"} <= set(scalars)  # metrics.csv's names
    for tag in ("train/reward", "eval/reward", "time/env_steps"):
        steps = [s for s, _ in scalars[tag]]
        assert steps == [1, 2, 3], (tag, steps)  # the stale epoch 3 purged, the new one kept
        for step, value in scalars[tag]:
            assert value == pytest.approx(float(rows[step][tag]), rel=1e-6)


@pytest.mark.skipif(importlib.util.find_spec("mlflow") is None, reason="the mlflow extra")
@pytest.mark.slow  # mlflow's import and SQLite migrations: ~20 s
def test_mlflow_resumes_one_run_without_repeating_a_step(tmp_path):
    import mlflow

    out = tmp_path / "run"
    rows = _train_stop_resume(out, "mlflow")
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{out / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("derbench").experiment_id])
    assert len(runs) == 1  # the resumes continued the same run
    history = client.get_metric_history(runs[0].info.run_id, "train/reward")
    assert sorted(m.step for m in history) == [1, 2, 3]
    for m in history[:2]:
        assert m.value == pytest.approx(float(rows[m.step]["train/reward"]), rel=1e-6)


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="the wandb extra")
def test_wandb_offline_resumes_its_run_without_repeating_a_step(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    logged = []
    real = tracking.WandbLogger.log_scalar
    monkeypatch.setattr(tracking.WandbLogger, "log_scalar",
                        lambda self, name, value, step=None, **kw: (logged.append((name, step, self.id)),
                                                                     real(self, name, value, step=step, **kw)))
    _train_stop_resume(tmp_path / "run", "wandb")
    steps = [s for name, s, _ in logged if name == "train/reward"]
    assert steps == [1, 2, 3]  # epoch 3's second training is not sent again
    assert len({run_id for *_, run_id in logged}) == 1  # one W&B run id throughout
    assert list((tmp_path / "run" / "wandb").glob("offline-run-*"))


def test_a_missing_extra_is_one_line_naming_it(tmp_path, monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mlflow" else real(name, *a))
    out = tmp_path / "run"
    code = main(["train", "--algo", "ars", "--task", "imbalance", "--epochs", "1", "--out", str(out),
                 "--logger", "mlflow"] + SMALL)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "pip install 'derbench[mlflow]'" in err
    assert not out.exists()  # refused before the folder was made
