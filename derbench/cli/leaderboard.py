"""``derbench leaderboard``: train every algorithm on every task and tabulate the results.

    derbench leaderboard --feeder ieee37 --budget small --seeds 3 --out runs/leaderboard
    derbench leaderboard --budget paper --seeds 5 --out runs/lb_paper --algos adam-ars ars
    derbench leaderboard --budget small --seeds 1 --tasks oscillation --epochs 5 --out /tmp/lb
    derbench leaderboard --budget paper --seeds 5 --out /shared/lb --ray HEAD:6379 --workers 16

Trains every registered algorithm (Adam-ARS, ARS, PPO, SAC: the paper's hyperparameters, SAC's
derbench's; the budget fixes the epochs) on
the oscillation and imbalance tasks, one run per seed ``0..K-1`` under ``DIR/runs/``,
evaluates every final policy and the no-defence baseline on the fixed 8-scenario evaluation
set, and writes ``DIR/leaderboard.md``, ``DIR/leaderboard.csv`` (one row per algorithm and
task) and ``DIR/runs.csv`` (one row per run). Running it again reuses finished runs and
resumes interrupted ones. The columns are defined in the project's ``docs/leaderboard.md``.

DIR and every run folder are locked while in use (``derbench.lock``); ``--force`` takes over
a stale lock left by a killed leaderboard and retrains a run folder it cannot reuse.

``--ray`` trains and evaluates the runs as Ray tasks, K at a time (``--workers``), on a private
cluster on this machine or on the cluster at ADDRESS; the baselines and tables are made here.
The records and tables are the same as without it, and a re-run, with or without ``--ray``,
reuses and resumes the runs. On a cluster of several machines DIR must be on a filesystem
every node mounts at the same path (checked before any run is sent).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from derbench.cli.common import (
    add_ray_arguments,
    epochs_arg,
    feeder_arg,
    ray_settings,
    seed_arg,
    seeds_arg,
    threads_arg,
)
from derbench.envs.engine import CHOICES


def register(subparsers: argparse._SubParsersAction) -> None:
    from derbench.algos.config import ALGOS, PRESETS, TASKS
    from derbench.leaderboard import BUDGETS, EVAL_SEED
    from derbench.leaderboard.budgets import DEFAULT_BUDGET

    p = subparsers.add_parser(
        "leaderboard",
        help="train every algorithm on every task and write a leaderboard table",
        description=__doc__,
    )
    p.add_argument("--feeder", type=feeder_arg, default="ieee37", help="feeder name, any case")
    p.add_argument("--budget", choices=sorted(BUDGETS), default=DEFAULT_BUDGET,
                   help="training budget: " + "; ".join(f"{b.name}: {b.description}" for b in BUDGETS.values()))
    p.add_argument("--seeds", type=seeds_arg, default=3, metavar="K", help="seeds 0..K-1 per algorithm and task (default 3)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS), help="algorithms (default: all)")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="tasks (default: both)")
    p.add_argument("--eval-seed", type=seed_arg, default=EVAL_SEED,
                   help=f"evaluate() seed of the final evaluations (default {EVAL_SEED})")
    p.add_argument("--epochs", type=epochs_arg, default=None, help="override the budget's epochs (every algorithm; default: the budget's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field of every run (repeatable; default: none)")
    p.add_argument("--backend", choices=CHOICES, default="auto", metavar="ENGINE",
                   help="engine of the training runs: 'auto' (default: the fastest present), 'compiled', "
                        "'torch' or 'opendss'; every score is computed on the reference engine, 'opendss'")
    p.add_argument("--preset", choices=PRESETS, default="paper",
                   help="named configuration: the paper's hyperparameters, or derbench's "
                        "(derbench/configs/derbench.toml in the package, on top of them); one --out per "
                        "configuration")
    p.add_argument("--threads", type=threads_arg, default=None,
                   help="torch intra-op threads (default: derbench's, 1 or $DERBENCH_THREADS)")
    p.add_argument("--progress", action="store_true", help="a progress bar per run")
    p.add_argument("--force", action="store_true",
                   help="take over stale locks; retrain run folders that cannot be reused")
    add_ray_arguments(p, what="the leaderboard's runs", units="the runs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from derbench.leaderboard import run_leaderboard

    ray = ray_settings(args)  # --workers without --ray, or no extra: before anything else
    if args.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    overrides = list(args.overrides)
    if args.epochs is not None:
        if args.epochs < 1:
            raise ValueError(f"--epochs must be >= 1, got {args.epochs}")
        overrides.append(f"epochs={args.epochs}")
    rows, paths = run_leaderboard(
        feeder=args.feeder, budget=args.budget, seeds=args.seeds, out_dir=args.out,
        algos=args.algos, tasks=args.tasks, eval_seed=args.eval_seed, backend=args.backend,
        overrides=overrides, progress=args.progress, force=args.force, preset=args.preset,
        ray=ray,
    )
    print(paths["md"].read_text())
    print(f"wrote {paths['md']}, {paths['csv']} and {paths['runs_csv']}")
    return 0
