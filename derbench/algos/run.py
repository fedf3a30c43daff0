"""From a config to a finished run: envs, TorchRL trainer, hooks, resume. Used by the CLI, the
leaderboard and the recipes (which take the pieces).

:func:`train` is the one entry point; the builders it calls (:func:`make_trainer`: the
algorithm's data source, objective, optimiser and hooks in an
:class:`~derbench.algos.trainer.EpochTrainer`; :func:`make_evaluator`; :func:`add_run_hooks`)
are public for scripts that want to change a piece. An *env factory* ``env_factory(batch_size, *, seed, scenarios=None) -> EnvBase`` decides
which env is trained on; by default it is :func:`derbench.make_env` on the config's feeder and
task (:func:`feeder_env_factory`), and tests pass small stand-in envs.

A run folder holds ``config.toml``, ``metrics.csv``, ``checkpoint.pt``, ``policy.pt`` and
``logs/`` (the TorchRL ``CSVLogger``'s files). :func:`train` owns it while it runs
(``derbench.lock``, :mod:`derbench.rundir`), never starts a fresh run over results unless
``force``, and resumes only from a checkpoint of the same run (its identity and digest).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase
from torchrl.record.loggers import CSVLogger, Logger
from torchrl.trainers import ReplayBufferTrainer

from derbench.algos.ars import ARSLoss
from derbench.algos.config import (
    AdamARSConfig,
    ARSConfig,
    PPOConfig,
    TrainConfig,
    run_identity,
    to_dict,
    to_toml,
)
from derbench.algos.hooks import (
    CheckpointHook,
    EvaluationHook,
    LogHook,
    LossMetricsHook,
    NoiseHook,
    NormalizerHook,
    ProgressHook,
    TrainMetricsHook,
)
from derbench.algos.policies import DeterministicPolicy, make_policy, policy_arch
from derbench.algos.population import PopulationCollector
from derbench.algos.ppo import PPO
from derbench.algos.resume import run_status
from derbench.algos.trainer import EpochTrainer
from derbench.cluster.connect import RaySettings, connect
from derbench.devices import check_device, env_device
from derbench.errors import DerbenchError
from derbench.files import write_text_atomic
from derbench.rollout import evaluate_policy
from derbench.rundir import RunFolderLock, clear_results, guard_results, prepare_folder

__all__ = [
    "EnvFactory",
    "add_run_hooks",
    "ars_batch_metrics",
    "ars_policy",
    "build_run",
    "check_workers",
    "resolve_workers",
    "feeder_env_factory",
    "make_evaluator",
    "make_trainer",
    "population_collector",
    "ppo_parts",
    "policy_metadata",
    "restore",
    "train",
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
    """The training env (batch ``[2 N S]`` for ARS, ``[episodes_per_epoch]`` for PPO) and the
    TorchRL trainer of ``cfg``'s algorithm, with the algorithm's own hooks registered (the
    run's evaluation, logging and checkpoint hooks are :func:`add_run_hooks`).

    With ``ray`` (Ray connected, :func:`derbench.cluster.connect`) the rollouts run on
    ``ray.workers`` actors: ARS's population (bitwise the same run) or PPO's episodes
    (TorchRL's ``RayCollector``)."""
    if ray is not None:
        ray = resolve_workers(cfg, ray)
    if isinstance(cfg, ARSConfig):
        return _ars_trainer(cfg, env_factory, ray)
    if isinstance(cfg, PPOConfig):
        return _ppo_trainer(cfg, env_factory, ray)
    raise ValueError(f"no algorithm for config {type(cfg).__name__}")


def resolve_workers(cfg: TrainConfig, ray: RaySettings) -> RaySettings:
    """``ray`` with its worker count checked (:func:`check_workers`), or chosen when it is
    ``None``: this machine's CPU count, at most the rollout's units."""
    if ray.workers is None:
        units = 2 * cfg.directions if isinstance(cfg, ARSConfig) else cfg.episodes_per_epoch
        ray = dataclasses.replace(ray, workers=max(1, min(os.cpu_count() or 1, units)))
    check_workers(cfg, ray.workers)
    return ray


def check_workers(cfg: TrainConfig, workers: int) -> None:
    """``1 <= workers <=`` the rollout's units: ARS's ``2N`` members, PPO's episodes."""
    if isinstance(cfg, ARSConfig):
        units = 2 * cfg.directions
        what = (f"ARS splits its population by member (2N = {units} members of "
                f"S = {cfg.scenarios_per_direction} rows each)")
    else:
        units = cfg.episodes_per_epoch
        what = f"PPO splits its {units} episodes per epoch"
    if not 1 <= workers <= units:
        raise DerbenchError(f"--workers {workers}: {what}, so use 1 <= --workers <= {units}")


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


def _ars_trainer(cfg: ARSConfig, env_factory: EnvFactory, ray: RaySettings | None) -> EpochTrainer:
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


def _ppo_trainer(cfg: PPOConfig, env_factory: EnvFactory, ray: RaySettings | None) -> EpochTrainer:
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
        name="ppo", collector=collector, loss_module=ppo.loss, optimizer=ppo.optimizer,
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


def policy_metadata(cfg: TrainConfig) -> dict[str, Any]:
    """What ``policy.pt`` records about its run."""
    return {
        "algo": cfg.algo,
        "task": cfg.task,
        "feeder": cfg.feeder,
        "seed": cfg.seed,
        "identity": run_identity(cfg),
        "config": to_dict(cfg),
    }


def add_run_hooks(
    cfg: TrainConfig,
    trainer: EpochTrainer,
    *,
    out_dir: str | Path,
    evaluate_fn: Callable[[TensorDictModule], dict[str, float]] | None = None,
    logger: Logger | None = None,
    progress: bool = True,
) -> EpochTrainer:
    """Register the run's hooks: evaluation, logging, checkpoint, progress bar."""
    out_dir = Path(out_dir)
    if evaluate_fn is not None and cfg.eval_every > 0:
        EvaluationHook(evaluate_fn, every=cfg.eval_every).register(trainer, "evaluation")
    LogHook(logger, out_dir / "metrics.csv").register(trainer, "log")
    CheckpointHook(
        out_dir, every=cfg.checkpoint_every, metadata=policy_metadata(cfg),
        identity=run_identity(cfg),
    ).register(trainer, "checkpoint")
    ProgressHook(desc=f"{cfg.algo} {cfg.task}", disable=not progress).register(trainer, "progress")
    return trainer


def train(
    cfg: TrainConfig,
    *,
    out_dir: str | Path,
    resume: bool = False,
    force: bool = False,
    env_factory: EnvFactory | None = None,
    logger: Logger | None = None,
    progress: bool = True,
    ray: RaySettings | None = None,
    device: torch.device | str = "cpu",
) -> dict[str, float]:
    """Train ``cfg`` into ``out_dir`` (or continue the run there with ``resume=True``), with
    the rollouts on a Ray cluster when ``ray`` is given (:class:`~derbench.cluster.RaySettings`;
    connected and checked before anything is written, disconnected at the end).

    The folder is locked for the duration (a second process is refused with the owner's
    pid). A fresh run refuses a folder holding results; ``force`` clears them first and also
    takes over a stale lock. A fresh run that fails before its first epoch leaves no results.

    A resumed run must use the saved config (only ``epochs`` may change; ``config.toml`` is
    rewritten only when they grow); it continues from ``checkpoint.pt``, which must belong to
    this run, and ends with the same policy as an uninterrupted run with the same seed.
    ``device`` (``"cpu"``, ``"cuda"``) holds the envs, the policy and the learner's state;
    it is not part of the run's identity, so a run may resume on another device (within the
    limit cycle's tolerance, not bit for bit: the devices round differently).
    Returns the last epoch's metrics (empty when there was nothing left to do).
    """
    device = check_device(device, ray)
    cfg = cfg.resolved(device)  # the engine the run uses, by its concrete name
    if ray is None:
        return _train(cfg, out_dir=out_dir, resume=resume, force=force, env_factory=env_factory,
                      logger=logger, progress=progress, device=device)
    ray = resolve_workers(cfg, ray)
    with connect(ray):
        return _train(cfg, out_dir=out_dir, resume=resume, force=force, env_factory=env_factory,
                      logger=logger, progress=progress, ray=ray, device=device)


def _train(cfg, *, out_dir, resume, force, env_factory, logger, progress, ray=None, device="cpu"):
    out_dir = prepare_folder(out_dir)
    with RunFolderLock(folder=out_dir, force=force):
        status = run_status(out_dir, cfg) if resume else None
        if status is not None and status.kind == "new":
            if status.saved is None:
                raise FileNotFoundError(f"cannot resume: {out_dir / 'checkpoint.pt'} does not exist")
            # this run, stopped before its first checkpoint: nothing is lost by starting it again
            print(f"derbench: {out_dir} stopped before its first checkpoint; training it from the start",
                  file=sys.stderr)
            clear_results(out_dir)
            resume = False
        if not resume:
            guard_results(out_dir, force=force)
            trainer = None
            try:
                trainer, _ = build_run(cfg, out_dir=out_dir, env_factory=env_factory,
                                       logger=logger, progress=progress, ray=ray, device=device)
                return trainer.train()
            except BaseException:
                if trainer is None or trainer.epoch == 0:  # nothing worth keeping was made
                    clear_results(out_dir)
                raise
        if status.kind == "done":
            return {}
        trainer, _ = build_run(cfg, out_dir=out_dir, env_factory=env_factory, logger=logger,
                               progress=progress, write_config=cfg.epochs > status.saved.epochs,
                               ray=ray, device=device)
        restore(trainer, status.checkpoint, out_dir / "checkpoint.pt")
        return trainer.train()


def restore(trainer: EpochTrainer, state: dict[str, Any], path: str | Path) -> None:
    """``trainer.load_state_dict(state)``; a state that does not fit is one DerbenchError."""
    try:
        trainer.load_state_dict(state)
    except Exception as err:  # whatever a foreign state makes torch or the optimiser raise
        first = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        raise DerbenchError(f"{path} does not fit this run ({first})") from None


def build_run(
    cfg: TrainConfig,
    *,
    out_dir: str | Path,
    env_factory: EnvFactory | None = None,
    logger: Logger | None = None,
    progress: bool = True,
    write_config: bool = True,
    ray: RaySettings | None = None,
    device: torch.device | str = "cpu",
) -> tuple[EpochTrainer, Callable[[TensorDictModule], dict[str, float]] | None]:
    """Seed, build the algorithm's trainer with the run's hooks and its evaluation function
    (``None`` when ``cfg.eval_every`` is 0), and write ``out_dir/config.toml`` once the envs
    are built (so a feeder that fails to load leaves no config behind). ``device`` is that of
    the default env factory's envs (a given ``env_factory`` decides its own); the policy and
    the learner follow the env.

    The trainer is not run: :func:`train` and the leaderboard (which first evaluates the
    initial policy, ``trainer.policy_module()``) call ``trainer.train()`` themselves. The caller
    owns the folder (:class:`~derbench.rundir.RunFolderLock`).
    """
    out_dir = prepare_folder(out_dir)
    cfg = cfg.resolved(check_device(device, ray))  # (config.toml names the concrete engine)
    # Seeding: the torch RNG (PPO's initialisation and sampling); ARS seeds its own generators.
    torch.manual_seed(cfg.seed)
    env_factory = env_factory or feeder_env_factory(cfg, check_device(device, ray))
    trainer = make_trainer(cfg, env_factory, ray)
    evaluate_fn = make_evaluator(cfg, env_factory) if cfg.eval_every > 0 else None
    if write_config:
        write_text_atomic(out_dir / "config.toml", to_toml(cfg))
    if logger is None:
        logger = CSVLogger(exp_name="logs", log_dir=str(out_dir))
    add_run_hooks(cfg, trainer, out_dir=out_dir, evaluate_fn=evaluate_fn, logger=logger,
                  progress=progress)
    return trainer, evaluate_fn
