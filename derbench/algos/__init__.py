"""Training algorithms: Adam-ARS, ARS and PPO, the trainer and its hooks, policy files.

Modules (one idea each): ``normalizer`` (running state statistics), ``policies`` (linear/MLP
policies and the batched population), ``ars`` (ARS and Adam-ARS), ``ppo`` (TorchRL PPO),
``rollout`` (batched episodes and evaluation), ``trainer`` (epoch loop with hooks), ``hooks``,
``checkpoint`` (atomic files, ``load_policy``), ``config`` (typed configs), ``resume`` (new
run or resume?) and ``run`` (config -> finished run).
"""

from derbench.algos.ars import ARS, ars_gradient, sample_directions, top_directions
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
from derbench.algos.policies import DeterministicPolicy, PopulationPolicy, make_policy, policy_arch
from derbench.algos.ppo import PPO
from derbench.algos.run import train
from derbench.algos.trainer import Trainer

__all__ = [
    "ARS",
    "PPO",
    "ARSConfig",
    "AdamARSConfig",
    "DeterministicPolicy",
    "PPOConfig",
    "PopulationPolicy",
    "RunningNorm",
    "TrainConfig",
    "Trainer",
    "apply_overrides",
    "ars_gradient",
    "load_policy",
    "make_policy",
    "paper_config",
    "policy_arch",
    "sample_directions",
    "save_policy",
    "top_directions",
    "train",
]
