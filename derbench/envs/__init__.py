"""Environments: the TorchRL ``FeederEnv``, its configuration, scenarios and the Gymnasium adapter.

The names are imported on first use (:mod:`derbench.envs.feeder_env` imports torch and torchrl).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from derbench.lazy import lazy_exports

if TYPE_CHECKING:
    from derbench.envs.config import EnvConfig
    from derbench.envs.feeder_env import ACT_DIM, OBS_DIM, FeederEnv, make_env
    from derbench.envs.scenario import TASKS, Scenario, ScenarioSampler

__all__ = ["ACT_DIM", "OBS_DIM", "TASKS", "EnvConfig", "FeederEnv", "Scenario", "ScenarioSampler", "make_env"]
__getattr__, __dir__ = lazy_exports(globals(), {
    "EnvConfig": "derbench.envs.config",
    **dict.fromkeys(("ACT_DIM", "OBS_DIM", "FeederEnv", "make_env"), "derbench.envs.feeder_env"),
    **dict.fromkeys(("TASKS", "Scenario", "ScenarioSampler"), "derbench.envs.scenario"),
})
