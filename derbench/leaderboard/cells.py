"""One leaderboard cell: train a config into its run folder (resuming it), then evaluate it.

A cell's folder is the usual run folder plus ``initial.json`` (the initial policy's scores,
written before training), ``record.json`` (the finished :class:`RunRecord`, sealed) and
``manifest.json`` (:mod:`derbench.manifest`).
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

import torch

from derbench.algos.config import TrainConfig, to_dict
from derbench.algos.metricsfile import repair_from_checkpoint
from derbench.algos.resume import run_status
from derbench.algos.run import build_run, restore
from derbench.envs.engine import REFERENCE
from derbench.errors import DerbenchError
from derbench.files import write_json_atomic
from derbench.leaderboard.records import RunRecord, read_json, reusable_record, write_record
from derbench.leaderboard.scores import EVAL_SEED, scores
from derbench.manifest import RUN_MANIFEST, write_manifest
from derbench.rundir import RESULT_NAMES, RunFolderLock, clear_results, prepare_folder, results_in

__all__ = ["RUN_FILES", "learning_curve", "read_metrics", "train_and_evaluate"]

#: What a leaderboard run leaves in its folder.
RUN_FILES = (*RESULT_NAMES, "initial.json", "record.json")


def train_and_evaluate(
    cfg: TrainConfig,
    *,
    out_dir: str | os.PathLike,
    eval_seed: int = EVAL_SEED,
    progress: bool = False,
    logger=None,
    force: bool = False,
) -> RunRecord:
    """Train ``cfg`` into ``out_dir`` (resuming an interrupted run there), then evaluate it.

    Reuses ``out_dir/record.json`` when it belongs to the same config and evaluation seed.
    The folder is locked meanwhile. A run of this config interrupted before its first
    checkpoint starts again; a folder holding other results is refused unless ``force``
    (which clears them, and takes over a stale lock).
    """
    out_dir = prepare_folder(out_dir)
    cfg = cfg.resolved()  # trained on the concrete engine its record names
    with RunFolderLock(folder=out_dir, force=force):
        return _train_and_evaluate(cfg, out_dir, eval_seed=eval_seed, progress=progress,
                                   logger=logger, force=force)


def _train_and_evaluate(
    cfg: TrainConfig, out_dir: Path, *, eval_seed: int, progress: bool, logger, force: bool
) -> RunRecord:
    record_path = out_dir / "record.json"
    rec = reusable_record(record_path, cfg, eval_seed, force=force)
    if rec is not None:
        return rec
    if record_path.is_file():  # --force: retrain what cannot be reused
        clear_results(out_dir, RUN_FILES)
    t_run = time.perf_counter()
    initial_path = out_dir / "initial.json"
    # a budget fixes a cell's epochs: only the very same config continues
    status = run_status(out_dir, cfg, keep_epochs=True, force=force)
    initial = read_json(initial_path)
    # ours: this leaderboard started this config here (it wrote initial.json)
    ours = isinstance(initial, dict) and status.saved is not None
    resume = ours and status.kind != "new"
    if not resume:
        found = [*results_in(out_dir), *(["initial.json"] if initial_path.exists() else [])]
        if found and not ours and not force:
            raise DerbenchError(
                f"{out_dir} holds a run this leaderboard cannot continue ({', '.join(found)}); "
                "use another folder or pass --force to retrain it"
            )
        clear_results(out_dir, RUN_FILES)  # or ours without a checkpoint: nothing to continue
    trainer, curve_eval = build_run(cfg, out_dir=out_dir, logger=logger, progress=progress,
                                    write_config=not resume)  # on cfg's feeder and backend
    if resume:
        restore(trainer, status.checkpoint, out_dir / "checkpoint.pt")
        if status.kind == "done":  # trained, not recorded: no set-up checks its metrics
            repair_from_checkpoint(out_dir / "metrics.csv", status.checkpoint)
    else:
        policy = trainer.policy_module()
        curve_reward = curve_eval(policy)["eval/reward"] if curve_eval else None
        final = scores(policy, cfg, eval_seed=eval_seed)
        suites = final.pop("suites")
        initial = {"curve_reward": curve_reward, "final": final, "suites": suites}
        write_json_atomic(initial_path, initial)
    trainer.train()

    rows = read_metrics(out_dir / "metrics.csv")
    epochs, rewards, walls, wall, env_steps = learning_curve(rows, initial["curve_reward"], bool(curve_eval))
    final = scores(trainer.policy_module(), cfg, eval_seed=eval_seed)
    suites = final.pop("suites")
    rec = RunRecord(
        algo=cfg.algo,
        task=cfg.task,
        seed=cfg.seed,
        feeder=cfg.feeder,
        config=to_dict(cfg),
        curve_epochs=epochs,
        curve_reward=rewards,
        curve_wall_s=walls,
        epochs=len(rows),
        train_wall_s=wall,
        run_wall_s=time.perf_counter() - t_run,
        env_steps=env_steps,
        final=final,
        initial=initial["final"],
        eval_seed=eval_seed,
        out_dir=str(out_dir),
        extra={"torch_threads": torch.get_num_threads(), "backend": cfg.backend, "score_backend": REFERENCE,
               "loadavg_end": list(os.getloadavg())},
        suites=suites,
        initial_suites=initial.get("suites", {}),
    )
    write_record(record_path, rec)
    write_manifest(out_dir, RUN_MANIFEST, complete=True)
    return rec


def learning_curve(rows: list[dict[str, str]], initial_reward: float | None, evaluated: bool):
    """``(curve epochs, rewards, wall_s, train wall_s, env_steps)`` of a run's metrics rows: epoch
    0 (the initial policy, ``initial_reward``) and every evaluated epoch; no curve unless
    ``evaluated``."""
    epochs, rewards, walls = ([0], [initial_reward], [0.0]) if evaluated else ([], [], [])
    wall, env_steps = 0.0, 0
    for row in rows:
        wall += float(row["time/epoch_s"])
        env_steps = int(float(row["time/env_steps"]))
        if evaluated and row.get("eval/reward") not in (None, ""):
            epochs.append(int(row["epoch"]))
            rewards.append(float(row["eval/reward"]))
            walls.append(wall)
    return epochs, rewards, walls, wall, env_steps


def read_metrics(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return [row for row in csv.DictReader(fh) if row.get("epoch")]
