"""The Gymnasium ids, registered by ``import derbench`` without importing the env (string entry
points: gymnasium imports :mod:`derbench.envs.gym` and torch when an id is made)."""

from __future__ import annotations

import gymnasium

from derbench.envs.config import EnvConfig
from derbench.envs.scenario import TASKS
from derbench.grid.manifest import available_feeders

ENTRY_POINT = "derbench.envs.gym:FeederGymEnv"


def gym_id(feeder: str, task: str) -> str:
    """``derbench/<FEEDER>-<Task>-v0``, e.g. ``derbench/IEEE37-Imbalance-v0``."""
    return f"derbench/{feeder.upper()}-{task.capitalize()}-v0"


def register_all() -> None:
    """Register every feeder x task with Gymnasium (idempotent)."""
    for feeder in available_feeders():
        for task in TASKS:
            env_id = gym_id(feeder, task)
            if env_id not in gymnasium.registry:
                gymnasium.register(
                    id=env_id,
                    entry_point=ENTRY_POINT,
                    kwargs={"feeder": feeder, "task": task},
                    max_episode_steps=EnvConfig().n_steps,  # one 700 s episode of 30 s decisions
                )
