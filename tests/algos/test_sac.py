"""SAC (derbench.algos.sac): TorchRL's pieces, bounded actions, a run folder, a bitwise resume."""

import csv
from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal
from torchrl.objectives import SACLoss, SoftUpdate

from derbench.algos.checkpoint import load_file, load_policy
from derbench.algos.config import paper_config
from derbench.algos.hooks import METRIC_COLUMNS
from derbench.algos.policies import to_module
from derbench.algos.run import train
from derbench.algos.sac import SAC, SACConfig, default_target_entropy
from derbench.cluster.connect import RaySettings
from derbench.errors import DerbenchError

from ._standin import LQREnv, make_lqr_env, steps

FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)
SMALL = dict(episodes_per_epoch=4, updates_per_epoch=4, batch_size=16, buffer_size=64, hidden=(16, 16))


def _cfg(**kw):
    return paper_config("sac", "imbalance", **{"epochs": 4, "env": steps(4), "eval_every": 2,
                                               "eval_episodes": 2, **SMALL, **kw})


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_built_from_torchrl_pieces_and_bounded_by_the_action_box():
    torch.manual_seed(0)
    sac = SAC(SACConfig(env=steps(4), **SMALL), LQREnv(batch_size=(4,), obs_dim=9, action_dim=3,
                                                       horizon=4, action_bound=0.1))
    assert isinstance(sac.loss, SACLoss) and isinstance(sac.target_updater, SoftUpdate)
    assert isinstance(sac.buffer, TensorDictReplayBuffer) and isinstance(sac.buffer.sampler, RandomSampler)
    assert sac.actor.module[-1].distribution_class is TanhNormal
    # TorchRL's -dim, moved to the [-0.1, 0.1] box: reachable, so alpha does not grow forever
    assert sac.loss.target_entropy.item() == pytest.approx(-3 + 3 * torch.log(torch.tensor(0.1)).item())
    assert default_target_entropy(-torch.ones(2), torch.ones(2)) == -2
    td = TensorDict({"observation": torch.randn(256, 9) * 5}, batch_size=[256])
    assert sac.actor(td.clone())["action"].abs().max() <= 0.1
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = sac.actor(td.clone())["action"]
    torch.testing.assert_close(to_module(sac.policy)(td.clone())["action"], det)
    torch.testing.assert_close(det, 0.1 * torch.tanh(sac.policy.net(td["observation"])))


def test_a_run_trains_logs_the_common_metrics_and_resumes_bitwise(tmp_path):
    full = train(_cfg(), out_dir=tmp_path / "full", env_factory=FACTORY, progress=False)
    rows = _rows(tmp_path / "full" / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert list(rows[0])[: len(METRIC_COLUMNS)] == list(METRIC_COLUMNS)
    assert {"loss/actor", "loss/qvalue", "loss/alpha", "train/alpha", "train/entropy"} <= set(rows[0])
    assert rows[0]["eval/reward"] == "" and rows[1]["eval/reward"] != ""
    assert float(rows[-1]["time/env_steps"]) == 4 * 4 * 4  # epochs x episodes x steps
    assert float(rows[-1]["train/alpha"]) != pytest.approx(0.1, abs=0)  # the temperature learns
    policy, meta = load_policy(tmp_path / "full" / "policy.pt", expect_obs_dim=9, expect_task="imbalance")
    assert meta["algo"] == "sac" and meta["epoch"] == 4

    train(_cfg(epochs=2), out_dir=tmp_path / "part", env_factory=FACTORY, progress=False)
    resumed = train(_cfg(), out_dir=tmp_path / "part", resume=True, env_factory=FACTORY, progress=False)
    assert resumed["train/reward"] == full["train/reward"] and resumed["loss/qvalue"] == full["loss/qvalue"]
    assert resumed["eval/reward"] == full["eval/reward"]
    a = load_file(tmp_path / "full" / "checkpoint.pt")["trainer"]
    b = load_file(tmp_path / "part" / "checkpoint.pt")["trainer"]
    for key in a["loss_module"]:  # networks, their targets, log alpha
        assert torch.equal(a["loss_module"][key], b["loss_module"][key]), key
    stored = a["replay_buffer"]["replay_buffer"]["_storage"]
    assert int(stored["_len"]) == 64  # the whole buffer: 4 epochs of 16 transitions
    policy_b, _ = load_policy(tmp_path / "part" / "policy.pt")
    sa, sb = policy.module.state_dict(), policy_b.module.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_ray_and_local_deploy_are_one_clear_line():
    from derbench.algos.run import make_trainer

    with pytest.raises(DerbenchError, match="sac trains in this process only; --ray is for adam-ars, ars, ppo"):
        make_trainer(_cfg(), FACTORY, RaySettings(workers=2))
    with pytest.raises(DerbenchError, match="deploy = 'local' trains with ARS"):
        _cfg(env={**steps(4), "deploy": "local"})
