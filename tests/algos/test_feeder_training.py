"""Training on the real feeder env (derbench.make_env), kept tiny; the full epoch is marked slow."""

import pytest
import torch

from derbench.algos.checkpoint import load_policy
from derbench.algos.config import paper_config
from derbench.algos.run import make_trainer, train


def test_adam_ars_step_on_the_ieee37_feeder():
    """One Adam-ARS iteration with 2 directions x 2 decisions on the batched feeder env."""
    cfg = paper_config("adam-ars", "oscillation", directions=2, top_directions=1,
                       env={"episode_s": 60})  # 2 steps
    algo = make_trainer(cfg, _feeder_factory(cfg))
    assert tuple(algo.env.batch_size) == (4,)
    metrics = algo.step()
    assert torch.isfinite(torch.tensor(metrics["train/reward"])) and metrics["train/reward"] < 0
    assert metrics["time/env_steps"] == 4 * 2
    assert algo.policy.normalizer.count.item() == 8
    assert any(p.abs().sum() > 0 for p in algo.policy.net.parameters())  # it moved off zero


def _feeder_factory(cfg):
    from derbench.algos.run import feeder_env_factory

    return feeder_env_factory(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["adam-ars", "ppo"])
def test_two_epochs_on_ieee37(tmp_path, algo):
    cfg = paper_config(algo, "imbalance", epochs=2, eval_every=1, eval_episodes=2)
    last = train(cfg, out_dir=tmp_path, progress=False)
    assert last["epoch"] == 2 and "eval/vi_max" in last
    module, meta = load_policy(
        tmp_path / "policy.pt", expect_obs_dim=9, expect_task="imbalance", expect_feeder="ieee37"
    )
    assert meta["algo"] == algo
