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

from derbench.algos import registry
from derbench.algos.config import TASKS
from derbench.files import write_text_atomic
from derbench.leaderboard.records import RunRecord, suite_summary
from derbench.leaderboard.scores import FLAT_SUITES, METRIC_KEYS
from derbench.suites import MEMBERS, METRIC, compare
from derbench.suites import cut_pct as _cut_or_none

__all__ = ["CSV_COLUMNS", "SCORE_COLUMNS", "SUITE_KEYS", "cut_pct", "format_markdown", "summarize",
           "write_csv", "write_runs_csv"]

SUITE_KEYS = ("vo_attack_mean", "vo_steady_max", "vi_attack_mean", "vi_steady_max")
CSV_COLUMNS = (
    "task", "algorithm", "seeds", "reward_mean", "reward_std",
    *(f"{k}_{s}" for k in METRIC_KEYS for s in ("mean", "std", "cut_pct")),
    *(f"{suite}_{k}_{s}" for suite in FLAT_SUITES for k in SUITE_KEYS for s in ("mean", "std", "cut_pct")),
    "in_dist_cut_pct_mean", "in_dist_cut_pct_std", "gen_score_pct_mean", "gen_score_pct_std", "gen_seeds",
    *(f"gen_{m}_cut_pct_{s}" for m in MEMBERS for s in ("mean", "std")),
    "epochs_to_95_mean", "epochs_to_95_std", "wall_to_95_s_mean", "wall_to_95_s_std",
    "converged_runs", "epochs", "env_steps", "train_wall_s_mean", "train_wall_s_std",
)


SCORE_COLUMNS = ("in_dist_cut_pct", "gen_score_pct")
"""Per (algorithm, task), mean and std over seeds of each seed's cut (%) of the task's metric
(oscillation: VO, imbalance: VI attack-window mean) against no defence: on the fixed
evaluation set (in distribution), and the generalisation suite's score (its members' mean cut,
:mod:`derbench.suites`); a record without the suite (before version 4) counts as none."""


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
            for suite in FLAT_SUITES:
                summary = suite_summary(base.get("suites", {}), suite)
                if summary is None:
                    continue
                for key in SUITE_KEYS:
                    row[f"{suite}_{key}_mean"], row[f"{suite}_{key}_std"] = _number(summary[key]), 0.0
                    row[f"{suite}_{key}_cut_pct"] = 0.0
            row["in_dist_cut_pct_mean"], row["in_dist_cut_pct_std"] = 0.0, 0.0
            has_gen = suite_summary(base.get("suites", {}), "generalisation") is not None
            row["gen_score_pct_mean"] = 0.0 if has_gen else float("nan")
            row["gen_score_pct_std"], row["gen_seeds"] = 0.0, 0
            rows.append(row)
        for algo in registry.names():
            group = [r for r in records if r.task == task and r.algo == algo]
            if not group:
                continue
            row = {"task": task, "algorithm": algo, "seeds": len(group)}
            stale = sorted({r.stale for r in group if r.stale})  # records of another derbench
            if stale:
                row["stale"] = "; ".join(stale)
            row["reward_mean"], row["reward_std"], _ = _mean_std(r.final_reward for r in group)
            for key in METRIC_KEYS:
                mean, std, _ = _mean_std(r.final[key] for r in group)
                row[f"{key}_mean"], row[f"{key}_std"] = mean, std
                base = baselines.get(task, {}).get(key)
                row[f"{key}_cut_pct"] = cut_pct(mean, base) if base is not None else float("nan")
            for suite in FLAT_SUITES:
                suite_base = suite_summary(baselines.get(task, {}).get("suites", {}), suite) or {}
                of = [suite_summary(r.suites, suite) or {} for r in group]
                for key in SUITE_KEYS:
                    mean, std, _ = _mean_std(s.get(key) for s in of)
                    row[f"{suite}_{key}_mean"], row[f"{suite}_{key}_std"] = mean, std
                    base = suite_base.get(key)
                    row[f"{suite}_{key}_cut_pct"] = cut_pct(mean, base) if base is not None else float("nan")
                # the worst seed's cut: the claims are over seeds
                for key in ("vo_attack_mean", "vi_attack_mean"):
                    values = [s.get(key) for s in of]
                    cuts = [cut_pct(v, suite_base[key]) for v in values
                            if v is not None and suite_base.get(key) is not None]
                    row[f"{suite}_{key}_cut_min_pct"] = min(cuts) if cuts else float("nan")
            row.update(_scores(group, baselines.get(task, {}), task))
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


def _scores(group: Sequence[RunRecord], base: dict, task: str) -> dict:
    """The :data:`SCORE_COLUMNS` (and the suite's per-member cuts) of one (algorithm, task)."""
    key = METRIC[task]
    row = {}
    row["in_dist_cut_pct_mean"], row["in_dist_cut_pct_std"], _ = _mean_std(
        _cut_or_none(r.final.get(key), base.get(key)) for r in group)
    base_gen = suite_summary(base.get("suites", {}), "generalisation")
    scored = []
    for r in group:
        gen = suite_summary(r.suites, "generalisation")
        if gen is not None and base_gen is not None:
            scored.append(compare(gen["members"], base_gen["members"], task))
    row["gen_score_pct_mean"], row["gen_score_pct_std"], row["gen_seeds"] = _mean_std(
        s["score_pct"] for s in scored)
    for m in MEMBERS:
        row[f"gen_{m}_cut_pct_mean"], row[f"gen_{m}_cut_pct_std"], _ = _mean_std(
            s["members"].get(m, {}).get("cut_pct") for s in scored)
    return row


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


def _score_cell(row: dict, col: str) -> str:
    """A :data:`SCORE_COLUMNS` cell: mean ± std over seeds; 'n/a' where no seed has it."""
    if row["algorithm"] == "no defense":
        return "—"
    mean = row.get(f"{col}_mean", float("nan"))
    if not math.isfinite(mean):
        return "n/a"
    n = row["gen_seeds"] if col == "gen_score_pct" else row["seeds"]
    cell = _pm(mean, row[f"{col}_std"], ".1f", n)
    if col == "gen_score_pct" and 0 < n < row["seeds"]:
        cell += f" ({n}/{row['seeds']} seeds)"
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
        "| task | algorithm | final eval reward | in-distribution cut % | generalisation suite cut % "
        "| VO max (cut) | VO mean (cut) | VO steady max (cut) "
        "| VI max % (cut) | VI mean % (cut) | VI steady max % at 30 % (cut) "
        "| fresh VO mean (cut) | fresh VI mean % (cut) "
        "| epochs to 95 % | wall to 95 % (s) | epochs | env steps | train wall (s) |"
    )
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for row in rows:
        seeds = row["seeds"]
        cells = [
            row["task"],
            row["algorithm"] + (f" ({seeds} seeds)" if seeds > 1 else "")
            + (f" ({row['stale']})" if row.get("stale") else ""),
            _pm(row["reward_mean"], row["reward_std"], ".1f", seeds),
            *(_score_cell(row, col) for col in SCORE_COLUMNS),
            _metric_cell(row, "vo_attack_max", 1.0, ".3f"),
            _metric_cell(row, "vo_attack_mean", 1.0, ".3f"),
            _metric_cell(row, "vo_steady_max", 1.0, ".3f"),
            _metric_cell(row, "vi_attack_max", 100.0, ".2f"),
            _metric_cell(row, "vi_attack_mean", 100.0, ".2f"),
            _metric_cell(row, "share30_vi_steady_max", 100.0, ".2f"),
            _metric_cell(row, "fresh_vo_attack_mean", 1.0, ".3f"),
            _metric_cell(row, "fresh_vi_attack_mean", 100.0, ".2f"),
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
