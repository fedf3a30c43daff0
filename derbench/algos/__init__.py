"""Training algorithms: Adam-ARS, ARS, PPO and SAC, the trainer and its hooks, policy files.

Modules (one idea each): ``normalizer`` (running state statistics), ``policies`` (linear/MLP
policies and the batched population), ``population`` (ARS's data source: directions and the
population rollout), ``ars`` (ARS's update as a TorchRL objective), ``ppo`` (TorchRL PPO's
pieces), ``trainer`` (TorchRL's Trainer counted in epochs), ``hooks``, ``checkpoint`` (atomic
files, ``load_policy``), ``config`` (typed configs), ``resume``
(new run or resume?), ``run`` (config -> finished run), ``registry`` (the algorithms by name:
every list of them reads it) and ``sac`` (TorchRL SAC's pieces, config and trainer).
Batched episodes and their evaluation are :mod:`derbench.rollout`, shared with the rest of
derbench.

The names are imported on first use (torch and torchrl are slow to import).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from derbench.lazy import lazy_exports

if TYPE_CHECKING:
    from derbench.algos.ars import ARSLoss, ars_gradient, sample_directions, top_directions
    from derbench.algos.checkpoint import load_policy, save_policy
    from derbench.algos.config import (
        AdamARSConfig,
        ARSConfig,
        PPOConfig,
        TrainConfig,
        apply_overrides,
        paper_config,
    )
    from derbench.algos.normalizer import RunningNorm
    from derbench.algos.policies import (
        DeterministicPolicy,
        PopulationPolicy,
        make_policy,
        policy_arch,
    )
    from derbench.algos.population import PopulationCollector
    from derbench.algos.ppo import PPO
    from derbench.algos.run import make_trainer, train
    from derbench.algos.sac import SAC, SACConfig
    from derbench.algos.trainer import EpochTrainer

__all__ = [
    "ARSLoss",
    "EpochTrainer",
    "PPO",
    "ARSConfig",
    "AdamARSConfig",
    "DeterministicPolicy",
    "PPOConfig",
    "SAC",
    "SACConfig",
    "PopulationCollector",
    "PopulationPolicy",
    "RunningNorm",
    "TrainConfig",
    "apply_overrides",
    "ars_gradient",
    "load_policy",
    "make_policy",
    "make_trainer",
    "paper_config",
    "policy_arch",
    "sample_directions",
    "save_policy",
    "top_directions",
    "train",
]
__getattr__, __dir__ = lazy_exports(globals(), {
    **dict.fromkeys(('ARSLoss', 'ars_gradient', 'sample_directions', 'top_directions'), 'derbench.algos.ars'),
    **dict.fromkeys(('load_policy', 'save_policy'), 'derbench.algos.checkpoint'),
    **dict.fromkeys(('AdamARSConfig', 'ARSConfig', 'PPOConfig', 'TrainConfig', 'apply_overrides', 'paper_config'), 'derbench.algos.config'),
    **dict.fromkeys(('RunningNorm',), 'derbench.algos.normalizer'),
    **dict.fromkeys(('DeterministicPolicy', 'PopulationPolicy', 'make_policy', 'policy_arch'), 'derbench.algos.policies'),
    **dict.fromkeys(('PopulationCollector',), 'derbench.algos.population'),
    **dict.fromkeys(('PPO',), 'derbench.algos.ppo'),
    **dict.fromkeys(('SAC', 'SACConfig'), 'derbench.algos.sac'),
    **dict.fromkeys(('make_trainer', 'train'), 'derbench.algos.run'),
    **dict.fromkeys(('EpochTrainer',), 'derbench.algos.trainer'),
})
