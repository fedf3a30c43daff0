"""How long a leaderboard cell trains (its budget), and a cell's config."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from derbench.algos import registry
from derbench.algos.config import TrainConfig, apply_overrides, preset_config

__all__ = ["BUDGETS", "DEFAULT_BUDGET", "Budget", "budget_config"]


@dataclass(frozen=True)
class Budget:
    """How long each algorithm trains, evaluated every ``eval_every`` epochs: ``epochs_of(algo)``,
    the algorithm's registry entry's epochs for this budget's name unless ``epochs`` names it."""

    name: str
    epochs: Mapping[str, int] = field(default_factory=dict)
    """epochs per algorithm that override the registry's (a one-off budget: recipes/claims.py)"""
    eval_every: int = 5
    description: str = ""

    def epochs_of(self, algo: str) -> int:
        if algo in self.epochs:
            return int(self.epochs[algo])
        return registry.get(algo).epochs(self.name)


BUDGETS: dict[str, Budget] = {
    "tiny": Budget(
        "tiny",
        eval_every=5,
        description="IEEE 8500's: 5 epochs of ARS / Adam-ARS, 10 of PPO and SAC, evaluated every "
        "5 epochs (one IEEE 8500 epoch costs ~30 IEEE 37 ones: ~100-200 s on one core)",
    ),
    "small": Budget(
        "small",
        eval_every=3,
        description="a CPU-sized run: 30 epochs of ARS / Adam-ARS (16 or 32 episodes each), "
        "60 of PPO and SAC (8 episodes each), evaluated every 3 epochs",
    ),
    "paper": Budget(
        "paper",
        eval_every=5,
        description="the paper's horizon: 100 epochs of ARS / Adam-ARS, 300 of PPO and SAC (the "
        "paper: ARS converges in ~80 epochs, PPO needs > 3x as many), evaluated every 5 epochs",
    ),
}
"""The leaderboard's budgets; each algorithm's epochs in them are its registry entry's
(:mod:`derbench.algos.registry`)."""
DEFAULT_BUDGET = "small"
"""The budget a board or leaderboard trains at unless told (the published IEEE 37 board's)."""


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
        epochs=budget.epochs_of(algo),
        eval_every=budget.eval_every,
        seed=int(seed),
        feeder=feeder,
        backend=backend,
        checkpoint_every=max(1, budget.eval_every),
    )
    if overrides:
        cfg = apply_overrides(cfg, overrides if isinstance(overrides, dict) else list(overrides))
    return cfg.resolved()  # the training engine by its concrete name
