"""The algorithms derbench trains, by name: one :class:`Algorithm` entry each.

An entry names its config dataclass and its trainer builder by import strings
(``"derbench.algos.sac:SACConfig"``), so reading the registry (the command line's choices,
``--help``) imports neither torch nor the algorithm's module; they load on first use.
Everything that lists algorithms reads it: ``derbench train --algo``, ``config_class``,
``make_trainer``, the Ray worker checks, the leaderboard's budgets, cells and table.

Adding an algorithm (the project's docs/algorithms.md, "Adding an algorithm"): its module (a
``TrainConfig`` subclass and ``build(cfg, env_factory, ray) -> EpochTrainer``), one entry in
:data:`BUILTIN` (or :func:`register` from your own code), and a recipe.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from derbench.errors import DerbenchError

__all__ = ["BUILTIN", "Algorithm", "algorithms", "get", "load", "names", "register", "unregister"]


@dataclass(frozen=True)
class Algorithm:
    """One trainable algorithm."""

    name: str
    """the name on the command line, in configs (``algo = ...``) and in run records"""
    title: str
    """how tables and docs spell it ("Adam-ARS")"""
    summary: str
    """one line for the docs' table"""
    config: str
    """``"module:Class"`` of its :class:`~derbench.algos.trainconfig.TrainConfig` subclass"""
    build: str
    """``"module:function"``: ``build(cfg, env_factory, ray) -> EpochTrainer`` (``ray`` is None
    unless :attr:`ray_units` is set)"""
    budgets: Mapping[str, int] = field(default_factory=dict)
    """epochs per leaderboard budget (``{"tiny": 5, "small": 30, "paper": 100}``)"""
    ray_units: str | None = None
    """``"module:function"``: ``units(cfg) -> (n, what)``, the rollout's units Ray splits over
    workers; None: it trains in-process only (``--ray`` is refused)"""
    tables: bool = True
    """its per-task values are the ``[<name>]`` tables of ``derbench/configs/<task>.toml``
    (required there); False: the config class's defaults on every task"""

    @property
    def ray(self) -> bool:
        """Whether its rollouts can run on Ray workers."""
        return self.ray_units is not None

    def config_class(self) -> type:
        return load(self.config)

    def builder(self) -> Callable[..., Any]:
        return load(self.build)

    def epochs(self, budget: str) -> int:
        """Its epochs in the leaderboard budget ``budget``."""
        if budget not in self.budgets:
            raise DerbenchError(f"{self.name} has no epochs for budget {budget!r} "
                                f"(its budgets: {', '.join(sorted(self.budgets)) or 'none'})")
        return int(self.budgets[budget])


BUILTIN = (
    Algorithm(
        "adam-ars", "Adam-ARS", "ARS's gradient estimate fed to Adam (the paper's Algorithm 2)",
        config="derbench.algos.trainconfig:AdamARSConfig", build="derbench.algos.builders:ars_trainer",
        budgets={"tiny": 5, "small": 30, "paper": 100}, ray_units="derbench.algos.builders:ars_units",
    ),
    Algorithm(
        "ars", "ARS", "Augmented Random Search V2-t (Mania et al. 2018)",
        config="derbench.algos.trainconfig:ARSConfig", build="derbench.algos.builders:ars_trainer",
        budgets={"tiny": 5, "small": 30, "paper": 100}, ray_units="derbench.algos.builders:ars_units",
    ),
    Algorithm(
        "ppo", "PPO", "clipped PPO on TorchRL's ClipPPOLoss and GAE",
        config="derbench.algos.trainconfig:PPOConfig", build="derbench.algos.builders:ppo_trainer",
        budgets={"tiny": 10, "small": 60, "paper": 300}, ray_units="derbench.algos.builders:ppo_units",
    ),
    Algorithm(
        "sac", "SAC", "soft actor-critic on TorchRL's SACLoss, a replay buffer and SoftUpdate",
        config="derbench.algos.sac:SACConfig", build="derbench.algos.sac:build",
        budgets={"tiny": 10, "small": 60, "paper": 300},
    ),
)
"""derbench's own algorithms, in the order tables list them."""

_REGISTRY: dict[str, Algorithm] = {}


def register(algo: Algorithm, *, replace: bool = False) -> Algorithm:
    """Add ``algo`` (a second entry of one name is refused unless ``replace``)."""
    if not algo.name or algo.name != algo.name.strip() or " " in algo.name:
        raise DerbenchError(f"an algorithm name is one word, got {algo.name!r}")
    if algo.name in _REGISTRY and not replace:
        raise DerbenchError(f"algorithm {algo.name!r} is already registered")
    for ref in (algo.config, algo.build, *([algo.ray_units] if algo.ray_units else [])):
        _split(ref)
    _REGISTRY[algo.name] = algo
    return algo


def unregister(name: str) -> None:
    """Remove ``name`` (tests that register a stand-in)."""
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_REGISTRY)


def algorithms() -> tuple[Algorithm, ...]:
    return tuple(_REGISTRY.values())


def get(name: str) -> Algorithm:
    """The entry of ``name``; an unknown name is one line listing the known ones."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise DerbenchError(f"unknown algorithm {name!r}: expected one of {sorted(_REGISTRY)}") from None


def load(ref: str) -> Any:
    """The object ``"module:attribute"`` names, imported now."""
    module, attr = _split(ref)
    return getattr(importlib.import_module(module), attr)


def _split(ref: str) -> tuple[str, str]:
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise DerbenchError(f"{ref!r} is not an import string 'module:attribute'")
    return module, attr


for _algo in BUILTIN:
    register(_algo)
