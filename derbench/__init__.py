"""derbench: defend a distribution feeder against hijacked smart-inverter curves.

    >>> import derbench
    >>> env = derbench.make_env(feeder="ieee37", task="imbalance", batch_size=(4,), seed=0)
"""

from derbench.envs import EnvConfig, FeederEnv, Scenario, make_env
from derbench.envs.gym import register_all as _register_gym

_register_gym()  # gymnasium.make("derbench/IEEE37-Imbalance-v0")

__all__ = ["EnvConfig", "FeederEnv", "Scenario", "make_env"]
__version__ = "0.1.0"
