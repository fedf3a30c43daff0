"""Environments: the TorchRL ``FeederEnv``, its configuration, scenarios and the Gymnasium adapter."""

from derbench.envs.config import EnvConfig
from derbench.envs.feeder_env import ACT_DIM, OBS_DIM, FeederEnv, make_env
from derbench.envs.scenario import TASKS, Scenario, ScenarioSampler

__all__ = ["ACT_DIM", "OBS_DIM", "TASKS", "EnvConfig", "FeederEnv", "Scenario", "ScenarioSampler", "make_env"]
