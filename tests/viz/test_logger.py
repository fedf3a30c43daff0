"""RerunLogger: a TorchRL Logger whose scalars land in an .rrd (and a viewer)."""

import csv

import numpy as np
import pytest
import torch
from torchrl.record.loggers import Logger

from derbench.viz.logger import RerunLogger
from derbench.viz.readback import read_rrd


def test_is_a_torchrl_logger_and_logs_every_kind(tmp_path):
    logger = RerunLogger(exp_name="run", log_dir=tmp_path)
    assert isinstance(logger, Logger)
    for step, v in enumerate([-3.0, -2.0, -1.5], start=1):
        logger.log_scalar("train/reward", v, step=step)
    logger.log_scalar("time/epoch_s", torch.tensor(0.25), step=1)
    logger.log_metrics({"eval/reward": torch.tensor(-1.0), "eval/vi_max": 0.01}, step=3)
    logger.log_hparams({"algo": "adam-ars", "lr": 0.05})
    logger.log_histogram("weights", torch.arange(10.0), step=2)
    logger.log_video("rollout", torch.zeros(2, 3, 4, 5, dtype=torch.uint8), step=1)
    logger.log_str("note", "hello", step=1)
    assert "run.rrd" in repr(logger)
    logger.shutdown()
    ents = read_rrd(tmp_path / "run.rrd")
    t = ents["/run/train/reward"]
    np.testing.assert_array_equal(t.times["epoch"], [1, 2, 3])
    np.testing.assert_allclose(np.asarray(t.rows["Scalars:scalars"])[:, 0], [-3.0, -2.0, -1.5])
    assert "wall_time" in t.times
    assert ents["/run/eval/reward"].rows["Scalars:scalars"] == [[-1.0]]
    assert ents["/run/time/epoch_s"].rows["Scalars:scalars"] == [[0.25]]
    assert "adam-ars" in ents["/run/hparams"].static["TextDocument:text"][0]
    assert "/run/weights" in ents and "/run/rollout" in ents and "/run/note" in ents


def test_connect_to_nothing_keeps_the_file(tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    logger = RerunLogger(log_dir=tmp_path, connect=f"127.0.0.1:{port}")
    logger.log_scalar("train/reward", 1.0, step=1)
    logger.shutdown()
    assert "nothing is listening" in capsys.readouterr().err
    assert read_rrd(tmp_path / "train_run.rrd")["/train_run/train/reward"].rows["Scalars:scalars"] == [[1.0]]


def test_receives_the_scalars_of_a_short_training_run(tmp_path):
    """Two Adam-ARS epochs on ieee37 (tiny: 2 directions, 2 decisions of 30 s, short episodes)."""
    run_mod = pytest.importorskip("derbench.algos.run")
    from derbench.algos.config import paper_config
    from derbench.envs import make_env

    cfg = paper_config("adam-ars", "imbalance", epochs=2, directions=2, top_directions=1, env={"episode_s": 60},
                       eval_every=1, eval_episodes=1)

    def factory(batch_size, *, seed, scenarios=None):
        kw = {"scenarios": scenarios} if scenarios else {}
        return make_env(feeder="ieee37", task="imbalance", batch_size=batch_size, seed=seed,
                        episode_s=60, warmup_s=10, **kw)

    logger = RerunLogger(exp_name="train_run", log_dir=tmp_path)
    run_mod.train(cfg, out_dir=tmp_path, env_factory=factory, logger=logger, progress=False)
    logger.shutdown()
    with (tmp_path / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    ents = read_rrd(tmp_path / "train_run.rrd")
    for name in ("train/reward", "eval/reward", "eval/vo_max", "eval/vi_max", "time/epoch_s", "time/env_steps"):
        ent = ents[f"/train_run/{name}"]
        np.testing.assert_array_equal(ent.times["epoch"], [1, 2])
        np.testing.assert_allclose(np.asarray(ent.rows["Scalars:scalars"])[:, 0],
                                   [float(r[name]) for r in rows], rtol=1e-6)
