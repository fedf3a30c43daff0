"""The leaderboard: train every algorithm on every task, evaluate, and tabulate.

    derbench leaderboard --feeder ieee37 --budget small --seeds 3 --out runs/leaderboard

For each algorithm (Adam-ARS, ARS, PPO), task (oscillation, imbalance) and seed ``0..K-1``
one run is trained with the paper's hyperparameters (:func:`derbench.algos.paper_config`, or
derbench's named configuration, :func:`derbench.algos.config.preset_config`)
for the budget's number of epochs, into ``DIR/runs/<algo>_<task>_s<seed>/`` (the usual run
folder: ``config.toml``, ``metrics.csv``, ``checkpoint.pt``, ``policy.pt``) plus
``record.json`` (this module's summary of the run). A finished run is reused when the
leaderboard is run again, an interrupted one resumes from its checkpoint.

What is measured (all on the fixed 8-scenario evaluation set: attack share 10/20/30/40 % x
2 profile windows that lie between the training windows):

* the **learning curve**: the deterministic policy's evaluation reward every ``eval_every``
  epochs (the trainer's evaluation, scenario seeds ``0..7``) and at epoch 0 (the initial
  policy: for ARS the zero policy, i.e. no defence; for PPO its random initialisation),
  against the cumulative wall time of the training epochs (evaluation time excluded);
* the **final evaluation** of the last policy with :func:`derbench.evaluation.evaluate` at
  ``eval_seed`` (scenario seeds ``8 eval_seed + k``: the same 8 scenarios with inverter
  delays no training run and no curve evaluation drew), and the no-defence baseline on the
  very same episodes.

Definitions used in the table (see ``docs/leaderboard.md``):

* ``VO max`` / ``VI max``: per episode, the maximum over the attack window (controlled
  seconds 200..700) of the feeder's worst VO / VI of each second (the largest over all
  monitored nodes / three-phase buses); averaged over the 8 episodes. ``VO mean`` /
  ``VI mean`` use the mean over the attack window instead of the maximum.
* ``cut``: ``100 * (1 - policy / no defence)`` of those averages (positive is better).
* ``epochs to 95 %``: the first evaluated epoch whose curve reward reaches
  ``R0 + 0.95 (R_final - R0)`` (``R0`` the epoch-0 reward, ``R_final`` the curve's last
  value), i.e. 95 % of the improvement the run finally made; ``wall to 95 %`` is the
  cumulative training wall time up to that epoch.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch

from derbench.algos.config import (
    ALGOS,
    TASKS,
    TrainConfig,
    apply_overrides,
    preset_config,
    to_dict,
    to_toml,
)
from derbench.algos.run import build_run, feeder_env_factory, restore, resume_state
from derbench.errors import DerbenchError
from derbench.evaluation import evaluate
from derbench.files import write_json_atomic, write_text_atomic
from derbench.rundir import RESULT_NAMES, RunFolderLock, clear_results, prepare_folder, results_in

__all__ = [
    "ALGOS",
    "BUDGETS",
    "EVAL_SEED",
    "TASKS",
    "Budget",
    "RunRecord",
    "budget_config",
    "convergence",
    "format_markdown",
    "no_defense",
    "run_leaderboard",
    "summarize",
    "train_and_evaluate",
    "write_csv",
]

EVAL_SEED = 1000
"""``evaluate(seed=...)`` of the final evaluations: scenario seeds 8000..8007, never drawn in
training (random 'train' scenarios) nor by the trainer's curve evaluation (seeds 0..7)."""
GEN_SEED = 2000
"""``evaluate(seed=...)`` of the generalisation suite: 16 fresh training-like scenarios (random
window, load, PV, regulator) at the shares 25 / 35 / 45 % that the evaluation set does not
hold; scenario seeds 32000..32015, never drawn in training."""
GEN_EPISODES = 16
METRIC_KEYS = (
    "vo_attack_max", "vo_attack_mean", "vo_steady_max", "vo_steady_mean",
    "vi_attack_max", "vi_attack_mean", "vi_steady_max", "vi_steady_mean",
)
SUITES = ("share30", "generalisation")
"""Evaluations beside the fixed set: 'share30' (its 8 scenarios, every share 30 %, the
paper's figures) and 'generalisation' (see :data:`GEN_SEED`)."""
RECORD_VERSION = 3  # 2: PyCIGAR-faithful model (issue 8), steady-state metrics, suites; 3: tap control


@dataclass(frozen=True)
class Budget:
    """How long each algorithm trains: ``epochs[algo]``, evaluated every ``eval_every`` epochs."""

    name: str
    epochs: dict[str, int]
    eval_every: int
    description: str = ""


BUDGETS: dict[str, Budget] = {
    "small": Budget(
        "small",
        epochs={"adam-ars": 30, "ars": 30, "ppo": 60},
        eval_every=3,
        description="a CPU-sized run: 30 epochs of ARS / Adam-ARS (16 or 32 episodes each), "
        "60 of PPO (8 episodes each), evaluated every 3 epochs",
    ),
    "paper": Budget(
        "paper",
        epochs={"adam-ars": 100, "ars": 100, "ppo": 300},
        eval_every=5,
        description="the paper's horizon: 100 epochs of ARS / Adam-ARS, 300 of PPO (the paper: "
        "ARS converges in ~80 epochs, PPO needs > 3x as many), evaluated every 5 epochs",
    ),
}


def budget_config(
    algo: str,
    task: str,
    budget: Budget | str,
    *,
    seed: int = 0,
    feeder: str = "ieee37",
    backend: str = "opendss",
    overrides: dict[str, Any] | Sequence[str] | None = None,
    preset: str = "paper",
) -> TrainConfig:
    """The named configuration ``preset`` (``"paper"``: the paper's hyperparameters) for
    ``algo`` on ``task`` with the budget's epochs and evaluation period.

    ``overrides`` (a dict or ``field=value`` strings) are applied last.
    """
    budget = BUDGETS[budget] if isinstance(budget, str) else budget
    cfg = preset_config(
        preset,
        algo,
        task,
        epochs=budget.epochs[algo],
        eval_every=budget.eval_every,
        seed=int(seed),
        feeder=feeder,
        backend=backend,
        checkpoint_every=max(1, budget.eval_every),
    )
    if overrides:
        cfg = apply_overrides(cfg, overrides if isinstance(overrides, dict) else list(overrides))
    return cfg


# ----------------------------------------------------------------------------- runs
@dataclass
class RunRecord:
    """One trained run: its learning curve, cost and final evaluation."""

    algo: str
    task: str
    seed: int
    feeder: str
    config: dict
    curve_epochs: list[int]  # 0 (the initial policy) and each evaluated epoch; [] if eval_every=0
    curve_reward: list[float]
    curve_wall_s: list[float]  # cumulative training wall time at each curve point
    epochs: int
    train_wall_s: float  # sum of the training epochs' wall time (no evaluation)
    run_wall_s: float  # everything: training, curve evaluations, checkpoints, final evaluation
    env_steps: int
    final: dict  # summary of evaluate() on the final policy at eval_seed
    initial: dict  # the same for the initial policy
    eval_seed: int
    out_dir: str
    version: int = RECORD_VERSION
    extra: dict = field(default_factory=dict)
    suites: dict = field(default_factory=dict)  # final policy: SUITES name -> summary
    initial_suites: dict = field(default_factory=dict)

    @property
    def final_reward(self) -> float:
        return float(self.final["reward"])

    def convergence(self, fraction: float = 0.95) -> tuple[int | None, float | None]:
        return convergence(self.curve_epochs, self.curve_reward, self.curve_wall_s, fraction)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> RunRecord:
        return cls(**data)


def convergence(
    epochs: Sequence[int],
    rewards: Sequence[float],
    wall_s: Sequence[float] | None = None,
    fraction: float = 0.95,
) -> tuple[int | None, float | None]:
    """``(epoch, wall_s)`` at which a curve first reaches ``fraction`` of its final improvement.

    The threshold is ``r[0] + fraction * (r[-1] - r[0])``; ``(None, None)`` when the curve did
    not improve (``r[-1] <= r[0]``) or has fewer than two points.
    """
    if len(epochs) != len(rewards) or (wall_s is not None and len(wall_s) != len(epochs)):
        raise ValueError("epochs, rewards and wall_s must have the same length")
    if len(rewards) < 2 or not rewards[-1] > rewards[0]:
        return None, None
    threshold = rewards[0] + fraction * (rewards[-1] - rewards[0])
    for k, r in enumerate(rewards):
        if r >= threshold:
            return int(epochs[k]), (float(wall_s[k]) if wall_s is not None else None)
    return int(epochs[-1]), (float(wall_s[-1]) if wall_s is not None else None)  # pragma: no cover


def _summary(result) -> dict:
    keep = ("reward", "reward_std", *METRIC_KEYS, *(f"{k}_std" for k in METRIC_KEYS))
    # a metric no episode has a value for (every row failed) stays None (strict JSON null)
    out = {k: None if result.summary[k] is None else float(result.summary[k]) for k in keep}
    out["converged"] = bool(result.summary["converged"])
    out["episodes"] = int(result.summary["episodes"])
    return out


def no_defense(
    feeder: str, task: str, *, eval_seed: int = EVAL_SEED, backend: str = "opendss",
    regulator: str | None = None,
) -> dict:
    """The no-defence baseline's summary on the evaluation episodes of ``eval_seed``, with
    the :data:`SUITES` summaries under ``"suites"``."""
    env = {} if regulator is None else {"regulator": regulator}
    out = _summary(
        evaluate(None, feeder=feeder, task=task, episodes=8, seed=eval_seed, backend=backend, **env)
    )
    out["suites"] = suite_summaries(None, feeder=feeder, task=task, eval_seed=eval_seed, backend=backend,
                                    regulator=regulator)
    return out


def suite_summaries(
    policy, *, feeder: str, task: str, eval_seed: int, backend: str, regulator: str | None = None
) -> dict:
    """``policy`` (None: no defence) on every suite of :data:`SUITES`."""
    common = dict(feeder=feeder, task=task, backend=backend)
    if regulator is not None:
        common["regulator"] = regulator
    return {
        "share30": _summary(evaluate(policy, episodes=8, seed=eval_seed, attack_share=0.3, **common)),
        "generalisation": _summary(evaluate(
            policy, episodes=GEN_EPISODES, seed=GEN_SEED, scenarios="generalisation", **common
        )),
    }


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
    with RunFolderLock(folder=out_dir, force=force):
        return _train_and_evaluate(cfg, out_dir, eval_seed=eval_seed, progress=progress,
                                   logger=logger, force=force)


#: What a leaderboard run leaves in its folder.
RUN_FILES = (*RESULT_NAMES, "initial.json", "record.json")


def _train_and_evaluate(
    cfg: TrainConfig, out_dir: Path, *, eval_seed: int, progress: bool, logger, force: bool
) -> RunRecord:
    record_path = out_dir / "record.json"
    if force and record_path.is_file() and _reusable(record_path, cfg, eval_seed) is None:
        clear_results(out_dir, RUN_FILES)  # --force: retrain what cannot be reused
    if record_path.is_file():
        try:
            rec = RunRecord.from_json(json.loads(record_path.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
            rec = None
        if rec is not None and rec.version != RECORD_VERSION:
            raise DerbenchError(
                f"{out_dir} holds a run of an older model (record version {rec.version}, now "
                f"{RECORD_VERSION}); its numbers no longer hold: use another folder"
            )
        if rec is not None and rec.config == to_dict(cfg) and rec.eval_seed == eval_seed:
            return rec
        raise DerbenchError(
            f"{out_dir} holds a different run (config or evaluation seed); use another folder "
            "or pass --force to retrain it"
        )
    t_run = time.perf_counter()
    factory = feeder_env_factory(cfg)  # cfg.backend's power flow
    checkpoint = out_dir / "checkpoint.pt"
    initial_path = out_dir / "initial.json"
    config_path = out_dir / "config.toml"
    # ours: this leaderboard started this config here (it wrote initial.json)
    ours = (
        isinstance(_read_json(initial_path), dict)
        and config_path.is_file()
        and config_path.read_text() == to_toml(cfg)
    )
    resume = ours and checkpoint.is_file()
    if not resume:
        found = [*results_in(out_dir), *(["initial.json"] if initial_path.exists() else [])]
        if found and not ours and not force:
            raise DerbenchError(
                f"{out_dir} holds a run this leaderboard cannot continue ({', '.join(found)}); "
                "use another folder or pass --force to retrain it"
            )
        clear_results(out_dir, RUN_FILES)  # or ours without a checkpoint: nothing to continue
    else:
        _, state = resume_state(cfg, out_dir)  # the same config, a checkpoint of this run
    trainer, curve_eval = build_run(cfg, out_dir=out_dir, env_factory=factory, logger=logger,
                                    progress=progress, write_config=not resume)
    algorithm = trainer.algorithm
    if resume:
        initial = json.loads(initial_path.read_text())
    else:
        policy = algorithm.policy_module()
        initial = {
            "curve_reward": curve_eval(policy)["eval/reward"] if curve_eval else None,
            "final": _summary(_evaluate(policy, cfg, eval_seed)),
            "suites": _suites(policy, cfg, eval_seed),
        }
        write_json_atomic(initial_path, initial)
    if resume:
        restore(trainer, state, checkpoint)
    trainer.train()

    rows = _read_metrics(out_dir / "metrics.csv")
    # the learning curve: epoch 0 (the initial policy) and every evaluated epoch; none without
    epochs, rewards, walls = ([0], [initial["curve_reward"]], [0.0]) if curve_eval else ([], [], [])
    wall, env_steps = 0.0, 0
    for row in rows:
        wall += float(row["time/epoch_s"])
        env_steps = int(float(row["time/env_steps"]))
        if curve_eval and row.get("eval/reward") not in (None, ""):
            epochs.append(int(row["epoch"]))
            rewards.append(float(row["eval/reward"]))
            walls.append(wall)
    final = _summary(_evaluate(algorithm.policy_module(), cfg, eval_seed))
    suites = _suites(algorithm.policy_module(), cfg, eval_seed)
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
        extra={"torch_threads": torch.get_num_threads(), "backend": cfg.backend,
               "loadavg_end": list(os.getloadavg())},
        suites=suites,
        initial_suites=initial.get("suites", {}),
    )
    write_json_atomic(record_path, rec.to_json())
    return rec


def _evaluate(policy, cfg: TrainConfig, eval_seed: int):
    return evaluate(
        policy, feeder=cfg.feeder, task=cfg.task, episodes=8, seed=eval_seed,
        backend=cfg.backend, **cfg.env_overrides(),
    )


def _suites(policy, cfg: TrainConfig, eval_seed: int) -> dict:
    return suite_summaries(policy, feeder=cfg.feeder, task=cfg.task, eval_seed=eval_seed,
                           backend=cfg.backend, regulator=cfg.env.get("regulator"))


def _reusable(record_path: Path, cfg: TrainConfig, eval_seed: int) -> RunRecord | None:
    """The record at ``record_path`` when it is this model's run of ``cfg`` at ``eval_seed``."""
    data = _read_json(record_path)
    try:
        rec = RunRecord.from_json(data) if isinstance(data, dict) else None
    except TypeError:
        return None
    ok = (rec is not None and rec.version == RECORD_VERSION and rec.config == to_dict(cfg)
          and rec.eval_seed == eval_seed)
    return rec if ok else None


def _read_json(path: Path):
    """The JSON in ``path``, or None when it is missing or unreadable (torn, foreign)."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def _read_metrics(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return [row for row in csv.DictReader(fh) if row.get("epoch")]


# ------------------------------------------------------------------------- the table
def _mean_std(values: Iterable[float | None]) -> tuple[float, float, int]:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return float("nan"), float("nan"), 0
    std = statistics.pstdev(vals) if len(vals) > 1 else 0.0
    return statistics.fmean(vals), std, len(vals)


def cut_pct(policy: float, base: float) -> float:
    """The reduction of ``policy`` against no defence's ``base``, in percent (NaN if base <= 0)."""
    return 100.0 * (1.0 - policy / base) if base > 0 else float("nan")


def summarize(records: Sequence[RunRecord], baselines: dict[str, dict]) -> list[dict]:
    """One row per (task, algorithm) plus a ``no defense`` row per task (plain numbers).

    ``baselines[task]`` is :func:`no_defense`'s summary. Means and stds are over seeds.
    """
    rows: list[dict] = []
    tasks = [t for t in TASKS if any(r.task == t for r in records) or t in baselines]
    for task in tasks:
        if task in baselines:
            base = baselines[task]
            row = {"task": task, "algorithm": "no defense", "seeds": 0,
                   "reward_mean": base["reward"], "reward_std": 0.0}
            for key in METRIC_KEYS:
                row[f"{key}_mean"], row[f"{key}_std"], row[f"{key}_cut_pct"] = base[key], 0.0, 0.0
            for suite, summary in base.get("suites", {}).items():
                for key in SUITE_KEYS:
                    row[f"{suite}_{key}_mean"], row[f"{suite}_{key}_std"] = summary[key], 0.0
                    row[f"{suite}_{key}_cut_pct"] = 0.0
            rows.append(row)
        for algo in ALGOS:
            group = [r for r in records if r.task == task and r.algo == algo]
            if not group:
                continue
            row = {"task": task, "algorithm": algo, "seeds": len(group)}
            row["reward_mean"], row["reward_std"], _ = _mean_std(r.final_reward for r in group)
            for key in METRIC_KEYS:
                mean, std, _ = _mean_std(r.final[key] for r in group)
                row[f"{key}_mean"], row[f"{key}_std"] = mean, std
                base = baselines.get(task, {}).get(key)
                row[f"{key}_cut_pct"] = cut_pct(mean, base) if base is not None else float("nan")
            for suite in SUITES:
                suite_base = baselines.get(task, {}).get("suites", {}).get(suite, {})
                for key in SUITE_KEYS:
                    mean, std, _ = _mean_std(r.suites.get(suite, {}).get(key) for r in group)
                    row[f"{suite}_{key}_mean"], row[f"{suite}_{key}_std"] = mean, std
                    base = suite_base.get(key)
                    row[f"{suite}_{key}_cut_pct"] = cut_pct(mean, base) if base is not None else float("nan")
                # the worst seed's cut: the claims are over seeds
                for key in ("vo_attack_mean", "vi_attack_mean"):
                    values = [r.suites.get(suite, {}).get(key) for r in group]
                    cuts = [cut_pct(v, suite_base[key]) for v in values
                            if v is not None and suite_base.get(key) is not None]
                    row[f"{suite}_{key}_cut_min_pct"] = min(cuts) if cuts else float("nan")
            conv = [r.convergence() for r in group]
            row["epochs_to_95_mean"], row["epochs_to_95_std"], n = _mean_std(c[0] for c in conv)
            row["wall_to_95_s_mean"], row["wall_to_95_s_std"], _ = _mean_std(c[1] for c in conv)
            row["converged_runs"] = n
            row["curve_reward_final_mean"], _, _ = _mean_std(
                r.curve_reward[-1] if r.curve_reward else None for r in group
            )
            row["epochs"] = max(r.epochs for r in group)
            row["env_steps"] = max(r.env_steps for r in group)
            row["train_wall_s_mean"], row["train_wall_s_std"], _ = _mean_std(
                r.train_wall_s for r in group
            )
            rows.append(row)
    return rows


SUITE_KEYS = ("vo_attack_mean", "vo_steady_max", "vi_attack_mean", "vi_steady_max")
CSV_COLUMNS = (
    "task", "algorithm", "seeds", "reward_mean", "reward_std",
    *(f"{k}_{s}" for k in METRIC_KEYS for s in ("mean", "std", "cut_pct")),
    *(f"{suite}_{k}_{s}" for suite in SUITES for k in SUITE_KEYS for s in ("mean", "std", "cut_pct")),
    "epochs_to_95_mean", "epochs_to_95_std", "wall_to_95_s_mean", "wall_to_95_s_std",
    "converged_runs", "epochs", "env_steps", "train_wall_s_mean", "train_wall_s_std",
)


def write_csv(rows: Sequence[dict], path: str | os.PathLike) -> Path:
    """The summary rows as CSV (columns :data:`CSV_COLUMNS`; empty where not applicable)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _csv_value(row.get(k)) for k in CSV_COLUMNS})
    return write_text_atomic(path, buf.getvalue())


def _csv_value(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def _pm(mean: float, std: float, fmt: str, seeds: int) -> str:
    if not math.isfinite(mean):
        return "—"
    return f"{mean:{fmt}} ± {std:{fmt}}" if seeds > 1 else f"{mean:{fmt}}"


def _metric_cell(row: dict, key: str, scale: float, fmt: str) -> str:
    if f"{key}_mean" not in row:
        return "—"
    mean, std, seeds = row[f"{key}_mean"], row[f"{key}_std"], row["seeds"]
    cell = _pm(mean * scale, std * scale, fmt, seeds)
    if row["algorithm"] != "no defense" and math.isfinite(row[f"{key}_cut_pct"]):
        cell += f" ({row[f'{key}_cut_pct']:.0f} %)"
    return cell


def format_markdown(rows: Sequence[dict], *, meta: dict | None = None) -> str:
    """The leaderboard as a markdown table (with a header listing ``meta``)."""
    meta = meta or {}
    lines = ["# derbench leaderboard", ""]
    for key, value in meta.items():
        lines.append(f"- **{key}**: {value}")
    if meta:
        lines.append("")
    head = (
        "| task | algorithm | final eval reward | VO max (cut) | VO mean (cut) | VO steady max (cut) "
        "| VI max % (cut) | VI mean % (cut) | VI steady max % at 30 % (cut) "
        "| generalisation VO mean (cut) | generalisation VI mean % (cut) "
        "| epochs to 95 % | wall to 95 % (s) | epochs | env steps | train wall (s) |"
    )
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        seeds = row["seeds"]
        cells = [
            row["task"],
            row["algorithm"] + (f" ({seeds} seeds)" if seeds > 1 else ""),
            _pm(row["reward_mean"], row["reward_std"], ".1f", seeds),
            _metric_cell(row, "vo_attack_max", 1.0, ".3f"),
            _metric_cell(row, "vo_attack_mean", 1.0, ".3f"),
            _metric_cell(row, "vo_steady_max", 1.0, ".3f"),
            _metric_cell(row, "vi_attack_max", 100.0, ".2f"),
            _metric_cell(row, "vi_attack_mean", 100.0, ".2f"),
            _metric_cell(row, "share30_vi_steady_max", 100.0, ".2f"),
            _metric_cell(row, "generalisation_vo_attack_mean", 1.0, ".3f"),
            _metric_cell(row, "generalisation_vi_attack_mean", 100.0, ".2f"),
        ]
        if row["algorithm"] == "no defense":
            cells += ["—"] * 5
        else:
            conv = _pm(row["epochs_to_95_mean"], row["epochs_to_95_std"], ".0f", row["converged_runs"])
            if 0 < row["converged_runs"] < seeds:
                conv += f" ({row['converged_runs']}/{seeds} improved)"
            cells += [
                conv,
                _pm(row["wall_to_95_s_mean"], row["wall_to_95_s_std"], ".0f", row["converged_runs"]),
                str(row["epochs"]),
                f"{row['env_steps']:,}",
                _pm(row["train_wall_s_mean"], row["train_wall_s_std"], ".0f", seeds),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def machine_description() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


# ---------------------------------------------------------------------------- driver
def run_leaderboard(
    *,
    feeder: str = "ieee37",
    budget: Budget | str = "small",
    seeds: int | Sequence[int] = 3,
    out_dir: str | os.PathLike,
    algos: Sequence[str] = ALGOS,
    tasks: Sequence[str] = TASKS,
    eval_seed: int = EVAL_SEED,
    backend: str = "opendss",
    overrides: Sequence[str] | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = print,
    force: bool = False,
    preset: str = "paper",
) -> tuple[list[dict], dict[str, Path]]:
    """Train and evaluate every (algorithm, task, seed); write ``leaderboard.md`` / ``.csv``.

    ``out_dir`` is locked while it runs; ``force`` takes over stale locks and retrains run
    folders that cannot be reused. ``preset`` names the configuration (``"paper"`` or
    ``"derbench"``, :data:`derbench.algos.config.PRESETS`); use one folder per configuration.

    Returns the summary rows and the written paths (``md``, ``csv``, ``runs_csv``).
    """
    budget = BUDGETS[budget] if isinstance(budget, str) else budget
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    for a in algos:
        if a not in ALGOS:
            raise ValueError(f"unknown algorithm {a!r}; choose from {ALGOS}")
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; choose from {TASKS}")
    if not seed_list:
        raise ValueError("at least one seed is needed")
    out_dir = prepare_folder(out_dir)
    with RunFolderLock(folder=out_dir, force=force):
        return _run_leaderboard(
            feeder=feeder, budget=budget, seed_list=seed_list, out_dir=out_dir, algos=algos,
            tasks=tasks, eval_seed=eval_seed, backend=backend, overrides=overrides,
            progress=progress, log=log, force=force, preset=preset,
        )


def _run_leaderboard(
    *, feeder, budget: Budget, seed_list, out_dir: Path, algos, tasks, eval_seed, backend,
    overrides, progress, log, force, preset,
) -> tuple[list[dict], dict[str, Path]]:
    say = log or (lambda _msg: None)
    t0 = time.perf_counter()
    load_start = os.getloadavg()
    baselines: dict[str, dict] = {}
    for task in tasks:
        # the baseline runs on the regulator the runs' configs name (parsed as theirs are)
        regulator = budget_config(algos[0], task, budget, feeder=feeder, backend=backend,
                                  overrides=overrides, preset=preset).env.get("regulator")
        path = out_dir / f"baseline_{task}.json"
        cached = _read_json(path) if path.is_file() else None
        cached = cached if isinstance(cached, dict) else None  # torn or foreign: recompute
        key_fields = ("eval_seed", "feeder", "backend", "regulator", "version")
        key = tuple(cached.get(k) for k in key_fields) if cached else None
        if key == (eval_seed, feeder, backend, regulator, RECORD_VERSION):
            baselines[task] = cached["summary"]
        else:
            baselines[task] = no_defense(feeder, task, eval_seed=eval_seed, backend=backend, regulator=regulator)
            write_json_atomic(path, {"feeder": feeder, "eval_seed": eval_seed, "backend": backend,
                                     "regulator": regulator, "version": RECORD_VERSION,
                                     "summary": baselines[task]})
        say(f"no defense {task}: reward {baselines[task]['reward']:.1f}")
    records: list[RunRecord] = []
    for task in tasks:
        for algo in algos:
            for seed in seed_list:
                cfg = budget_config(algo, task, budget, seed=seed, feeder=feeder, backend=backend,
                                    overrides=overrides, preset=preset)
                run_dir = out_dir / "runs" / f"{algo}_{task}_s{seed}"
                rec = train_and_evaluate(cfg, out_dir=run_dir, eval_seed=eval_seed,
                                         progress=progress, force=force)
                records.append(rec)
                ep, wall = rec.convergence()
                say(
                    f"{algo} {task} seed {seed}: final reward {rec.final_reward:.1f} "
                    f"(initial {rec.initial['reward']:.1f}), 95 % at epoch {ep} / {wall and round(wall)} s, "
                    f"train {rec.train_wall_s:.0f} s"
                )
    rows = summarize(records, baselines)
    meta = {
        "feeder": feeder,
        "configuration": preset,
        "budget": f"{budget.name} ({budget.description})" if budget.description else budget.name,
        "seeds": ", ".join(str(s) for s in seed_list),
        "evaluation": (
            f"8 fixed evaluation scenarios, evaluate(seed={eval_seed}); the same at a 30 % share; "
            f"generalisation: {GEN_EPISODES} fresh training-like scenarios at 25/35/45 %, "
            f"evaluate(scenarios='generalisation', seed={GEN_SEED}); no-defence baseline on the same episodes"
        ),
        "machine": machine_description(),
        "torch": f"{torch.__version__}, {torch.get_num_threads()} thread(s), backend {backend}",
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "load average (1/5/15 min) at start / end": f"{_fmt_load(load_start)} / {_fmt_load(os.getloadavg())}",
        "leaderboard wall time": f"{time.perf_counter() - t0:.0f} s (reused runs count 0)",
    }
    paths = {
        "md": write_text_atomic(out_dir / "leaderboard.md", format_markdown(rows, meta=meta)),
        "csv": write_csv(rows, out_dir / "leaderboard.csv"),
        "runs_csv": _write_runs_csv(records, out_dir / "runs.csv"),
    }
    write_json_atomic(out_dir / "leaderboard.json", {"meta": meta, "rows": rows})
    return rows, paths


def _fmt_load(load: Sequence[float]) -> str:
    return "/".join(f"{x:.2f}" for x in load)


def _write_runs_csv(records: Sequence[RunRecord], path: Path) -> Path:
    cols = ["algo", "task", "seed", "final_reward", "initial_reward", *METRIC_KEYS,
            "epochs_to_95", "wall_to_95_s", "epochs", "env_steps", "train_wall_s", "run_wall_s"]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(cols)
    for r in records:
        ep, wall = r.convergence()
        writer.writerow([
            r.algo, r.task, r.seed, _csv_value(r.final_reward), _csv_value(r.initial["reward"]),
            *(_csv_value(r.final[k]) for k in METRIC_KEYS), ep if ep is not None else "",
            _csv_value(wall), r.epochs, r.env_steps, _csv_value(r.train_wall_s), _csv_value(r.run_wall_s),
        ])
    return write_text_atomic(path, buf.getvalue())
