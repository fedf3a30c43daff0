"""How long a leaderboard cell trains (its budget), and a cell's config."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from derbench.algos.config import TrainConfig, apply_overrides, preset_config

__all__ = ["BUDGETS", "Budget", "budget_config"]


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
    backend: str = "auto",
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
    return cfg.resolved()  # the training engine by its concrete name
