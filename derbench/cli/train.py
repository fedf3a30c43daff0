"""``derbench train``: train an algorithm of the registry (Adam-ARS, ARS, PPO, SAC) on a feeder task.

    derbench train --algo adam-ars --task oscillation --feeder ieee37 --epochs 100 --seed 0 \\
        --out runs/adam_ars_osc [--set noise=0.02 --set directions=16] [--config FILE]
    derbench train --resume runs/adam_ars_osc [--epochs 150]
    derbench train --algo adam-ars --task oscillation --out runs/osc --ray [HOST:PORT] --workers 4
    derbench train --algo adam-ars --task oscillation --out runs/osc --set backend=torch --device cuda

The run folder is locked while the run lasts (DIR/derbench.lock; a second process is refused
with the owner's pid). A fresh run refuses a folder that already holds results; --force
overwrites them, and also takes over a stale lock left by a killed run (with --resume:
continue it).

The config starts from the paper's values for the algorithm and task
(:func:`derbench.algos.config.paper_config`, read from ``derbench/configs/<task>.toml``) or
from ``--config FILE``; ``--feeder/--epochs/--seed`` and then every ``--set field=value`` (an
env field: ``--set env.s_u=0.5``) are applied on top, each type-checked. A resumed run reads
``DIR/config.toml``; only ``--epochs`` may change. The run is TorchRL's Trainer
(:func:`derbench.algos.run.make_trainer`); ``recipes/<algo>.py`` write the same loop out.

``--ray`` runs the rollouts on a Ray cluster (a private one on this machine without an
address): ARS's population split over ``--workers`` actors, the same run bit for bit; PPO's
episodes by TorchRL's RayCollector. A resumed ARS run may use other workers and stays the
same run; PPO's draws depend on the worker count, so resume it with the same --workers
(the project's docs/scale-out.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from derbench.algos import registry
from derbench.algos.config import (
    TASKS,
    TrainConfig,
    apply_overrides,
    load_toml,
    paper_config,
    read_toml,
)
from derbench.cli.common import (
    add_device_argument,
    add_ray_arguments,
    epochs_arg,
    feeder_arg,
    ray_settings,
    seed_arg,
)
from derbench.errors import DerbenchError
from derbench.rundir import RunFolderLock, guard_results, prepare_folder

__all__ = ["add_arguments", "build_config", "register", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the training options."""
    parser.add_argument("--algo", choices=sorted(registry.names()),
                        help="training algorithm (required unless --resume or a --config naming one)")
    parser.add_argument(
        "--task", choices=TASKS, help="attack to defend against (required unless --resume)"
    )
    parser.add_argument("--feeder", type=feeder_arg,
                        help="feeder name, any case (default: the config's, ieee37)")
    parser.add_argument(
        "--epochs", type=epochs_arg,
        help="number of epochs (a resumed run may raise it; default: the config's)"
    )
    parser.add_argument("--seed", type=seed_arg, help="random seed, 0..2**32-1 (default 0)")
    parser.add_argument(
        "--out", type=Path, help="run folder: config.toml, metrics.csv, checkpoint.pt, policy.pt (required unless --resume)"
    )
    parser.add_argument(
        "--resume", type=Path, metavar="DIR",
        help="continue the run in DIR where it stopped (default: a new run)"
    )
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="TOML config: a flat file (env fields in an [env] table), or one with an [<algo>] "
        "table (as derbench/configs/<task>.toml in the package; default: the paper's values for "
        "--algo and --task)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override one config field (repeatable), e.g. --set directions=16; env fields as "
        "--set env.attack_share=0.3 (default: none)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="overwrite a run folder that holds results; take over a stale lock",
    )
    add_ray_arguments(parser, what="the rollouts")
    add_device_argument(parser, what="the envs, the policy and the learner")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--logger",
        choices=("csv", "rerun", "tensorboard", "mlflow", "wandb"),
        default="csv",
        help="where training scalars go besides metrics.csv, under its names, one step per epoch: "
        "torchrl's CSVLogger (DIR/logs), rerun (DIR/train_run.rrd; with --spawn / --connect also "
        "live), TensorBoard (DIR/tensorboard), MLflow (DIR/mlflow.db) or W&B offline (DIR/wandb); "
        "the last three are extras, e.g. pip install 'derbench[tensorboard]' (default: csv)",
    )
    parser.add_argument("--spawn", action="store_true", help="with --logger rerun: start a viewer")
    parser.add_argument("--connect", metavar="ADDR",
                        help="with --logger rerun: stream to a viewer at ADDR (default: none)")


def _from_file(path: Path, algo: str | None, task: str | None) -> TrainConfig:
    """The config of ``--config FILE``: its ``[<algo>]`` table, or the whole (flat) file, whose
    ``algo`` field stands in for ``--algo``; ``--task`` replaces its task."""
    data = read_toml(path)
    named = data.get("algo") if isinstance(data.get("algo"), str) else None
    algo = algo or named
    if algo is None:
        raise DerbenchError(f"--algo is required ({path} names no algorithm)")
    if named is not None and named != algo:
        raise DerbenchError(f"--algo {algo} does not match {path}, a config for {named}")
    if isinstance(data.get(algo), dict):
        cfg = load_toml(path, section=algo, algo=algo)
    elif any(isinstance(v, dict) for k, v in data.items() if k != "env"):  # [env] is a field
        tables = sorted(k for k, v in data.items() if isinstance(v, dict))
        raise DerbenchError(f"{path} has no [{algo}] table (tables: {tables})")
    else:
        cfg = load_toml(path, algo=algo)
    return cfg if task is None else apply_overrides(cfg, {"task": task})


def build_config(args: argparse.Namespace) -> tuple[TrainConfig, Path, bool]:
    """``(config, out_dir, resume)`` from the parsed options; bad input raises ValueError."""
    if args.resume is not None:
        if args.out is not None and args.out.resolve() != args.resume.resolve():
            raise DerbenchError(f"--out {args.out} and --resume {args.resume} name different folders")
        saved = args.resume / "config.toml"
        if not saved.is_file():
            raise FileNotFoundError(f"cannot resume: {saved} does not exist")
        cfg = load_toml(saved)
        if args.algo is not None and args.algo != cfg.algo:
            raise DerbenchError(
                f"--algo {args.algo} does not match the run in {args.resume} ({cfg.algo})"
            )
        given = {"task": args.task, "feeder": args.feeder, "seed": args.seed}
        changed = {k: v for k, v in given.items() if v is not None and v != getattr(cfg, k)}
        if changed or args.overrides or args.config is not None:
            raise DerbenchError(
                "a resumed run keeps its config; only --epochs may be given "
                f"(got {', '.join([*(f'--{k}' for k in changed), *(['--set'] if args.overrides else []), *(['--config'] if args.config else [])])})"
            )
        if args.epochs is not None:
            cfg = apply_overrides(cfg, {"epochs": args.epochs})
        return cfg, args.resume, True

    if args.algo is None and args.config is None:
        raise DerbenchError(f"--algo is required ({', '.join(registry.names())})")
    if args.out is None:
        raise DerbenchError("--out DIR is required")
    if args.config is not None:
        cfg = _from_file(args.config, args.algo, args.task)
    else:
        if args.task is None:
            raise DerbenchError("--task is required (oscillation or imbalance)")
        cfg = paper_config(args.algo, args.task)
    direct = {
        k: v
        for k, v in {"feeder": args.feeder, "epochs": args.epochs, "seed": args.seed}.items()
        if v is not None
    }
    if direct:
        cfg = apply_overrides(cfg, direct)
    if args.overrides:
        cfg = apply_overrides(cfg, args.overrides)
    return cfg, args.out, False


def make_logger(args: argparse.Namespace, out_dir: Path, resume: bool = False):
    """None (the trainer's CSVLogger), a rerun-backed torchrl logger or a tracker
    (:mod:`derbench.algos.tracking`; ``resume`` continues its run and step count)."""
    kind = getattr(args, "logger", "csv")
    if kind != "rerun" and (getattr(args, "spawn", False) or getattr(args, "connect", None)):
        raise DerbenchError("--spawn / --connect need --logger rerun")
    if kind == "csv":
        return None
    if kind != "rerun":
        from derbench.algos.tracking import make_tracker

        return make_tracker(kind, out_dir, resume=resume)
    from derbench.viz.logger import RerunLogger

    return RerunLogger(exp_name="train_run", log_dir=out_dir, spawn=args.spawn, connect=args.connect)


def run(args: argparse.Namespace) -> int:
    from derbench.algos.run import resolve_workers
    from derbench.algos.sizes import check_sizes
    from derbench.cluster import connect
    from derbench.devices import check_device

    cfg, out_dir, resume = build_config(args)
    ray = ray_settings(args)
    check_device(args.device, ray)  # before anything is written or joined
    check_sizes(cfg.resolved(args.device), ray=ray is not None)  # limits: before --out exists
    if getattr(args, "logger", "csv") not in ("csv", "rerun"):
        from derbench.algos.tracking import require_extra

        require_extra(args.logger)  # a missing extra: one line, before the folder is made
    if ray is None:
        return _run(args, cfg, out_dir, resume, None)
    ray = resolve_workers(cfg, ray)
    # joined and checked (address, CPUs, derbench on every node) before the folder exists;
    # train() then uses this connection
    with connect(ray):
        return _run(args, cfg, out_dir, resume, ray)


def _run(args: argparse.Namespace, cfg, out_dir, resume: bool, ray) -> int:
    from derbench.algos.run import train

    force = getattr(args, "force", False)
    out_dir = prepare_folder(out_dir, option="--resume" if resume else "--out")
    # Own the folder before the logger writes into it; train() takes the same lock again.
    with RunFolderLock(folder=out_dir, force=force):
        if not resume:
            guard_results(out_dir, force=force)
        logger = make_logger(args, out_dir, resume)
        try:
            metrics = train(cfg, out_dir=out_dir, resume=resume, force=force,
                            progress=not args.no_progress, logger=logger, ray=ray,
                            device=args.device)
        finally:
            if logger is not None:
                logger.shutdown()  # writes the recording's footer
    if logger is not None and args.logger == "rerun":
        print(f"training scalars recorded in {out_dir / 'train_run.rrd'} (open with: rerun {out_dir / 'train_run.rrd'})")
    elif logger is not None:
        from derbench.algos.tracking import tracked_at

        print(f"training scalars recorded in {tracked_at(args.logger, out_dir)}")
    if metrics:
        shown = ", ".join(
            f"{k}={metrics[k]:.4g}" for k in ("train/reward", "eval/reward") if k in metrics
        )
        print(
            f"{cfg.algo} {cfg.task}: {int(metrics['epoch'])} epochs done ({shown}); policy: {out_dir / 'policy.pt'}"
        )
    else:
        print(f"{out_dir}: already trained for {cfg.epochs} epochs; nothing to do")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train " + ", ".join(a.title for a in registry.algorithms()),
        description=__doc__,
    )
    add_arguments(parser)
    parser.set_defaults(func=run)
