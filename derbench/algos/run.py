"""From a config to a finished run: envs, TorchRL trainer, hooks, resume. Used by the CLI, the
leaderboard and the recipes (which take the pieces).

:func:`train` is the one entry point; the builders it calls (:mod:`derbench.algos.builders`, public here too: :func:`make_trainer`: the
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

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torchrl.record.loggers import CSVLogger, Logger

from derbench.algos.builders import (  # noqa: F401 (the builders, public here as before)
    EnvFactory,
    ars_batch_metrics,
    ars_policy,
    check_workers,
    feeder_env_factory,
    make_evaluator,
    make_trainer,
    population_collector,
    ppo_parts,
    resolve_workers,
)
from derbench.algos.config import TrainConfig, run_identity, to_dict, to_toml
from derbench.algos.hooks import CheckpointHook, EvaluationHook, LogHook, ProgressHook
from derbench.algos.metricsfile import repair_from_checkpoint
from derbench.algos.resume import run_status
from derbench.algos.sizes import check_sizes
from derbench.algos.trainer import EpochTrainer
from derbench.cluster.connect import RaySettings, connect
from derbench.devices import check_device
from derbench.errors import DerbenchError, quoted
from derbench.files import write_text_atomic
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
    check_sizes(cfg, ray=ray is not None)  # before anything is built or written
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
        if status.kind == "done":  # nothing to train; its metrics are still checked
            repair_from_checkpoint(out_dir / "metrics.csv", status.checkpoint)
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
        raise DerbenchError(f"{path} does not fit this run ({quoted(err)})") from None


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
