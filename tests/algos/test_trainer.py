import csv
from functools import partial

import pytest
import torch
from torchrl.record.loggers import Logger
from torchrl.trainers import Trainer as TorchRLTrainer

from derbench.algos.checkpoint import load_file, load_policy
from derbench.algos.config import apply_overrides, paper_config
from derbench.algos.hooks import METRIC_COLUMNS
from derbench.algos.run import train
from derbench.algos.trainer import EpochTrainer

from ._standin import LQREnv, crash_after_epoch, make_lqr_env, steps, trainer_on

# The feeder env's layout (obs 9, 3 actions in [-0.1, 0.1]) on a tiny LQR: 4-step episodes.
FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)


def _cfg(algo, **kw):
    base = dict(epochs=6, env=steps(4), eval_every=2, eval_episodes=4)
    if algo == "ppo":
        base.update(update_epochs=2, minibatch_size=16)
    base.update(kw)
    return paper_config(algo, "imbalance", **base)


class RecordingLogger(Logger):
    def __init__(self):
        super().__init__(exp_name="rec", log_dir=None)
        self.records = []

    def _create_experiment(self):
        return None

    def log_scalar(self, name, value, step=None):
        self.records.append((name, value, step))

    def log_video(self, *a, **k):
        pass

    def log_hparams(self, *a, **k):
        pass

    def log_histogram(self, *a, **k):
        pass

    def __repr__(self):
        return "RecordingLogger()"


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _same_policy(a, b):
    sa, sb = a.module.state_dict(), b.module.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


class TestTrainerLoop:
    def test_an_epoch_is_one_batch_of_torchrl_trainer_with_hooks_in_stage_order(self):
        trainer = trainer_on(LQREnv(batch_size=(8,), horizon=4), "ars", directions=4,
                             env=steps(4), epochs=3)
        assert isinstance(trainer, TorchRLTrainer)
        calls = []
        trainer.register_op("setup", lambda: calls.append("setup"))
        trainer.register_op("batch_process", lambda b: calls.append(f"batch{trainer.epoch}"))
        trainer.register_op("pre_steps_log", lambda b: calls.append(
            f"train{trainer.metrics['epoch']}"))
        trainer.register_op("post_steps_log", lambda b: calls.append(
            f"log{trainer.epoch}:{trainer.metrics['time/env_steps']:g}"))
        trainer.register_op("shutdown", lambda: calls.append("shutdown"))
        last = trainer.train()
        assert calls == ["setup", "batch1", "train1", "log1:32", "batch2", "train2", "log2:64",
                         "batch3", "train3", "log3:96", "shutdown"]
        assert last["epoch"] == 3 and last["time/epoch_s"] >= 0
        assert {"train/reward", "train/reward_max", "train/sigma_r", "train/grad_norm"} <= set(last)
        assert trainer.train() == last  # nothing left to do

    def test_torchrl_hooks_plug_in_as_they_are(self):
        """TorchRL's own LogScalar hook logs the batch reward through the trainer's logger."""
        from torchrl.trainers import LogScalar

        trainer = trainer_on(LQREnv(batch_size=(4,), horizon=4), "ppo", episodes_per_epoch=4,
                             env=steps(4), update_epochs=1, minibatch_size=8, epochs=2)
        trainer.logger = RecordingLogger()
        trainer._log_interval = 0
        LogScalar(key=("next", "reward"), logname="r_training").register(trainer)
        trainer.train()
        logged = [v for name, v, _ in trainer.logger.records if name == "r_training"]
        assert len(logged) == 2 and all(v < 0 for v in logged)

    def test_bad_epochs(self):
        with pytest.raises(ValueError, match="epochs must be positive"):
            EpochTrainer(name="ars", collector=None, loss_module=None, optimizer=None,
                         policy=None, env=None, epochs=0)


class TestTrainRuns:
    @pytest.mark.parametrize("algo", ["adam-ars", "ars", "ppo"])
    def test_run_folder_and_metrics(self, tmp_path, algo):
        logger = RecordingLogger()
        last = train(
            _cfg(algo), out_dir=tmp_path, env_factory=FACTORY, logger=logger, progress=False
        )
        for name in ("policy.pt", "metrics.csv", "config.toml", "checkpoint.pt"):
            assert (tmp_path / name).is_file()
        rows = _rows(tmp_path / "metrics.csv")
        assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4, 5, 6]
        assert list(rows[0])[: len(METRIC_COLUMNS)] == list(METRIC_COLUMNS)
        assert rows[0]["eval/reward"] == "" and rows[1]["eval/reward"] != ""  # eval every 2 epochs
        assert float(rows[1]["eval/vo_max"]) > 0 and float(rows[1]["eval/vi_max"]) > 0
        names = {name for name, _, _ in logger.records}
        assert {
            "train/reward",
            "eval/reward",
            "eval/vo_max",
            "eval/vi_max",
            "time/epoch_s",
            "time/env_steps",
        } <= names
        assert last["time/env_steps"] == float(rows[-1]["time/env_steps"]) > 0
        module, meta = load_policy(
            tmp_path / "policy.pt", expect_obs_dim=9, expect_task="imbalance"
        )
        assert meta["algo"] == algo and meta["epoch"] == 6 and meta["config"]["epochs"] == 6

    def test_default_logger_is_torchrl_csv(self, tmp_path):
        train(_cfg("ars", epochs=2), out_dir=tmp_path, env_factory=FACTORY, progress=False)
        assert (tmp_path / "logs" / "scalars" / "train" / "reward.csv").is_file()

    @pytest.mark.parametrize("algo", ["adam-ars", "ppo"])
    def test_resume_equals_an_uninterrupted_run(self, tmp_path, algo):
        full = train(_cfg(algo), out_dir=tmp_path / "full", env_factory=FACTORY, progress=False)
        train(_cfg(algo, epochs=3), out_dir=tmp_path / "part", env_factory=FACTORY, progress=False)
        resumed = train(
            _cfg(algo), out_dir=tmp_path / "part", resume=True, env_factory=FACTORY, progress=False
        )
        assert resumed["train/reward"] == full["train/reward"]
        assert resumed["eval/reward"] == full["eval/reward"]
        a, _ = load_policy(tmp_path / "full" / "policy.pt")
        b, _ = load_policy(tmp_path / "part" / "policy.pt")
        assert _same_policy(a, b)
        ca = load_file(tmp_path / "full" / "checkpoint.pt")["trainer"]["optimizer"]["state"]
        cb = load_file(tmp_path / "part" / "checkpoint.pt")["trainer"]["optimizer"]["state"]
        assert all(
            torch.equal(ca[k][s], cb[k][s]) for k in ca for s in ca[k] if torch.is_tensor(ca[k][s])
        )

    def test_resume_after_a_crash_between_checkpoints(self, tmp_path, monkeypatch):
        cfg = _cfg("adam-ars", checkpoint_every=2, epochs=7)
        full = train(cfg, out_dir=tmp_path / "full", env_factory=FACTORY, progress=False)

        crash_after_epoch(monkeypatch, 5)  # killed after epoch 5 was logged, before its checkpoint
        with pytest.raises(KeyboardInterrupt):
            train(cfg, out_dir=tmp_path / "crash", env_factory=FACTORY, progress=False)
        monkeypatch.undo()
        assert load_file(tmp_path / "crash" / "checkpoint.pt")["epoch"] == 4
        resumed = train(
            cfg, out_dir=tmp_path / "crash", resume=True, env_factory=FACTORY, progress=False
        )
        assert resumed["train/reward"] == full["train/reward"]
        a, _ = load_policy(tmp_path / "full" / "policy.pt")
        b, _ = load_policy(tmp_path / "crash" / "policy.pt")
        assert _same_policy(a, b)
        rows = _rows(tmp_path / "crash" / "metrics.csv")
        assert [int(r["epoch"]) for r in rows] == list(range(1, 8))  # epoch 5 once, not twice
        assert [r["train/reward"] for r in rows] == [
            r["train/reward"] for r in _rows(tmp_path / "full" / "metrics.csv")
        ]

    def test_run_folder_guards(self, tmp_path):
        train(_cfg("ars", epochs=2), out_dir=tmp_path, env_factory=FACTORY, progress=False)
        with pytest.raises(ValueError, match="already holds a run"):
            train(_cfg("ars", epochs=2), out_dir=tmp_path, env_factory=FACTORY, progress=False)
        with pytest.raises(ValueError, match="only epochs may change.*noise"):
            train(
                apply_overrides(_cfg("ars", epochs=3), {"noise": 0.5}),
                out_dir=tmp_path,
                resume=True,
                env_factory=FACTORY,
                progress=False,
            )
        with pytest.raises(FileNotFoundError, match="cannot resume"):
            train(
                _cfg("ars"),
                out_dir=tmp_path / "nothing",
                resume=True,
                env_factory=FACTORY,
                progress=False,
            )
        assert (
            train(
                _cfg("ars", epochs=2),
                out_dir=tmp_path,
                resume=True,
                env_factory=FACTORY,
                progress=False,
            )
            == {}
        )
