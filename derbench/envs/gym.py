"""Gymnasium adapter: one unbatched :class:`FeederEnv` behind the ``gymnasium.Env`` API.

Registered ids are ``derbench/<FEEDER>-<Task>-v0`` for every feeder manifest and task, e.g.
``gymnasium.make("derbench/IEEE37-Imbalance-v0")``; keyword arguments of ``gymnasium.make``
become :class:`EnvConfig` overrides.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from derbench.envs.feeder_env import OBS_DIM, FeederEnv
from derbench.grid.manifest import available_feeders


class FeederGymEnv(gymnasium.Env):
    """``reset(seed=)`` / ``step(action)`` over a single-scenario :class:`FeederEnv`."""

    metadata = {"render_modes": []}

    def __init__(self, feeder: str = "ieee37", task: str = "oscillation", **overrides):
        super().__init__()
        self._env = FeederEnv(feeder=feeder, task=task, batch_size=(), **overrides)
        a = self._env.cfg.action_max
        self.action_space = spaces.Box(-a, a, shape=(3,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)

    @staticmethod
    def _info(td: TensorDict) -> dict:
        return {k: v.numpy().copy() for k, v in td.get("info").items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        inp = None
        if options and "scenario_seed" in options:
            inp = TensorDict({"scenario_seed": torch.tensor(int(options["scenario_seed"]))}, batch_size=[])
        td = self._env.reset(inp)
        return td.get("observation").numpy().copy(), self._info(td)

    def step(self, action):
        act = torch.as_tensor(np.asarray(action, dtype=np.float32).reshape(3))
        td = self._env.step(TensorDict({"action": act}, batch_size=[]))["next"]
        obs = td.get("observation").numpy().copy()
        reward = float(td.get("reward").item())
        return obs, reward, bool(td.get("terminated").item()), bool(td.get("truncated").item()), self._info(td)


def gym_id(feeder: str, task: str) -> str:
    return f"derbench/{feeder.upper()}-{task.capitalize()}-v0"


def register_all() -> None:
    """Register every feeder x task with Gymnasium (idempotent)."""
    for feeder in available_feeders():
        for task in ("oscillation", "imbalance"):
            env_id = gym_id(feeder, task)
            if env_id not in gymnasium.registry:
                gymnasium.register(
                    id=env_id,
                    entry_point="derbench.envs.gym:FeederGymEnv",
                    kwargs={"feeder": feeder, "task": task},
                )
