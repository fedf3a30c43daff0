"""``derbench verify --rescore``: score a cell's policy again and compare with its record.

A record whose every digest was recomputed after an edit passes :func:`check_seal`; what it
cannot fake is the scoring itself. :func:`rescore` runs the cell's final evaluation again
(:func:`derbench.leaderboard.scores.scores` on its ``policy.pt`` and ``config.toml``, at the
record's evaluation seed), rebuilds its learning curve from ``metrics.csv`` and compares its
initial policy's numbers with ``initial.json`` (written before training); every number
that differs (beyond rounding, ``rel 1e-6``) is named.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from derbench.leaderboard.cells import learning_curve, read_metrics
from derbench.leaderboard.records import load_record, read_json
from derbench.leaderboard.scores import scores

__all__ = ["rescore"]


def rescore(folder: str | Path) -> list[str]:
    """What differs between a cell's record and its policy scored again ([] when nothing)."""
    from derbench.algos.checkpoint import load_policy
    from derbench.algos.config import load_toml

    folder = Path(folder)
    rec = load_record(folder / "record.json")
    cfg = load_toml(folder / "config.toml")
    policy, _ = load_policy(folder / "policy.pt", expect_task=rec.task, expect_feeder=rec.feeder)
    final = scores(policy, cfg, eval_seed=rec.eval_seed)
    suites = final.pop("suites")
    diffs = _compare("final", rec.final, final) + _compare("suites", rec.suites, suites)
    rows = read_metrics(folder / "metrics.csv")
    saved = read_json(folder / "initial.json")  # the initial policy's scores, written before training
    if isinstance(saved, dict):
        diffs += _compare("initial", rec.initial, saved.get("final"))
        diffs += _compare("initial_suites", rec.initial_suites, saved.get("suites", {}))
    initial = saved.get("curve_reward") if isinstance(saved, dict) else rec.curve_reward[0] if rec.curve_reward else None
    epochs, rewards, walls, wall, env_steps = learning_curve(rows, initial, bool(rec.curve_epochs))
    again = {"curve_epochs": epochs, "curve_reward": rewards, "curve_wall_s": walls, "epochs": len(rows),
             "train_wall_s": wall, "env_steps": env_steps}
    for name, value in again.items():
        diffs += _compare(name, getattr(rec, name), value)
    return diffs


def _compare(where: str, saved: Any, now: Any) -> list[str]:
    if isinstance(saved, dict) and isinstance(now, dict):
        out = []
        for key in sorted(set(saved) | set(now), key=str):
            out += _compare(f"{where}.{key}", saved.get(key), now.get(key))
        return out
    if isinstance(saved, list) and isinstance(now, list) and len(saved) == len(now):
        out = []
        for k, (a, b) in enumerate(zip(saved, now, strict=True)):
            out += _compare(f"{where}[{k}]", a, b)
        return out
    if _same(saved, now):
        return []
    return [f"{where} is {_short(saved)} in the record, {_short(now)} rescored"]


def _same(a: Any, b: Any) -> bool:
    numbers = (int, float)
    if isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool) and not isinstance(b, bool):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)
    if (a is None) != (b is None):  # a NaN is written as null
        other = b if a is None else a
        return isinstance(other, float) and math.isnan(other)
    return a == b


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
