"""Batched episodes: reset rows with chosen scenarios, roll out, and sum the rewards.

All algorithms here run whole episodes on a natively batched TorchRL env. A row's scenario is
picked by the ``"scenario_seed"`` entry of the reset TensorDict (see the env contract); the
episode of a row ends at its first ``done``. Rewards after that step are ignored.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["EpisodeBatch", "evaluate_policy", "run_episodes"]

#: Diagnostics reported as ``eval/<name>_max`` when the env writes them (max over rows and steps).
INFO_MAXIMA = {"vo_max": ("next", "info", "vo_worst"), "vi_max": ("next", "info", "vi_worst")}


class EpisodeBatch:
    """One batch of finished episodes: the rollout plus its per-row returns and alive mask."""

    def __init__(self, rollout: TensorDictBase) -> None:
        self.rollout = rollout  # shape [B, T]
        done = rollout["next", "done"].reshape(*rollout.shape[:2], -1).any(-1)
        done_at_start = rollout["done"].reshape(*rollout.shape[:2], -1).any(-1)[:, :1]
        seen = done.long().cumsum(-1) - done.long()
        # [B, T]: steps up to and including the row's first done (none if done straight after reset)
        self.alive: Tensor = (seen == 0) & ~done_at_start
        reward = rollout["next", "reward"].reshape(*rollout.shape[:2], -1).sum(-1)
        self.returns: Tensor = (reward * self.alive).sum(-1)  # [B]
        self.steps: Tensor = self.alive.sum(-1)  # [B]

    @property
    def frames(self) -> int:
        """Number of (row, step) transitions that belong to an episode."""
        return int(self.steps.sum())

    def observations(self, key: str = "observation") -> Tensor:
        """The observations the policy acted on, alive steps only: ``[frames, obs_dim]``."""
        obs = self.rollout[key]
        return obs[self.alive]

    def info_max(self, key: tuple[str, ...]) -> float | None:
        """Max of a per-row diagnostic over alive steps, or ``None`` when the env lacks it."""
        if key not in self.rollout.keys(include_nested=True):
            return None
        value = self.rollout[key].reshape(*self.rollout.shape[:2], -1).amax(-1)
        return float(value[self.alive].max())


@torch.no_grad()
def run_episodes(
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    max_steps: int,
    scenario_seeds: Tensor | None = None,
) -> EpisodeBatch:
    """Reset every row of ``env`` (to ``scenario_seeds`` when given) and roll one episode.

    ``env`` must have a one-dimensional batch size ``[B]``; ``scenario_seeds`` is int64 ``[B]``.
    The rollout stops at ``max_steps`` or when every row is done; a row that is done earlier
    (e.g. a failed power flow) keeps being stepped but its later steps are masked out.
    """
    if len(env.batch_size) != 1:
        raise ValueError(
            f"run_episodes needs an env with batch size [B], got {tuple(env.batch_size)}"
        )
    if scenario_seeds is None:
        td = env.reset()
    else:
        seeds = torch.as_tensor(scenario_seeds, dtype=torch.int64).reshape(env.batch_size)
        td = env.reset(TensorDict({"scenario_seed": seeds}, batch_size=env.batch_size))
    rollout = env.rollout(
        max_steps,
        policy,
        auto_reset=False,
        tensordict=td,
        break_when_any_done=False,
        break_when_all_done=True,
    )
    return EpisodeBatch(rollout)


@torch.no_grad()
def evaluate_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    max_steps: int,
    scenario_seeds: Tensor | None = None,
) -> dict[str, float]:
    """Deterministic evaluation: one episode per row of ``env``.

    Returns ``eval/reward`` (mean episode return over rows) and, when the env writes them,
    ``eval/vo_max`` / ``eval/vi_max`` (worst VO / VI over rows and steps).
    """
    if scenario_seeds is None:
        scenario_seeds = torch.arange(env.batch_size.numel(), dtype=torch.int64)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        batch = run_episodes(env, policy, max_steps=max_steps, scenario_seeds=scenario_seeds)
    out = {"eval/reward": float(batch.returns.mean())}
    for name, key in INFO_MAXIMA.items():
        value = batch.info_max(key)
        if value is not None:
            out[f"eval/{name}"] = value
    return out
