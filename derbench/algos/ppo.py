"""PPO baseline assembled from TorchRL's own pieces.

* actor: the same ``normaliser -> MLP`` network as the ARS MLP policy producing the Gaussian's
  ``loc``, a state-independent ``scale`` (:class:`tensordict.nn.AddStateIndependentNormalScale`),
  a :class:`torchrl.modules.ProbabilisticActor` with :class:`torchrl.modules.TanhNormal` over
  the action bounds;
* critic: :class:`torchrl.modules.ValueOperator` around a :class:`torchrl.modules.MLP`;
* data: a :class:`torchrl.collectors.Collector` gathering one episode per env row per epoch
  (:class:`EpisodeCollector`, the trainer's data source), :class:`torchrl.objectives.value.GAE`
  over the batch, and minibatches from a :class:`torchrl.data.ReplayBuffer`
  (``SamplerWithoutReplacement``) through TorchRL's
  :class:`~torchrl.trainers.ReplayBufferTrainer` hook;
* objective: :class:`torchrl.objectives.ClipPPOLoss`, optimised by ``torch.optim.Adam`` in
  :class:`~derbench.algos.trainer.EpochTrainer` (``update_epochs * frames // minibatch_size``
  steps per epoch, gradient norm clipped by TorchRL's optimisation stepper).

The deterministic policy used for evaluation and saved to ``policy.pt`` is ``tanh(loc)`` mapped
into the bounds, i.e. ``TanhNormal``'s deterministic sample; it is an ordinary
:class:`~derbench.algos.policies.DeterministicPolicy` (identity normaliser), so PPO and ARS
policies load the same way.
"""

from __future__ import annotations

import time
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

from derbench.algos.policies import ACTIVATIONS, make_policy, policy_arch
from derbench.devices import env_device

__all__ = ["PPO", "EpisodeCollector"]


class PPO:
    """The pieces of clipped PPO on a batched env of ``episodes_per_epoch`` rows (one episode
    each per epoch): ``actor``, ``critic``, ``advantage`` (GAE), ``loss``, ``optimizer``,
    ``buffer``, ``collector`` and the deterministic ``policy``.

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
        self.device = dev = env_device(env)
        # Networks initialised on the CPU (a seed gives the same weights on every device), then
        # moved; TorchRL's pieces are built on the env's device.
        with torch.device("cpu"):
            # Deterministic view (tanh(loc) in the bounds); its net is the actor's loc network.
            self.policy = make_policy(self.arch, zero_init=False)
            log_std = AddStateIndependentNormalScale(low.numel(), init_value=init_log_std)
            critic_net = MLP(
                in_features=obs_dim,
                out_features=1,
                num_cells=list(hidden),
                activation_class=ACTIVATIONS[activation],
            )
        for module in (self.policy, log_std, critic_net):
            module.to(dev)
        with torch.device(dev):
            loc_net = TensorDictModule(
                nn.Sequential(self.policy.normalizer, self.policy.net),
                in_keys=["observation"],
                out_keys=["loc"],
            )
            scale = TensorDictModule(
                log_std,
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
            self.critic = ValueOperator(critic_net, in_keys=["observation"])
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
                storage=LazyTensorStorage(self.frames_per_batch, device=self.device),
                sampler=SamplerWithoutReplacement(drop_last=True),
                batch_size=int(minibatch_size),
            )
            self.collector = EpisodeCollector(env, self.actor, frames_per_batch=self.frames_per_batch)
        # update_epochs passes over the batch, each of frames // minibatch_size minibatches
        self.optim_steps = int(update_epochs) * (self.frames_per_batch // int(minibatch_size))
        self.clip_norm = float(max_grad_norm) if max_grad_norm > 0 else None

    def batch_metrics(self, batch: TensorDictBase) -> dict[str, float]:
        """``train/reward``: the mean return of the batch's episodes."""
        episodes = max(1, int(batch["next", "done"].sum()))
        return {"train/reward": float(batch["next", "reward"].sum()) / episodes}

    def advantage_op(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE over the whole batch (a ``batch_process`` op, before the replay buffer)."""
        with torch.no_grad():
            return self.advantage(batch)


    def empty_buffer(self, batch: TensorDictBase) -> TensorDictBase:
        """Drop the last epoch's transitions and the sampler's order (a ``batch_process`` op):
        each epoch's minibatches are drawn from its own batch only."""
        self.buffer.empty()
        return batch


class EpisodeCollector:
    """PPO's data source: one :class:`torchrl.collectors.Collector` batch per epoch.

    A fresh collector each epoch starts every row at a reset, so an epoch is ``E`` whole
    episodes and a resumed run replays exactly (a long-lived collector would reset the rows
    for the next epoch before the checkpoint is written).
    """

    init_random_frames = 0  # read by torchrl's Trainer

    def __init__(self, env: EnvBase, actor, *, frames_per_batch: int, iterations: int = 1) -> None:
        self.env = env
        self.actor = actor
        self.frames_per_batch = int(frames_per_batch)
        self.iterations = int(iterations)
        self.iteration = 0
        self.started_at: float | None = None

    def __iter__(self):
        while self.iteration < self.iterations:
            self.started_at = time.perf_counter()
            collector = Collector(
                self.env,
                self.actor,
                frames_per_batch=self.frames_per_batch,
                total_frames=self.frames_per_batch,
                auto_register_policy_transforms=False,  # a feed-forward policy needs no InitTracker
            )
            try:
                batch = next(iter(collector))
            finally:
                collector.shutdown(close_env=False)
            self.iteration += 1
            yield batch

    def state_dict(self) -> dict[str, Any]:
        return {"iteration": self.iteration}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])

    def shutdown(self) -> None:
        """Nothing to release: each epoch's collector is shut down after its batch."""
