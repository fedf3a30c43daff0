"""Soft actor-critic (Haarnoja et al. 2018, the learned-temperature version) from TorchRL's
pieces, the worked example of adding an algorithm (its registry entry:
:mod:`derbench.algos.registry`; its recipe: ``recipes/sac.py``).

* actor: ``loc`` from the same MLP as the ARS / PPO MLP policy (identity normaliser), a
  state-dependent ``scale`` from a second MLP, a :class:`torchrl.modules.ProbabilisticActor`
  with :class:`torchrl.modules.TanhNormal` over the env's action box;
* critics: two Q networks (``observation``, action rescaled to ``[-1, 1]``) -> value, run
  batched by :class:`torchrl.objectives.SACLoss` (SAC v2: no state-value network), with
  target copies moved by :class:`torchrl.objectives.SoftUpdate` after every gradient step;
* data: each epoch one :class:`torchrl.collectors.Collector` batch of ``episodes_per_epoch``
  whole episodes of the stochastic actor (PPO's :class:`~derbench.algos.ppo.EpisodeCollector`),
  added to a :class:`torchrl.data.TensorDictReplayBuffer` (``LazyTensorStorage``, uniform
  ``RandomSampler``; no prioritized replay: TorchRL's C++ extension it needs does not load
  everywhere) through TorchRL's :class:`~torchrl.trainers.ReplayBufferTrainer`;
* ``updates_per_epoch`` gradient steps on minibatches of ``batch_size``, rewards times
  ``reward_scale`` (the feeder's rewards are -10 to -25 per step: the critics and the
  temperature see a smaller scale; ``train/reward`` stays unscaled).

The replay buffer, the networks, their targets, the temperature and Adam's moments are all in
the checkpoint, so a resumed run is bitwise the uninterrupted one. The saved policy is the
deterministic ``tanh(loc)`` in the bounds, a :class:`~derbench.algos.policies.DeterministicPolicy`
that loads as every other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.nn.utils import biased_softplus
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate
from torchrl.trainers import ReplayBufferTrainer

from derbench.algos.hooks import LossMetricsHook, TrainMetricsHook
from derbench.algos.policies import ACTIVATIONS, make_policy, policy_arch
from derbench.algos.ppo import EpisodeCollector
from derbench.algos.trainconfig import TrainConfig
from derbench.algos.trainer import EpochTrainer
from derbench.devices import env_device
from derbench.errors import DerbenchError
from derbench.limits import HIDDEN_MAX, MINIBATCH_MAX, ROWS_MAX

__all__ = ["SAC", "SACConfig", "build", "default_target_entropy"]

#: the keys a transition keeps in the replay buffer (the rest of a batch is diagnostics)
KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "terminated"), ("next", "truncated"))
LOSS_METRICS = {"loss_actor": "loss/actor", "loss_qvalue": "loss/qvalue", "loss_alpha": "loss/alpha",
                "alpha": "train/alpha", "entropy": "train/entropy"}


@dataclass(frozen=True)
class SACConfig(TrainConfig):
    """SAC with TorchRL's SACLoss, a uniform replay buffer and soft target updates."""

    algo: ClassVar[str] = "sac"
    RANGES: ClassVar[dict[str, str]] = {
        **TrainConfig.RANGES,
        "hidden": f"(0, {HIDDEN_MAX}]",
        "lr": "(0, inf)",
        "gamma": "[0, 1)",
        "tau": "(0, 1]",
        "episodes_per_epoch": f"(0, {ROWS_MAX}]",
        "updates_per_epoch": f"(0, {MINIBATCH_MAX}]",
        "batch_size": f"(0, {MINIBATCH_MAX}]",
        "buffer_size": "(0, 10000000]",  # the storage is allocated whole: ~1 GB at most
        "reward_scale": "(0, inf)",
        "alpha_init": "(0, inf)",
        "target_entropy": "(-inf, inf)",
        "max_grad_norm": "[0, inf)",
    }

    hidden: tuple[int, ...] = (64, 64)
    """hidden layer sizes of the actor's two MLPs (loc, scale) and of each critic"""
    activation: Literal["tanh", "relu", "elu"] = "relu"
    """activation of the hidden layers"""
    lr: float = 1e-3
    """Adam learning rate of actor, critics and temperature"""
    gamma: float = 0.9
    """discount factor"""
    tau: float = 0.005
    """soft target update: target <- (1 - tau) target + tau online, after every gradient step"""
    episodes_per_epoch: int = 8
    """episodes collected per epoch (the env batch size; one episode per row)"""
    updates_per_epoch: int = 64
    """gradient steps per epoch (each on one minibatch drawn from the whole buffer)"""
    batch_size: int = 256
    """transitions per minibatch"""
    buffer_size: int = 60_000
    """replay buffer capacity in transitions (oldest overwritten first; the storage is allocated
    whole and every checkpoint holds it)"""
    reward_scale: float = 0.1
    """rewards are multiplied by this in the critics' targets (not in train/reward)"""
    alpha_init: float = 0.1
    """initial entropy temperature (then learned)"""
    target_entropy: float | None = None
    """entropy the temperature aims at; None: -dim + sum(log half-widths) of the action box
    (TorchRL's -dim for a [-1, 1] box, moved to the env's box)"""
    max_grad_norm: float = 0.0
    """gradient-norm clip (0 disables)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise DerbenchError(f"hidden must be a list of positive sizes, got {self.hidden}")
        if self.env.get("deploy") == "local":
            raise DerbenchError("env.deploy = 'local' trains with ARS / Adam-ARS; SAC's critics "
                                "would need a multi-agent form")


def default_target_entropy(low: torch.Tensor, high: torch.Tensor) -> float:
    """``-dim + sum(log((high - low) / 2))``: TorchRL's default for a ``[-1, 1]`` box plus the
    log-Jacobian of the map onto ``[low, high]`` (unreachable targets grow alpha forever)."""
    return float(-low.numel() + torch.log((high - low) / 2).sum())


class _QNet(nn.Module):
    """``Q(observation, action)`` with the action rescaled from the box to ``[-1, 1]``."""

    def __init__(self, net: nn.Module, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("radius", (high - low) / 2)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, (action - self.center) / self.radius], -1))


class SAC:
    """SAC's pieces on a batched env of ``episodes_per_epoch`` rows: ``actor``, ``loss``
    (:class:`SACLoss`), ``target_updater`` (:class:`SoftUpdate`), ``optimizer``, ``buffer``,
    ``collector`` and the deterministic ``policy``."""

    def __init__(self, cfg: SACConfig, env: EnvBase) -> None:
        if len(env.batch_size) != 1:
            raise ValueError(f"SAC needs an env with batch size [E], got {list(env.batch_size)}")
        spec = env.action_spec_unbatched
        low, high = spec.space.low.flatten().cpu(), spec.space.high.flatten().cpu()
        obs_dim, dim = env.observation_spec["observation"].shape[-1], low.numel()
        act = ACTIVATIONS[cfg.activation]
        self.device = dev = env_device(env)
        self.arch = policy_arch(kind="mlp", obs_dim=obs_dim, action_low=low, action_high=high,
                                hidden=cfg.hidden, activation=cfg.activation, squash="tanh")
        with torch.device("cpu"):  # a seed gives the same weights on every device
            self.policy = make_policy(self.arch, zero_init=False)
            scale_net = nn.Sequential(MLP(in_features=obs_dim, out_features=dim, num_cells=list(cfg.hidden),
                                          activation_class=act), biased_softplus(1.0, 1e-4))
            qnet = _QNet(MLP(in_features=obs_dim + dim, out_features=1, num_cells=list(cfg.hidden),
                             activation_class=act), low, high)
        for module in (self.policy, scale_net, qnet):
            module.to(dev)
        with torch.device(dev):
            low, high = low.to(dev), high.to(dev)
            self.actor = ProbabilisticActor(
                TensorDictSequential(
                    TensorDictModule(nn.Sequential(self.policy.normalizer, self.policy.net),
                                     in_keys=["observation"], out_keys=["loc"]),
                    TensorDictModule(scale_net, in_keys=["observation"], out_keys=["scale"]),
                ),
                in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
                distribution_kwargs={"low": low, "high": high}, return_log_prob=False,
            )
            critic = ValueOperator(qnet, in_keys=["observation", "action"], out_keys=["state_action_value"])
            entropy = cfg.target_entropy
            self.loss = SACLoss(
                self.actor, critic, num_qvalue_nets=2, loss_function="l2", alpha_init=cfg.alpha_init,
                action_spec=spec,
                target_entropy=default_target_entropy(low, high) if entropy is None else entropy,
            )
            self.loss.make_value_estimator(gamma=cfg.gamma)
            self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
            self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size),
                                             sampler=RandomSampler(), batch_size=cfg.batch_size)
        self.frames_per_batch = env.batch_size.numel() * cfg.episode_steps
        self.collector = EpisodeCollector(env, self.actor, frames_per_batch=self.frames_per_batch)
        self.reward_scale = float(cfg.reward_scale)
        self.optim_steps = int(cfg.updates_per_epoch)
        self.clip_norm = float(cfg.max_grad_norm) if cfg.max_grad_norm > 0 else None

    def transitions(self, batch: TensorDictBase) -> TensorDictBase:
        """The keys SAC learns from (a ``batch_process`` op, before the replay buffer)."""
        return batch.select(*KEYS)

    def scale_reward(self, minibatch: TensorDictBase) -> TensorDictBase:
        """The minibatch with ``reward_scale * reward`` (a ``process_optim_batch`` op)."""
        if self.reward_scale != 1.0:
            minibatch.set(("next", "reward"), minibatch["next", "reward"] * self.reward_scale)
        return minibatch

    def update_targets(self) -> None:
        """One soft update of the critics' targets (a ``post_optim`` op)."""
        self.target_updater.step()

    @staticmethod
    def batch_metrics(batch: TensorDictBase) -> dict[str, float]:
        """``train/reward``: the mean return of the batch's episodes."""
        episodes = max(1, int(batch["next", "done"].sum()))
        return {"train/reward": float(batch["next", "reward"].sum()) / episodes}


def build(cfg: SACConfig, env_factory, ray=None) -> EpochTrainer:
    """SAC's TorchRL trainer (its registry entry's ``build``): collect, store, then
    ``updates_per_epoch`` steps of SACLoss, each followed by a soft target update."""
    if ray is not None:
        raise DerbenchError("sac trains in this process only (no --ray)")
    env = env_factory((cfg.episodes_per_epoch,), seed=cfg.seed)
    sac = SAC(cfg, env)
    trainer = EpochTrainer(
        name=cfg.algo, collector=sac.collector, loss_module=sac.loss, optimizer=sac.optimizer,
        policy=sac.policy, env=env, epochs=cfg.epochs, optim_steps_per_batch=sac.optim_steps,
        clip_norm=sac.clip_norm,
    )
    buffer = ReplayBufferTrainer(sac.buffer, flatten_tensordicts=True, device=sac.device)
    trainer.register_op("batch_process", sac.transitions)
    trainer.register_op("batch_process", buffer.extend)
    trainer.register_op("process_optim_batch", buffer.sample)
    trainer.register_op("process_optim_batch", sac.scale_reward)
    trainer.register_op("post_optim", sac.update_targets)
    trainer.register_module("replay_buffer", buffer)
    TrainMetricsHook(sac.batch_metrics).register(trainer)
    LossMetricsHook(LOSS_METRICS).register(trainer)
    return trainer

