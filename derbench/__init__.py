"""derbench: defend a distribution feeder against hijacked smart-inverter curves.

    >>> import derbench
    >>> env = derbench.make_env(feeder="ieee37", task="imbalance", batch_size=(4,), seed=0)

``make_env``, ``EnvConfig``, ``FeederEnv``, ``Scenario`` and ``__version__`` are looked up on
first use (torch and torchrl are slow to import; the command line's ``--help`` needs neither).
Importing derbench registers the Gymnasium ids (``gymnasium.make("derbench/IEEE37-Imbalance-v0")``,
or ``gymnasium.make("derbench:derbench/IEEE37-Imbalance-v0")`` from a fresh interpreter).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from derbench.envs.registration import register_all as _register_gym
from derbench.lazy import lazy_exports as _lazy_exports

if TYPE_CHECKING:
    from derbench.envs import EnvConfig, FeederEnv, Scenario, make_env

__all__ = ["EnvConfig", "FeederEnv", "Scenario", "make_env"]
_getattr, __dir__ = _lazy_exports(globals(), {
    "EnvConfig": "derbench.envs.config",
    "FeederEnv": "derbench.envs.feeder_env",
    "Scenario": "derbench.envs.scenario",
    "make_env": "derbench.envs.feeder_env",
})


def __getattr__(name: str):
    if name == "__version__":  # the installed distribution's (importlib.metadata is slow to import)
        from importlib import metadata

        try:
            version = metadata.version("derbench")
        except metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
            version = "0+unknown"
        globals()["__version__"] = version
        return version
    return _getattr(name)


_register_gym()  # string entry points: registering imports gymnasium, not the env
