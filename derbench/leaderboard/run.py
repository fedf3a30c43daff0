"""The leaderboard's driver: every (algorithm, task, seed) cell, the no-defence baselines, and
the tables with the machine and load they were measured on. The cells run here one after the
other, or as Ray tasks (:mod:`derbench.leaderboard.remote`); the baselines always run here."""

from __future__ import annotations

import dataclasses
import os
import platform
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from derbench.algos import registry
from derbench.algos.config import TASKS, TrainConfig
from derbench.envs.engine import REFERENCE
from derbench.files import write_json_atomic, write_text_atomic
from derbench.leaderboard.budgets import BUDGETS, Budget, budget_config
from derbench.leaderboard.cells import train_and_evaluate
from derbench.leaderboard.records import RECORD_VERSION, RunRecord, read_json
from derbench.leaderboard.remote import check_out_folder, default_workers, run_cells
from derbench.leaderboard.scores import EVAL_SEED, GEN_EPISODES, GEN_SEED, no_defense
from derbench.leaderboard.seal import is_sealed, seal_json
from derbench.leaderboard.table import format_markdown, summarize, write_csv, write_runs_csv
from derbench.machine import cpu_model
from derbench.manifest import write_manifest
from derbench.rundir import RunFolderLock, prepare_folder
from derbench.suites import MEMBERS

if TYPE_CHECKING:
    from derbench.cluster import Cluster, RaySettings

__all__ = ["LEADERBOARD_FILES", "machine_description", "run_leaderboard"]

#: The tables a leaderboard folder's manifest lists (with its ``baseline_<task>.json``).
LEADERBOARD_FILES = ("leaderboard.md", "leaderboard.csv", "leaderboard.json", "runs.csv")


def run_leaderboard(
    *,
    feeder: str = "ieee37",
    budget: Budget | str = "small",
    seeds: int | Sequence[int] = 3,
    out_dir: str | os.PathLike,
    algos: Sequence[str] | None = None,
    tasks: Sequence[str] = TASKS,
    eval_seed: int = EVAL_SEED,
    backend: str = "auto",
    overrides: Sequence[str] | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = print,
    force: bool = False,
    preset: str = "paper",
    ray: RaySettings | None = None,
) -> tuple[list[dict], dict[str, Path]]:
    """Train and evaluate every (algorithm, task, seed); write ``leaderboard.md`` / ``.csv``.

    ``out_dir`` is locked while it runs; ``force`` takes over stale locks and retrains run
    folders that cannot be reused. ``preset`` names the configuration (``"paper"`` or
    ``"derbench"``, :data:`derbench.algos.config.PRESETS`); use one folder per configuration.

    With ``ray`` (:class:`~derbench.cluster.RaySettings`) the cells run as Ray tasks, at most
    ``ray.workers`` at a time (default: this machine's CPUs; never more than the cells), into
    the same folders and with the same records; the cluster is joined (or a private one
    started) and checked before anything is written, and ``out_dir`` must be on a filesystem
    every node mounts at the same path (:mod:`derbench.leaderboard.remote`).

    Returns the summary rows and the written paths (``md``, ``csv``, ``runs_csv``).
    """
    budget = BUDGETS[budget] if isinstance(budget, str) else budget
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    algos = registry.names() if algos is None else tuple(algos)  # None: every registered one
    for a in algos:
        registry.get(a)  # an unknown name is one line listing the known ones
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; choose from {TASKS}")
    if not seed_list:
        raise ValueError("at least one seed is needed")
    if ray is not None:
        from derbench.cluster import connect

        cells = len(algos) * len(tasks) * len(seed_list)
        workers = min(ray.workers or default_workers(cells), cells)  # more could never run
        ray = dataclasses.replace(ray, workers=workers)
    with connect(ray) if ray is not None else nullcontext() as cluster:
        out_dir = prepare_folder(out_dir)
        if cluster is not None:  # the workers' working folder is not ours
            out_dir = out_dir.absolute()
        with RunFolderLock(folder=out_dir, force=force):
            return _run_leaderboard(
                feeder=feeder, budget=budget, seed_list=seed_list, out_dir=out_dir, algos=algos,
                tasks=tasks, eval_seed=eval_seed, backend=backend, overrides=overrides,
                progress=progress, log=log, force=force, preset=preset, cluster=cluster,
            )


def _run_leaderboard(
    *, feeder, budget: Budget, seed_list, out_dir: Path, algos, tasks, eval_seed, backend,
    overrides, progress, log, force, preset, cluster: Cluster | None = None,
) -> tuple[list[dict], dict[str, Path]]:
    say = log or (lambda _msg: None)
    t0 = time.perf_counter()
    if cluster is not None:  # before any work: a folder the nodes do not share fails here
        check_out_folder(out_dir, cluster.settings.worker_cpus)
    load_start = os.getloadavg()
    baselines: dict[str, dict] = {}
    for task in tasks:
        # the baseline runs on the env the runs' configs name (parsed as theirs are)
        cfg = budget_config(algos[0], task, budget, feeder=feeder, backend=backend,
                            overrides=overrides, preset=preset)
        baselines[task] = _baseline(out_dir / f"baseline_{task}.json", cfg, eval_seed)
        say(f"no defense {task}: reward {baselines[task]['reward']:.1f}")
    cells = [
        (budget_config(algo, task, budget, seed=seed, feeder=feeder, backend=backend,
                       overrides=overrides, preset=preset),
         out_dir / "runs" / f"{algo}_{task}_s{seed}")
        for task in tasks for algo in algos for seed in seed_list
    ]

    def done(rec: RunRecord) -> None:
        ep, wall = rec.convergence()
        say(
            f"{rec.algo} {rec.task} seed {rec.seed}: final reward {rec.final_reward:.1f} "
            f"(initial {rec.initial['reward']:.1f}), 95 % at epoch {ep} / {wall and round(wall)} s, "
            f"train {rec.train_wall_s:.0f} s"
        )

    if cluster is None:
        records = []
        for cfg, run_dir in cells:
            records.append(train_and_evaluate(cfg, out_dir=run_dir, eval_seed=eval_seed,
                                              progress=progress, force=force))
            done(records[-1])
    else:
        settings = cluster.settings
        records = run_cells(cells, workers=settings.workers, worker_cpus=settings.worker_cpus,
                            eval_seed=eval_seed, progress=progress, force=force, on_done=done)
    rows = summarize(records, baselines)
    meta = {
        "feeder": feeder,
        "configuration": preset,
        "budget": f"{budget.name} ({budget.description})" if budget.description else budget.name,
        "seeds": ", ".join(str(s) for s in seed_list),
        "evaluation": (
            f"8 fixed evaluation scenarios, evaluate(seed={eval_seed}) (in distribution); the same at "
            f"a 30 % share; fresh: {GEN_EPISODES} training-like scenarios at 25/35/45 %, "
            f"evaluate(scenarios='generalisation', seed={GEN_SEED}); generalisation suite: "
            f"{', '.join(MEMBERS)} (derbench.suites, seed {eval_seed}), its score the mean cut over "
            f"members; no-defence baseline on the same episodes"
        ),
        "machine": machine_description(),
        **({} if cluster is None else {"cells on Ray": (
            f"{cluster.settings.workers} task(s) at a time of {cluster.settings.worker_cpus:g} CPU, "
            f"{len(cluster.nodes)} node(s); the machine above ran the driver and baselines")}),
        "torch": f"{torch.__version__}, {torch.get_num_threads()} thread(s)",
        "engines": f"trained on {', '.join(sorted({cfg.backend for cfg, _ in cells}))}, scored on {REFERENCE}",
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "load average (1/5/15 min) at start / end": f"{_fmt_load(load_start)} / {_fmt_load(os.getloadavg())}",
        "leaderboard wall time": f"{time.perf_counter() - t0:.0f} s (reused runs count 0)",
    }
    paths = {
        "md": write_text_atomic(out_dir / "leaderboard.md", format_markdown(rows, meta=meta)),
        "csv": write_csv(rows, out_dir / "leaderboard.csv"),
        "runs_csv": write_runs_csv(records, out_dir / "runs.csv"),
    }
    write_json_atomic(out_dir / "leaderboard.json", {"meta": meta, "rows": rows})
    write_manifest(out_dir, [*LEADERBOARD_FILES, *(f"baseline_{t}.json" for t in tasks)], complete=True)
    return rows, paths


def _baseline(path: Path, cfg: TrainConfig, eval_seed: int) -> dict:
    """:func:`no_defense` of ``cfg``, cached in ``path`` for its evaluation seed, env and model."""
    key = {"feeder": cfg.feeder, "eval_seed": eval_seed, "backend": REFERENCE,
           "env": cfg.env_overrides(), "version": RECORD_VERSION}
    cached = read_json(path)  # torn, edited or foreign: recomputed
    if isinstance(cached, dict) and "summary" in cached and all(cached.get(k) == v for k, v in key.items()) \
            and is_sealed(cached):
        return cached["summary"]
    summary = no_defense(cfg, eval_seed=eval_seed)
    write_json_atomic(path, seal_json({**key, "summary": summary}))
    return summary


def _fmt_load(load: Sequence[float]) -> str:
    return "/".join(f"{x:.2f}" for x in load)


def machine_description() -> str:
    """The CPU model, core count and OS of this machine."""
    cpu = cpu_model()
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"

