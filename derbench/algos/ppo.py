"""PPO baseline assembled from TorchRL's own pieces.

* actor: the same ``normaliser -> MLP`` network as the ARS MLP policy producing the Gaussian's
  ``loc``, a state-independent ``scale`` (:class:`tensordict.nn.AddStateIndependentNormalScale`),
  a :class:`torchrl.modules.ProbabilisticActor` with :class:`torchrl.modules.TanhNormal` over
  the action bounds;
* critic: :class:`torchrl.modules.ValueOperator` around a :class:`torchrl.modules.MLP`;
* data: a :class:`torchrl.collectors.Collector` gathering one episode per env row per epoch,
  :class:`torchrl.objectives.value.GAE`, and minibatches from a
  :class:`torchrl.data.ReplayBuffer` (``SamplerWithoutReplacement``);
* objective: :class:`torchrl.objectives.ClipPPOLoss`, optimised by ``torch.optim.Adam``.

The deterministic policy used for evaluation and saved to ``policy.pt`` is ``tanh(loc)`` mapped
into the bounds, i.e. ``TanhNormal``'s deterministic sample; it is an ordinary
:class:`~derbench.algos.policies.DeterministicPolicy` (identity normaliser), so PPO and ARS
policies load the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from derbench.algos.policies import ACTIVATIONS, make_policy, policy_arch, to_module

__all__ = ["PPO"]


class PPO:
    """Clipped PPO on a batched env of ``episodes_per_epoch`` rows (one episode each per epoch).

    Args:
        env: the training env, batch size ``[E]``.
        hidden, activation: actor and critic MLP.
        lr: Adam learning rate.
        gamma, lmbda: discount and GAE lambda.
        clip_epsilon: PPO clip range.
        update_epochs, minibatch_size: passes over each epoch's data and their minibatch size.
        entropy_coeff, critic_coeff: loss weights.
        max_grad_norm: gradient-norm clip (0 disables).
        init_log_std: initial log std of the pre-tanh Gaussian.
        episode_steps: env steps per episode: an epoch collects ``E * episode_steps`` frames.
    """

    name = "ppo"

    def __init__(
        self,
        *,
        env: EnvBase,
        hidden: Sequence[int] = (16, 16),
        activation: str = "tanh",
        lr: float = 1e-3,
        gamma: float = 0.5,
        lmbda: float = 0.95,
        clip_epsilon: float = 0.1,
        update_epochs: int = 10,
        minibatch_size: int = 48,
        entropy_coeff: float = 1e-3,
        critic_coeff: float = 1.0,
        max_grad_norm: float = 1.0,
        init_log_std: float = 0.0,
        episode_steps: int = 24,
    ) -> None:
        if len(env.batch_size) != 1:
            raise ValueError(f"PPO needs an env with batch size [E], got {list(env.batch_size)}")
        self.env = env
        action_spec = env.action_spec_unbatched
        low, high = action_spec.space.low.flatten(), action_spec.space.high.flatten()
        obs_dim = env.observation_spec["observation"].shape[-1]
        self.arch = policy_arch(
            kind="mlp",
            obs_dim=obs_dim,
            action_low=low,
            action_high=high,
            hidden=hidden,
            activation=activation,
            squash="tanh",
        )
        # Deterministic view (tanh(loc) in the bounds); its net is the actor's loc network.
        self.policy = make_policy(self.arch, zero_init=False)
        loc_net = TensorDictModule(
            nn.Sequential(self.policy.normalizer, self.policy.net),
            in_keys=["observation"],
            out_keys=["loc"],
        )
        scale = TensorDictModule(
            AddStateIndependentNormalScale(low.numel(), init_value=init_log_std),
            in_keys=["loc"],
            out_keys=["loc", "scale"],
        )
        self.actor = ProbabilisticActor(
            TensorDictSequential(loc_net, scale),
            in_keys=["loc", "scale"],
            spec=action_spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": low, "high": high},
            return_log_prob=True,
        )
        self.critic = ValueOperator(
            MLP(
                in_features=obs_dim,
                out_features=1,
                num_cells=list(hidden),
                activation_class=ACTIVATIONS[activation],
            ),
            in_keys=["observation"],
        )
        self.advantage = GAE(gamma=gamma, lmbda=lmbda, value_network=self.critic, average_gae=False)
        self.loss = ClipPPOLoss(
            self.actor,
            self.critic,
            clip_epsilon=clip_epsilon,
            entropy_coeff=entropy_coeff,
            critic_coeff=critic_coeff,
            normalize_advantage=True,
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=lr)
        self.frames_per_batch = env.batch_size.numel() * int(episode_steps)
        if minibatch_size > self.frames_per_batch:
            raise ValueError(
                f"minibatch_size {minibatch_size} exceeds the {self.frames_per_batch} frames of an epoch"
            )
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(self.frames_per_batch),
            sampler=SamplerWithoutReplacement(drop_last=True),
            batch_size=int(minibatch_size),
        )
        self.update_epochs = int(update_epochs)
        self.minibatch_size = int(minibatch_size)
        self.max_grad_norm = float(max_grad_norm)
        self.iteration = 0
        self.env_steps = 0

    def _collect(self) -> TensorDictBase:
        """One epoch of episodes from a fresh :class:`Collector` (so a resumed run replays exactly)."""
        collector = Collector(
            self.env,
            self.actor,
            frames_per_batch=self.frames_per_batch,
            total_frames=self.frames_per_batch,
            auto_register_policy_transforms=False,  # a feed-forward policy needs no InitTracker
        )
        try:
            return next(iter(collector))
        finally:
            collector.shutdown(close_env=False)

    def step(self) -> dict[str, float]:
        """Collect one epoch of episodes and run the PPO updates on it."""
        batch = self._collect()
        with torch.no_grad():
            self.advantage(batch)
        episodes = max(1, int(batch["next", "done"].sum()))
        reward = float(batch["next", "reward"].sum()) / episodes
        self.buffer.empty()
        self.buffer.extend(batch.reshape(-1))
        totals: dict[str, float] = {}
        updates = 0
        for _ in range(self.update_epochs):
            for minibatch in self.buffer:
                losses = self.loss(minibatch)
                loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if self.max_grad_norm > 0:
                    nn.utils.clip_grad_norm_(self.loss.parameters(), self.max_grad_norm)
                self.optimizer.step()
                for key in ("loss_objective", "loss_critic", "loss_entropy"):
                    totals[key] = totals.get(key, 0.0) + float(losses[key].detach())
                updates += 1
        self.iteration += 1
        self.env_steps += batch.numel()
        out = {"train/reward": reward, "time/env_steps": float(self.env_steps)}
        out.update({f"loss/{k[5:]}": v / max(1, updates) for k, v in totals.items()})
        return out

    # ------------------------------------------------------------------ interfaces
    def policy_module(self) -> TensorDictModule:
        """The deterministic policy (``tanh(loc)`` in the bounds) as a TensorDictModule."""
        return to_module(self.policy)

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "iteration": self.iteration,
            "env_steps": self.env_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
