import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from derbench.algos.policies import to_module
from derbench.algos.ppo import PPO
from derbench.rollout import evaluate_policy

from ._standin import ContextBanditEnv, LQREnv, steps, trainer_on


def _ppo(**kw):
    torch.manual_seed(0)
    env = LQREnv(batch_size=(8,), obs_dim=9, action_dim=3, horizon=6, action_bound=0.1)
    base = dict(env=env, episode_steps=6, update_epochs=2, minibatch_size=16)
    base.update(kw)
    return PPO(**base)


class TestPPO:
    def test_built_from_torchrl_pieces_with_the_paper_values(self):
        ppo = _ppo()
        assert isinstance(ppo.actor, ProbabilisticActor) and isinstance(ppo.critic, ValueOperator)
        assert isinstance(ppo.loss, ClipPPOLoss) and isinstance(ppo.advantage, GAE)
        assert ppo.actor.module[-1].distribution_class is TanhNormal
        assert ppo.loss.clip_epsilon.item() == pytest.approx(0.1)
        assert ppo.advantage.gamma.item() == pytest.approx(
            0.5
        ) and ppo.advantage.lmbda.item() == pytest.approx(0.95)
        assert ppo.optimizer.param_groups[0]["lr"] == 1e-3
        assert [tuple(p.shape) for p in ppo.policy.net.parameters()] == [
            (16, 9),
            (16,),
            (16, 16),
            (16,),
            (3, 16),
            (3,),
        ]
        assert ppo.frames_per_batch == 8 * 6

    def test_stochastic_actions_stay_in_bounds_and_deterministic_is_tanh_of_loc(self):
        ppo = _ppo()
        td = TensorDict({"observation": torch.randn(64, 9) * 5}, batch_size=[64])
        sampled = ppo.actor(td.clone())
        assert sampled["action"].abs().max() <= 0.1 and "action_log_prob" in sampled.keys()
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            det = ppo.actor(td.clone())["action"]
        torch.testing.assert_close(to_module(ppo.policy)(td.clone())["action"], det)
        torch.testing.assert_close(det, 0.1 * torch.tanh(ppo.policy.net(td["observation"])))

    def test_tiny_training_runs_and_improves(self):
        torch.manual_seed(0)
        kw = dict(
            offset=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0)
        )  # -||a - W z||^2, one-step episodes
        ppo = trainer_on(
            ContextBanditEnv(batch_size=(64,), **kw),
            "ppo",
            episodes_per_epoch=64,
            env=steps(1),
            update_epochs=4,
            minibatch_size=32,
            lr=3e-3,
            epochs=10,
        )
        eval_env = ContextBanditEnv(batch_size=(256,), **kw)
        seeds = torch.arange(1000, 1256)
        before = evaluate_policy(eval_env, ppo.policy_module(), max_steps=1, scenario_seeds=seeds)[
            "eval/reward"
        ]
        params = [p.detach().clone() for p in ppo.loss_module.parameters()]
        metrics = ppo.train()
        assert all(torch.isfinite(torch.tensor(v)) for v in metrics.values())
        assert {
            "train/reward",
            "loss/objective",
            "loss/critic",
            "loss/entropy",
            "time/env_steps",
        } <= set(metrics)
        assert metrics["time/env_steps"] == 10 * 64
        assert any(
            not torch.equal(a, b.detach())
            for a, b in zip(params, ppo.loss_module.parameters(), strict=True)
        )
        after = evaluate_policy(eval_env, ppo.policy_module(), max_steps=1, scenario_seeds=seeds)[
            "eval/reward"
        ]
        assert after > 0.5 * before  # the random initial policy loses more than twice as much

    def test_bad_minibatch(self):
        with pytest.raises(ValueError, match="minibatch_size 100 exceeds the 48 frames"):
            _ppo(minibatch_size=100)
