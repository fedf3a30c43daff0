"""The TorchRL forms the README's "Using it" shows: batch-free TanhNormal bounds for
ClipPPOLoss on a batched env, and ParallelEnv workers seeded apart."""

from functools import partial

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from derbench import make_env

SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)


def test_clip_ppo_loss_on_a_batched_env_with_unbatched_tanh_normal_bounds():
    torch.manual_seed(0)
    env = make_env(task="imbalance", batch_size=(4,), seed=0, **SHORT)
    spec = env.action_spec_unbatched  # [3]; env.action_spec is [4, 3]
    assert spec.shape == (3,) and env.action_spec.shape == (4, 3)
    net = nn.Sequential(nn.Linear(9, 6), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
        spec=env.action_spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high}, return_log_prob=True,
    )
    critic = ValueOperator(nn.Linear(9, 1), in_keys=["observation"])
    with torch.no_grad():
        td = env.rollout(2, actor)
        GAE(gamma=0.99, lmbda=0.95, value_network=critic)(td)
    batch = td.reshape(-1)[:5]  # a minibatch whose size is not the env's batch
    losses = ClipPPOLoss(actor, critic)(batch)
    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    total.backward()
    grad = net[0].weight.grad
    assert torch.isfinite(total) and torch.isfinite(grad).all() and grad.abs().sum() > 0
    assert (td["action"].abs() <= 0.1 + 1e-6).all()


def _first_obs(penv) -> torch.Tensor:
    try:
        td = penv.reset()
        td = penv.step(td.set("action", torch.zeros(2, 1, 3)))
        return td["next", "observation"]
    finally:
        penv.close()


@pytest.mark.parametrize("form", [pytest.param("set_seed", marks=pytest.mark.slow), "create_env_kwargs"])
def test_parallel_env_workers_draw_different_scenarios(form):
    if form == "set_seed":
        penv = ParallelEnv(2, partial(make_env, task="imbalance", batch_size=(1,), seed=0, **SHORT))
        same = penv.reset()["observation"]
        assert torch.equal(same[0], same[1])  # the pitfall: one seed for both workers
        penv.set_seed(0)  # worker k now seeds from a chain started at 0
    else:  # per-worker kwargs are BatchedEnvBase's, shared by ParallelEnv: the in-process one is cheaper
        penv = SerialEnv(2, partial(make_env, task="imbalance", batch_size=(1,), **SHORT),
                         create_env_kwargs=[{"seed": 0}, {"seed": 1}])
    obs = _first_obs(penv)
    assert obs.shape == (2, 1, 9)
    assert not torch.equal(obs[0], obs[1])
    ref = make_env(task="imbalance", batch_size=(1,), seed=0, **SHORT)  # worker 0 = seed 0 alone
    td = ref.reset()
    ref_obs = ref.step(td.set("action", torch.zeros(1, 3)))["next", "observation"]
    assert torch.allclose(obs[0], ref_obs)
