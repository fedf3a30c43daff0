"""The builders of a run's pieces: the env factory, the TorchRL trainer of a config's
algorithm (by its registry entry; ARS's and PPO's builders are here), the Ray worker count
and the evaluator. :mod:`derbench.algos.run`
puts them together into a run; the recipes take them one by one."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase
from torchrl.trainers import ReplayBufferTrainer

from derbench.algos import registry
from derbench.algos.ars import ARSLoss
from derbench.algos.config import AdamARSConfig, ARSConfig, PPOConfig, TrainConfig
from derbench.algos.hooks import LossMetricsHook, NoiseHook, NormalizerHook, TrainMetricsHook
from derbench.algos.policies import DeterministicPolicy, make_policy, policy_arch
from derbench.algos.population import PopulationCollector
from derbench.algos.ppo import PPO
from derbench.algos.trainer import EpochTrainer
from derbench.cluster.connect import RaySettings
from derbench.devices import env_device
from derbench.errors import DerbenchError
from derbench.rollout import evaluate_policy

__all__ = [
    "EnvFactory", "ars_batch_metrics", "ars_policy", "ars_trainer", "ars_units", "check_workers",
    "feeder_env_factory", "make_evaluator", "make_trainer", "population_collector", "ppo_parts",
    "ppo_trainer", "ppo_units", "resolve_workers",
]

EnvFactory = Callable[..., EnvBase]
"""``env_factory(batch_size: tuple[int, ...], *, seed: int, scenarios: str | None = None)``"""


def feeder_env_factory(cfg: TrainConfig, device: torch.device | str = "cpu") -> EnvFactory:
    """``derbench.make_env`` on ``cfg.feeder`` / ``cfg.task`` with the config's env fields
    (``cfg.env``), its tensors on ``device``."""

    def make(batch_size: tuple[int, ...], *, seed: int, scenarios: str | None = None) -> EnvBase:
        import derbench

        kwargs: dict[str, Any] = cfg.env_overrides()
        if scenarios is not None:
            kwargs["scenarios"] = scenarios
        return derbench.make_env(
            feeder=cfg.feeder, task=cfg.task, batch_size=batch_size, seed=seed,
            backend=cfg.backend, device=device, **kwargs,
        )

    return make


def make_trainer(
    cfg: TrainConfig, env_factory: EnvFactory, ray: RaySettings | None = None
) -> EpochTrainer:
    """The training env and the TorchRL trainer of ``cfg``'s algorithm (its registry entry's
    ``build``, :mod:`derbench.algos.registry`), with the algorithm's own hooks registered (the
    run's evaluation, logging and checkpoint hooks are :func:`add_run_hooks`).

    With ``ray`` (Ray connected, :func:`derbench.cluster.connect`) the rollouts run on
    ``ray.workers`` actors: ARS's population (bitwise the same run) or PPO's episodes
    (TorchRL's ``RayCollector``); an algorithm without Ray support is refused."""
    algo = registry.get(cfg.algo)
    if ray is not None:
        ray = resolve_workers(cfg, ray)
    return algo.builder()(cfg, env_factory, ray)


def resolve_workers(cfg: TrainConfig, ray: RaySettings) -> RaySettings:
    """``ray`` with its worker count checked (:func:`check_workers`), or chosen when it is
    ``None``: this machine's CPU count, at most the rollout's units."""
    if ray.workers is None:
        units, _ = _ray_units(cfg)
        ray = dataclasses.replace(ray, workers=max(1, min(os.cpu_count() or 1, units)))
    check_workers(cfg, ray.workers)
    return ray


def check_workers(cfg: TrainConfig, workers: int) -> None:
    """``1 <= workers <=`` the rollout's units (ARS's ``2N`` members, PPO's episodes)."""
    units, what = _ray_units(cfg)
    if not 1 <= workers <= units:
        raise DerbenchError(f"--workers {workers}: {what}, so use 1 <= --workers <= {units}")


def _ray_units(cfg: TrainConfig) -> tuple[int, str]:
    algo = registry.get(cfg.algo)
    if not algo.ray:
        with_ray = ", ".join(a.name for a in registry.algorithms() if a.ray)
        raise DerbenchError(f"{algo.name} trains in this process only; --ray is for {with_ray}")
    return registry.load(algo.ray_units)(cfg)


def ars_units(cfg: ARSConfig) -> tuple[int, str]:
    """ARS's Ray units: the ``2N`` population members."""
    units = 2 * cfg.directions
    return units, (f"ARS splits its population by member (2N = {units} members of "
                   f"S = {cfg.scenarios_per_direction} rows each)")


def ppo_units(cfg: PPOConfig) -> tuple[int, str]:
    """PPO's Ray units: the episodes of an epoch."""
    return cfg.episodes_per_epoch, f"PPO splits its {cfg.episodes_per_epoch} episodes per epoch"


def population_collector(
    cfg: ARSConfig, env_factory: EnvFactory, ray: RaySettings | None = None
) -> tuple[EnvBase, DeterministicPolicy, PopulationCollector]:
    """ARS's ``(env, policy, collector)``: the ``2 N S`` rows in one env here, or with ``ray``
    (workers resolved, cluster connected) split over ``K`` actors, the env here holding one
    row for the specs only. The recipes and the trainer both build it here."""
    common = dict(
        directions=cfg.directions, noise=cfg.noise,
        scenarios_per_direction=cfg.scenarios_per_direction,
        shared_scenarios=cfg.shared_scenarios, max_steps=cfg.episode_steps,
        reward_shift=cfg.reward_shift, seed=cfg.seed, iterations=cfg.epochs,
    )
    if ray is None:
        env = env_factory((2 * cfg.directions * cfg.scenarios_per_direction,), seed=cfg.seed)
        policy = ars_policy(cfg, env)
        return env, policy, PopulationCollector(env=env, policy=policy, **common)
    from derbench.cluster.population import RayPopulationCollector

    env = env_factory((1,), seed=cfg.seed)
    policy = ars_policy(cfg, env)
    collector = RayPopulationCollector(
        env_factory=env_factory, workers=ray.workers, worker_cpus=ray.worker_cpus,
        policy=policy, **common,
    )
    return env, policy, collector


def ars_trainer(cfg: ARSConfig, env_factory: EnvFactory, ray: RaySettings | None = None) -> EpochTrainer:
    """ARS's / Adam-ARS's trainer (their registry entries' ``build``)."""
    env, policy, collector = population_collector(cfg, env_factory, ray)
    params = policy.net.parameters()
    if isinstance(cfg, AdamARSConfig):
        optimizer: torch.optim.Optimizer = torch.optim.Adam(
            params, lr=cfg.step_size, betas=(cfg.adam_beta1, cfg.adam_beta2), eps=cfg.adam_eps
        )
    else:
        optimizer = torch.optim.SGD(params, lr=cfg.step_size)
    trainer = EpochTrainer(
        name=cfg.algo, collector=collector, optimizer=optimizer, policy=policy, env=env,
        loss_module=ARSLoss(policy, top_directions=cfg.top_directions or cfg.directions),
        epochs=cfg.epochs,
    )
    if cfg.normalize_states:
        NormalizerHook(policy.normalizer).register(trainer)
    TrainMetricsHook(ars_batch_metrics).register(trainer)
    LossMetricsHook({"sigma_r": "train/sigma_r", "g_norm": "train/grad_norm"}).register(trainer)
    if cfg.noise_adapt == "snes":  # nu adapted after each iteration (derbench.algos.noise)
        lo, hi = cfg.noise_bounds
        NoiseHook(collector, lr=cfg.noise_lr, noise_min=lo, noise_max=hi).register(trainer)
    return trainer


def ars_policy(cfg: ARSConfig, env: EnvBase) -> DeterministicPolicy:
    """The zero-initialised policy of ``cfg`` (the paper's ``theta = 0``) for ``env``'s
    observation size and action bounds."""
    spec = env.action_spec_unbatched
    # deploy="local": one copy per inverter, each with one inverter's bounds (all alike)
    low, high = (x.reshape(-1, spec.shape[-1])[0] for x in (spec.space.low, spec.space.high))
    arch = policy_arch(
        kind=cfg.policy, obs_dim=env.observation_spec["observation"].shape[-1],
        action_low=low, action_high=high, hidden=cfg.hidden,
        activation=cfg.activation, squash=cfg.squash, std_floor=cfg.std_floor, std_min=cfg.std_min,
    )
    return make_policy(arch, zero_init=True, device=env_device(env))


def ppo_parts(cfg: PPOConfig, env: EnvBase) -> PPO:
    """PPO's TorchRL pieces for ``cfg`` on ``env`` (batch ``[episodes_per_epoch]``)."""
    return PPO(
        env=env, hidden=cfg.hidden, activation=cfg.activation, lr=cfg.lr, gamma=cfg.gamma,
        lmbda=cfg.lmbda, clip_epsilon=cfg.clip_epsilon, update_epochs=cfg.update_epochs,
        minibatch_size=cfg.minibatch_size, entropy_coeff=cfg.entropy_coeff,
        critic_coeff=cfg.critic_coeff, max_grad_norm=cfg.max_grad_norm,
        init_log_std=cfg.init_log_std, episode_steps=cfg.episode_steps,
    )


def ars_batch_metrics(batch) -> dict[str, float]:
    """``train/reward`` (mean return of the population) and ``train/reward_max`` (best member)."""
    returns = batch["returns"]
    return {"train/reward": float(returns.mean()), "train/reward_max": float(returns.mean(1).max())}


def ppo_trainer(cfg: PPOConfig, env_factory: EnvFactory, ray: RaySettings | None = None) -> EpochTrainer:
    """PPO's trainer (its registry entry's ``build``)."""
    env = env_factory((cfg.episodes_per_epoch,), seed=cfg.seed)
    ppo = ppo_parts(cfg, env)
    collector = ppo.collector
    if ray is not None:  # TorchRL's RayCollector steps the E rows on K actors
        from derbench.cluster.ppo import ray_ppo_collector

        collector = ray_ppo_collector(
            ppo, env_factory, workers=ray.workers, seed=cfg.seed, episode_steps=cfg.episode_steps,
            iterations=cfg.epochs, worker_cpus=ray.worker_cpus,
        )
    trainer = EpochTrainer(
        name=cfg.algo, collector=collector, loss_module=ppo.loss, optimizer=ppo.optimizer,
        policy=ppo.policy, env=env, epochs=cfg.epochs, optim_steps_per_batch=ppo.optim_steps,
        clip_norm=ppo.clip_norm,
    )
    trainer.register_op("batch_process", ppo.advantage_op)
    trainer.register_op("batch_process", ppo.empty_buffer)
    buffer = ReplayBufferTrainer(ppo.buffer, flatten_tensordicts=True)
    trainer.register_op("batch_process", buffer.extend)
    trainer.register_op("process_optim_batch", buffer.sample)
    trainer.register_module("replay_buffer", buffer)
    TrainMetricsHook(ppo.batch_metrics).register(trainer)
    LossMetricsHook({f"loss_{k}": f"loss/{k}" for k in ("objective", "critic", "entropy")}).register(trainer)
    return trainer


def make_evaluator(
    cfg: TrainConfig, env_factory: EnvFactory
) -> Callable[[TensorDictModule], dict[str, float]]:
    """Deterministic evaluation on the fixed evaluation scenarios ``0 .. eval_episodes - 1``."""
    env = env_factory((cfg.eval_episodes,), seed=cfg.seed + 1, scenarios="eval")
    seeds = torch.arange(cfg.eval_episodes, dtype=torch.int64, device="cpu")

    def evaluate(policy: TensorDictModule) -> dict[str, float]:
        return evaluate_policy(env, policy, max_steps=cfg.episode_steps, scenario_seeds=seeds)

    return evaluate
