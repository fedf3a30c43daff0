"""The leaderboard's tables: summary rows over seeds, ``leaderboard.csv`` / ``.md`` and the
per-run ``runs.csv`` (the columns are defined in ``docs/leaderboard.md``)."""

from __future__ import annotations

import csv
import io
import math
import os
import statistics
from collections.abc import Iterable, Sequence
from pathlib import Path

from derbench.algos.config import ALGOS, TASKS
from derbench.files import write_text_atomic
from derbench.leaderboard.records import RunRecord
from derbench.leaderboard.scores import METRIC_KEYS, SUITES

__all__ = ["CSV_COLUMNS", "SUITE_KEYS", "cut_pct", "format_markdown", "summarize", "write_csv",
           "write_runs_csv"]

SUITE_KEYS = ("vo_attack_mean", "vo_steady_max", "vi_attack_mean", "vi_steady_max")
CSV_COLUMNS = (
    "task", "algorithm", "seeds", "reward_mean", "reward_std",
    *(f"{k}_{s}" for k in METRIC_KEYS for s in ("mean", "std", "cut_pct")),
    *(f"{suite}_{k}_{s}" for suite in SUITES for k in SUITE_KEYS for s in ("mean", "std", "cut_pct")),
    "epochs_to_95_mean", "epochs_to_95_std", "wall_to_95_s_mean", "wall_to_95_s_std",
    "converged_runs", "epochs", "env_steps", "train_wall_s_mean", "train_wall_s_std",
)


def _mean_std(values: Iterable[float | None]) -> tuple[float, float, int]:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return float("nan"), float("nan"), 0
    std = statistics.pstdev(vals) if len(vals) > 1 else 0.0
    return statistics.fmean(vals), std, len(vals)


def _number(value: float | None) -> float:
    """A summary value, NaN where no episode had one (say, none reached the attack window)."""
    return float("nan") if value is None else float(value)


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
                row[f"{key}_mean"], row[f"{key}_std"], row[f"{key}_cut_pct"] = _number(base[key]), 0.0, 0.0
            for suite, summary in base.get("suites", {}).items():
                for key in SUITE_KEYS:
                    row[f"{suite}_{key}_mean"], row[f"{suite}_{key}_std"] = _number(summary[key]), 0.0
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


def write_runs_csv(records: Sequence[RunRecord], path: str | os.PathLike) -> Path:
    """One row per run: its final numbers, convergence and cost."""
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
